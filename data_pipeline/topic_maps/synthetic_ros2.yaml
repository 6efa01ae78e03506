# SYNTHETIC scenes (data_pipeline.synthetic) as ROS 2 logs. The 2-D gripper position and
# its per-step commanded delta travel as sensor_msgs/JointState with virtual joints x, y.
embodiment: synthetic
source: robot
encoding: ros2
control_hz: 30
video_fps: 20
clock: header
gap_tolerance_s: 0.2
gap_policy: split
min_episode_s: 1.0
cameras:
  head: /synthetic/head/compressed
  left_wrist: /synthetic/wrist/compressed
state:
  - {topic: /synthetic/ee_state, type: joint_state, slot: left_ee_pos, joints: [x, y]}
  - {topic: /synthetic/gripper_state, type: joint_state, slot: left_gripper, joints: [opening]}
actions:
  - {topic: /synthetic/ee_delta_command, type: joint_state, slot: left_ee_pos, joints: [x, y]}
  - {topic: /synthetic/gripper_command, type: joint_state, slot: left_gripper, joints: [opening]}
instruction: /task/instruction
annotations: /task/annotations
