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
# The base frame is the URDF's `base` link; the arm reaches toward -y. Its origin is not on the
# table: the base part's underside (the lowest point of base_so101_v2.stl, placed as the URDF
# places it) is at z = 30.1 mm, so the table plane is there (bench/so101_geometry.py).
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
# The tool frame: the URDF's fixed joint gripperframe_frame (link gripper -> gripperframe, a
# point on the fixed jaw near its tip, not between the jaws), then a quarter turn about its x
# axis so that the tool's z axis points out of the jaws (the URDF frame's -y), as the top_down
# target rule expects.
tool:
  - {link: gripperframe, xyz: [-0.0079, -0.000218121, -0.0981274], rpy: [1.5708, 1.22465e-16, 1.5708]}
  - {xyz: [0, 0, 0], rpy: [1.5707963267948966, 0, 0]}
# The tool point, moved from that frame by `offset` (tool axes, m): the fixed jaw's end, the
# lowest point of the arm when it reaches straight down. Measured on the meshes
# (bench/so101_geometry.py); the other choices, as offsets from the same frame:
#   the URDF's gripperframe itself:                  [0, 0, 0]
#   the jaws' midpoint at the held opening (0.17 rad, 28 mm apart): [0.0001, 0.0147, 0.0063]
tool_point: {name: "fixed jaw's end", offset: [0, -0.0022, 0.0063]}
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
table_height: 0.0301
# Blocks 14 cm or more in front of the base frame's origin: nearer, the jaws pointing down meet
# the shoulder's printed part (bench/so101_geometry.py's capsules, at the IK pose).
workspace: {x: [-0.08, 0.12], y: [-0.24, -0.14]}
block: {size: 0.03}
# The tool point 5 mm above the block's top face (the block is solid), pointing down, the
# heading a quarter turn from the block's yaw: the wrist camera (on the tool's -y side) then
# sits beside the arm, not between the jaws and the shoulder (bench/so101_geometry.py).
target: {rule: top_down, tip_height: 0.035, heading_offset: 1.5707963267948966}
geometry: {link_radius: 0.018, density: 300, servo_mass: 0.055}
# Collision capsules, one per printed part and servo of the URDF's links, each holding every
# vertex of its mesh, so the mesh's convex hull too (bench/so101_geometry.py --capsules 1 fits them; `link` is the joint whose frame
# carries the capsule, a and b in that frame, m). The gripper's jaw (held at 0.17 rad) and the
# wrist camera are on wrist_roll's frame. The camera: the optional wrist mount
# (Optional/SO101_Wrist_Cam_Hex-Nut_Mount_32x32_UVC_Module, 66 x 43 x 35 mm) with its 32 mm
# camera board on the fixed jaw's outer face; the repository gives its mesh but no placement,
# so its capsule is placed by the mount's description and sized by its mesh.
collision:
  - {link: base, name: base_motor_holder_so101_v1, a: [0.0207, -0.0165, 0.0825], b: [0.0207, 0.0352, 0.0841], radius: 0.0280}
  - {link: base, name: base_so101_v2, a: [0.0218, 0.0111, 0.054], b: [0.0209, -0.0036, 0.0374], radius: 0.0563}
  - {link: base, name: sts3215_03a_v1, a: [0.0208, -0.0102, 0.0764], b: [0.0208, -0.0102, 0.0764], radius: 0.0295}
  - {link: base, name: waveshare_mounting_plate_so101_v2, a: [0.0352, 0.0447, 0.0799], b: [0.006, 0.0448, 0.0799], radius: 0.0217}
  - {link: shoulder_pan, name: sts3215_03a_v1, a: [-0.0305, 0.0003, -0.0414], b: [-0.0305, 0.0003, -0.0414], radius: 0.0295}
  - {link: shoulder_pan, name: motor_holder_so101_base_v1, a: [-0.0329, 0.0151, -0.024], b: [-0.0327, -0.0145, -0.024], radius: 0.0230}
  - {link: shoulder_pan, name: rotation_pitch_so101_v1, a: [-0.018, -0, 0.0254], b: [-0.0257, 0.0007, -0.0174], radius: 0.0356}
  - {link: shoulder_lift, name: sts3215_03a_v1, a: [-0.1125, -0.0152, 0.0186], b: [-0.1125, -0.0152, 0.0186], radius: 0.0295}
  - {link: shoulder_lift, name: upper_arm_so101_v1, a: [-0.0005, 0, 0.0199], b: [-0.1084, -0.0003, 0.0197], radius: 0.0345}
  - {link: elbow_flex, name: under_arm_so101_v1, a: [-0.0003, -0, 0.0199], b: [-0.0966, -0, 0.02], radius: 0.0330}
  - {link: elbow_flex, name: motor_holder_so101_wrist_v1, a: [-0.1047, 0.0028, 0.0056], b: [-0.1049, 0.0035, 0.0345], radius: 0.0236}
  - {link: elbow_flex, name: sts3215_03a_v1, a: [-0.1221, 0.0052, 0.0145], b: [-0.122, 0.0052, 0.0231], radius: 0.0271}
  - {link: wrist_flex, name: sts3215_03a_no_horn_v1, a: [0, -0.0421, 0.0444], b: [-0, -0.0425, 0.0182], radius: 0.0213}
  - {link: wrist_flex, name: wrist_roll_pitch_so101_v2, a: [-0, -0.0249, 0.0256], b: [-0, -0.0249, 0.0256], radius: 0.0486}
  - {link: wrist_roll, name: sts3215_03a_v1, a: [0.0073, 0.0004, -0.0234], b: [0.0073, 0.0004, -0.0234], radius: 0.0295}
  - {link: wrist_roll, name: wrist_roll_follower_so101_v1, a: [-0.0019, -0, -0.0099], b: [-0.006, -0.0013, -0.0688], radius: 0.0361}
  - {link: wrist_roll, name: moving_jaw_so101_v1, a: [0.0219, -0.0001, -0.0803], b: [0.0207, -0.0001, -0.0234], radius: 0.0260}
  - {link: wrist_roll, name: wrist camera, a: [-0.0464, -0.0004, -0.0396], b: [-0.0464, -0.0004, -0.0631], radius: 0.0214}
sources:
  chain: "TheRobotStudio/SO-ARM100 Simulation/SO101/so101_new_calib.urdf at 0c8e2892f2196d97376ee2a4c0844d4b08e137b1, link base to gripperframe"
  table_height: "the lowest point of the base link's meshes (base_so101_v2.stl placed as the URDF places it): z = 30.08 mm (bench/so101_geometry.py)"
  tool_point: "the fixed jaw's end, measured on wrist_roll_follower_so101_v1.stl in the tool frame (bench/so101_geometry.py)"
  joints: "the URDF's limits; with the other joints at zero the meshes first meet at shoulder_lift +-1.79, elbow_flex -1.77, wrist_flex +1.77 / -1.72 rad (beyond the limits); elbow_flex at +1.49 brings the gripper onto the shoulder, which the collision check refuses (bench/so101_geometry.py --stops)"
  collision: "bounding capsules of the URDF's STL meshes, and of the wrist camera mount (bench/so101_geometry.py)"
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
