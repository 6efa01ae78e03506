# SYNTHETIC scenes (data_pipeline.synthetic) as Foxglove logs: protobuf
# foxglove.CompressedImage + JSON arrays [x, y, gripper].
embodiment: synthetic
source: robot
encoding: foxglove
control_hz: 30
video_fps: 20
clock: log_time
gap_tolerance_s: 0.2
gap_policy: split
min_episode_s: 1.0
cameras:
  head: /synthetic/head
  left_wrist: /synthetic/wrist
state:
  - {topic: /synthetic/state, type: json_array, layout: ["left_ee_pos:2", left_gripper]}
actions:
  - {topic: /synthetic/action, type: json_array, layout: ["left_ee_pos:2", left_gripper]}
instruction: /task/instruction
annotations: /task/annotations
