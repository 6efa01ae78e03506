# AGIBOT G01 (two 7-DoF arms, grippers, 2-DoF head and waist), ROS 2 logs.
embodiment: agibot_g01
source: robot
encoding: ros2
control_hz: 30
video_fps: 20
clock: header
gap_tolerance_s: 0.25
gap_policy: split
min_episode_s: 1.0
cameras:
  head: /camera/head_color/compressed
  left_wrist: /camera/hand_left_color/compressed
  right_wrist: /camera/hand_right_color/compressed
state:
  - {topic: /hal/arm_joint_state, type: joint_state, slot: left_joints,
     joints: [idx21_arm_l_joint1, idx22_arm_l_joint2, idx23_arm_l_joint3, idx24_arm_l_joint4, idx25_arm_l_joint5, idx26_arm_l_joint6, idx27_arm_l_joint7]}
  - {topic: /hal/arm_joint_state, type: joint_state, slot: right_joints,
     joints: [idx61_arm_r_joint1, idx62_arm_r_joint2, idx63_arm_r_joint3, idx64_arm_r_joint4, idx65_arm_r_joint5, idx66_arm_r_joint6, idx67_arm_r_joint7]}
  - {topic: /hal/left_ee_pose, type: pose, arm: left}
  - {topic: /hal/right_ee_pose, type: pose, arm: right}
  - {topic: /hal/left_gripper_state, type: joint_state, slot: left_gripper, joints: [left_gripper]}
  - {topic: /hal/right_gripper_state, type: joint_state, slot: right_gripper, joints: [right_gripper]}
  - {topic: /hal/head_joint_state, type: joint_state, slot: head, joints: [idx11_head_joint1, idx12_head_joint2]}
  - {topic: /hal/waist_joint_state, type: joint_state, slot: waist, joints: [idx01_body_joint1, idx02_body_joint2]}
actions:
  - {topic: /wbc/arm_command, type: joint_state, slot: left_joints,
     joints: [idx21_arm_l_joint1, idx22_arm_l_joint2, idx23_arm_l_joint3, idx24_arm_l_joint4, idx25_arm_l_joint5, idx26_arm_l_joint6, idx27_arm_l_joint7]}
  - {topic: /wbc/arm_command, type: joint_state, slot: right_joints,
     joints: [idx61_arm_r_joint1, idx62_arm_r_joint2, idx63_arm_r_joint3, idx64_arm_r_joint4, idx65_arm_r_joint5, idx66_arm_r_joint6, idx67_arm_r_joint7]}
  - {topic: /wbc/left_ee_target, type: pose, arm: left}
  - {topic: /wbc/right_ee_target, type: pose, arm: right}
  - {topic: /wbc/left_gripper_command, type: joint_state, slot: left_gripper, joints: [left_gripper]}
  - {topic: /wbc/right_gripper_command, type: joint_state, slot: right_gripper, joints: [right_gripper]}
  - {topic: /wbc/head_command, type: joint_state, slot: head, joints: [idx11_head_joint1, idx12_head_joint2]}
  - {topic: /wbc/waist_command, type: joint_state, slot: waist, joints: [idx01_body_joint1, idx02_body_joint2]}
instruction: /task/instruction
annotations: /task/annotations
