# SO-101 follower arm (TheRobotStudio / Hugging Face): a base pan joint, three parallel pitch
# joints (shoulder_lift, elbow_flex, wrist_flex) and a wrist roll, six Feetech STS3215 servos
# (ids 1-6, the sixth drives the gripper's jaw) on one 1 Mbaud bus.
#
# Kinematics: the serial chain of the published URDF, its numbers copied as they stand (metres,
# radians, URDF origins and axes): TheRobotStudio/SO-ARM100, Simulation/SO101/so101_new_calib.urdf
# at commit 0c8e2892f2196d97376ee2a4c0844d4b08e137b1, from link `base` to link `gripperframe`
# (the gripper's jaw, joint `gripper`, is off this path and is the held servo below).
#
# Calibration convention: the URDF's "new calibration", the one LeRobot's so101_follower writes
# (`lerobot-calibrate`: each joint set to the middle of its range reads tick 2047 after its
# Homing_Offset, drive_mode 0). Joint zero is where the URDF has it: shoulder_pan centred,
# upper arm straight up, forearm and gripper horizontal, pointing along the base frame's -y.
# A joint angle here is LeRobot's `use_degrees` angle in radians; `fkdrl calibrate
# import-lerobot` turns a LeRobot calibration file into this robot's servo map.
#
# The base frame is the URDF's `base` link, its origin on the table under the arm's base
# plate; the arm reaches toward -y.
format: fkdrl-robot/1
name: so101
description: SO-101 follower arm (TheRobotStudio), 5 reach joints + held gripper, Feetech STS3215
units: {angle: rad, length: m}
chain:
  - {joint: shoulder_pan,  xyz: [0.0207909, -0.0230745, 0.0948817], rpy: [-3.14159, 6.03684e-16, 1.5708], axis: [0, 0, 1]}
  - {joint: shoulder_lift, xyz: [-0.0303992, -0.0182778, -0.0542], rpy: [-1.5708, -1.5708, 0], axis: [0, 0, 1]}
  - {joint: elbow_flex,    xyz: [-0.11257, -0.028, 2.46331e-16], rpy: [-1.22818e-15, 5.75928e-16, 1.5708], axis: [0, 0, 1]}
  - {joint: wrist_flex,    xyz: [-0.1349, 0.0052, 1.65232e-16], rpy: [3.2474e-15, 2.86219e-15, -1.5708], axis: [0, 0, 1]}
  - {joint: wrist_roll,    xyz: [0, -0.0611, 0.0181], rpy: [1.5708, -9.38083e-08, 3.14159], axis: [0, 0, 1]}
# The tool frame: the URDF's fixed joint gripperframe_frame (link gripper -> gripperframe, the
# point between the jaw tips), then a quarter turn about its x axis so that the tool's z axis
# points out of the jaws (the URDF frame's -y), as the top_down target rule expects.
tool:
  - {link: gripperframe, xyz: [-0.0079, -0.000218121, -0.0981274], rpy: [1.5708, 1.22465e-16, 1.5708]}
  - {xyz: [0, 0, 0], rpy: [1.5707963267948966, 0, 0]}
# Limits: the URDF's (elbow_flex with its 5-degree calibration margin). Speeds and torques are
# the STS3215's, derated: 3.14 rad/s (180 deg/s; 270 deg/s unloaded at 7.4 V) and 1.5 N m
# (1.9 N m stall at 7.4 V).
joints:
  - {name: shoulder_pan,  lower: -1.91986, upper: 1.91986, max_speed: 3.14, max_effort: 1.5}
  - {name: shoulder_lift, lower: -1.74533, upper: 1.74533, max_speed: 3.14, max_effort: 1.5}
  - {name: elbow_flex,    lower: -1.69,    upper: 1.69,    max_speed: 3.14, max_effort: 1.5}
  - {name: wrist_flex,    lower: -1.65806, upper: 1.65806, max_speed: 3.14, max_effort: 1.5}
  - {name: wrist_roll,    lower: -2.74385, upper: 2.84121, max_speed: 3.14, max_effort: 1.5}
home: [0, -0.6, 0.6, 1.2, 0]
table_height: 0.0
workspace: {x: [-0.08, 0.12], y: [-0.24, -0.12]}
block: {size: 0.03}
target: {rule: top_down, tip_height: 0.03}
geometry: {link_radius: 0.018, density: 300, servo_mass: 0.055}
servos:
  family: feetech
  model: sts3215
  ticks_per_rev: 4096
  # LeRobot's so101_follower motor ids; joint zero at the centre tick, direction +1 (drive_mode 0).
  map:
    - {joint: shoulder_pan, id: 1}
    - {joint: shoulder_lift, id: 2}
    - {joint: elbow_flex, id: 3}
    - {joint: wrist_flex, id: 4}
    - {joint: wrist_roll, id: 5}
  # The gripper's jaw (the URDF's joint `gripper`, -0.174533 .. 1.74533 rad) is not part of the
  # reach: its servo holds it nearly closed, 0.17 rad open, so the jaws stay clear of the block.
  held:
    - {name: gripper, id: 6, angle: 0.17, lower: -0.174533, upper: 1.74533}
