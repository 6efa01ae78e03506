# UMI hand-held gripper (Foxglove/JSON): SLAM end-effector pose + gripper width only.
# The pose stream is JSON {position: [x,y,z], orientation: [x,y,z,w]}; actions are the
# next recorded pose/gripper (absolute targets), as UMI's policy interface uses them.
embodiment: umi
source: umi
encoding: foxglove
control_hz: 30
video_fps: 20
clock: log_time
gap_tolerance_s: 0.25
gap_policy: split
min_episode_s: 1.0
cameras:
  left_wrist: /umi/gopro
state:
  - {topic: /umi/ee_pose, type: pose, arm: left}
  - {topic: /umi/gripper_width, type: json_array, layout: [left_gripper]}
actions:
  - {topic: /umi/ee_target, type: pose, arm: left}
  - {topic: /umi/gripper_target, type: json_array, layout: [left_gripper]}
instruction: /task/instruction
annotations: /task/annotations
