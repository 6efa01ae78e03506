# ARX dual 6-DoF arms logged with the Foxglove SDK: images as foxglove.CompressedImage
# (protobuf), state/action as JSON arrays. Array layout: [x y z qx qy qz qw grip j1..j6].
embodiment: arx
source: robot
encoding: foxglove
control_hz: 30
video_fps: 20
clock: log_time
gap_tolerance_s: 0.25
gap_policy: split
min_episode_s: 1.0
cameras:
  head: /cam_high
  left_wrist: /cam_left_wrist
  right_wrist: /cam_right_wrist
state:
  - {topic: /arx/left/state, type: json_array, layout: [left_ee_pos, left_ee_quat, left_gripper, "left_joints:6"]}
  - {topic: /arx/right/state, type: json_array, layout: [right_ee_pos, right_ee_quat, right_gripper, "right_joints:6"]}
actions:
  - {topic: /arx/left/action, type: json_array, layout: [left_ee_pos, left_ee_quat, left_gripper, "left_joints:6"]}
  - {topic: /arx/right/action, type: json_array, layout: [right_ee_pos, right_ee_quat, right_gripper, "right_joints:6"]}
instruction: /task/instruction
annotations: /task/annotations
