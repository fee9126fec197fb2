# 7-DOF redundant arm of the seed paper (Chen et al., Machines 2024, 12(10), 667, Table 1).
# Modified (Craig) D-H: each row is (alpha_{i-1}, a_{i-1}, d_i); theta_i is the joint angle.
format: fkdrl-robot/1
name: arm7
description: 7-DOF redundant manipulator of the FK-DRL paper (Table 1)
units: {angle: deg, length: m}
dh:
  - {alpha: 0,   a: 0, d: 0.2039}
  - {alpha: 90,  a: 0, d: 0}
  - {alpha: -90, a: 0, d: 0.2912}
  - {alpha: 90,  a: 0, d: 0}
  - {alpha: -90, a: 0, d: 0.3236}
  - {alpha: 90,  a: 0, d: 0}
  - {alpha: -90, a: 0, d: 0.0606}
tool: {alpha: 0, a: 0, d: 0.1006, theta: 0}
joints:
  - {name: joint1, lower: -170, upper: 170, max_speed: 90, max_effort: 80}
  - {name: joint2, lower: -135, upper: 135, max_speed: 90, max_effort: 80}
  - {name: joint3, lower: -170, upper: 170, max_speed: 90, max_effort: 40}
  - {name: joint4, lower: -135, upper: 135, max_speed: 90, max_effort: 40}
  - {name: joint5, lower: -170, upper: 170, max_speed: 120, max_effort: 15}
  - {name: joint6, lower: -135, upper: 135, max_speed: 120, max_effort: 15}
  - {name: joint7, lower: -175, upper: 175, max_speed: 120, max_effort: 10}
home: [0, 0, 0, 0, 0, 0, 0]
table_height: 0.0
# The paper's workspace rectangle (Section 3.1), in the base frame.
workspace: {x: [0.3, 0.5], y: [-0.1, 0.1]}
block: {size: 0.03}
# Target pose rule for a detected block: the tool tip at the block's top face, approaching
# straight down (tool z axis pointing at the table), heading along the block's yaw.
# The tool point 5 mm above the block's top face, pointing down (the block is solid).
target: {rule: top_down, tip_height: 0.035}
# The tool link ends in a finger, its last 50 mm a capsule of 8 mm radius whose round end is
# the tool point (policies/collision.py).
geometry: {link_radius: 0.04, density: 1200, servo_mass: 0.5, finger: {length: 0.05, radius: 0.008}}
servos:
  family: dynamixel
  model: xl430
  ticks_per_rev: 4096
  # By default ids 1..n in joint order, direction +1, joint zero at the centre tick.
sources:
  dh: "Chen et al., Machines 2024, 12(10), 667, Table 1 (modified D-H)"
  joints: "chosen for this arm model: the paper gives no joint ranges"
  table_height: "stated: the base frame's origin on the table (a D-H arm has no base mesh)"
  collision: "derived from geometry: capsules of the link radius along the D-H links and the finger (policies/collision.py)"
