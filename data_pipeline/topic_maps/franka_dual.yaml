# Dual-arm Franka Panda teleoperation logs recorded with ros2 bag (MCAP storage).
# Joints from franka_ros2 joint_state_broadcaster, EE poses from the Cartesian pose
# publisher, Franka hand width (0..0.08 m) scaled to an opening in [0, 1].
embodiment: franka_dual
source: robot
encoding: ros2
control_hz: 30
video_fps: 20
clock: log_time
gap_tolerance_s: 0.25
gap_policy: split
min_episode_s: 1.0
cameras:
  head: /camera/head/color/image_raw/compressed
  left_wrist: /camera/left_wrist/color/image_raw/compressed
  right_wrist: /camera/right_wrist/color/image_raw/compressed
state:
  - {topic: /left/franka/joint_states, type: joint_state, slot: left_joints,
     joints: [fr3_joint1, fr3_joint2, fr3_joint3, fr3_joint4, fr3_joint5, fr3_joint6, fr3_joint7]}
  - {topic: /right/franka/joint_states, type: joint_state, slot: right_joints,
     joints: [fr3_joint1, fr3_joint2, fr3_joint3, fr3_joint4, fr3_joint5, fr3_joint6, fr3_joint7]}
  - {topic: /left/franka/ee_pose, type: pose, arm: left}
  - {topic: /right/franka/ee_pose, type: pose, arm: right}
  - {topic: /left/franka_gripper/joint_states, type: joint_state, slot: left_gripper, joints: [fr3_finger_width], scale: 12.5}
  - {topic: /right/franka_gripper/joint_states, type: joint_state, slot: right_gripper, joints: [fr3_finger_width], scale: 12.5}
actions:
  - {topic: /left/teleop/joint_command, type: joint_state, slot: left_joints,
     joints: [fr3_joint1, fr3_joint2, fr3_joint3, fr3_joint4, fr3_joint5, fr3_joint6, fr3_joint7]}
  - {topic: /right/teleop/joint_command, type: joint_state, slot: right_joints,
     joints: [fr3_joint1, fr3_joint2, fr3_joint3, fr3_joint4, fr3_joint5, fr3_joint6, fr3_joint7]}
  - {topic: /left/teleop/ee_target, type: pose, arm: left}
  - {topic: /right/teleop/ee_target, type: pose, arm: right}
  - {topic: /left/teleop/gripper_command, type: joint_state, slot: left_gripper, joints: [fr3_finger_width], scale: 12.5}
  - {topic: /right/teleop/gripper_command, type: joint_state, slot: right_gripper, joints: [fr3_finger_width], scale: 12.5}
instruction: /task/instruction
annotations: /task/annotations
