# A LeRobot dataset (format v2.1 or v3.0) of a single SO-100 arm, as LeRobot's SO-100 recorder
# writes it: 6 motors (5 joints + gripper) in observation.state and action, a front and a wrist
# camera. The "topics" of a LeRobot map are the dataset's feature keys (data_pipeline.lerobot);
# the control clock is the dataset's fps, so there is no control_hz.
embodiment:
  name: so100
  slots: {left_joints: 5, left_gripper: 1}
  action_kind: absolute
  units: {left_joints: "motor position (dataset units)", left_gripper: "motor position (dataset units)"}
  description: SO-100 single arm recorded with LeRobot
source: robot
video_fps: 10
cameras:
  head: observation.images.front
  left_wrist: observation.images.wrist
state:
  - {topic: observation.state, type: joint_state, slot: left_joints,
     joints: [shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll]}
  - {topic: observation.state, type: joint_state, slot: left_gripper, joints: [gripper]}
actions:
  - {topic: action, type: json_array, layout: ["left_joints:5", "left_gripper:1"]}
lerobot:
  progress: next.reward
  success: next.done
