# Meta-World's simulated Sawyer (tau0 sim-demos, tau0_jax.sim) as ROS 2 logs. Hand position
# [m] and gripper opening [0, 1] as sensor_msgs/JointState with virtual joints x, y, z /
# opening; actions are the per-step hand delta [m] and the gripper opening command.
# Clocks: 20 Hz control, a frame every 2 control steps (10 fps). `tau0 sim-demos` writes
# this map beside its logs, with the clocks and cameras it was run with.
embodiment: metaworld_sawyer
source: robot
encoding: ros2
control_hz: 20
video_fps: 10
clock: header
gap_tolerance_s: 0.25
gap_policy: split
min_episode_s: 1.0
cameras:
  head: /metaworld/camera/corner/compressed
  left_wrist: /metaworld/camera/gripperPOV/compressed
state:
  - {topic: /sawyer/hand_position, type: joint_state, slot: left_ee_pos, joints: [x, y, z]}
  - {topic: /sawyer/gripper_state, type: joint_state, slot: left_gripper, joints: [opening]}
actions:
  - {topic: /sawyer/hand_delta_command, type: joint_state, slot: left_ee_pos, joints: [x, y, z]}
  - {topic: /sawyer/gripper_command, type: joint_state, slot: left_gripper, joints: [opening]}
instruction: /task/instruction
annotations: /task/annotations
