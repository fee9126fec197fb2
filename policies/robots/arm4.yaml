# 4-DOF arm of the seed paper (Chen et al., Machines 2024, 12(10), 667, Table 2):
# a base yaw joint and three parallel pitch joints. Modified (Craig) D-H rows (alpha_{i-1}, a_{i-1}, d_i).
format: fkdrl-robot/1
name: arm4
description: 4-DOF desktop arm of the FK-DRL paper (Table 2), UART serial-bus servos
units: {angle: deg, length: m}
dh:
  - {alpha: 0,  a: 0,      d: 0.0445}
  - {alpha: 90, a: 0.0025, d: 0}
  - {alpha: 0,  a: 0.081,  d: 0}
  - {alpha: 0,  a: 0.0775, d: 0}
tool: {alpha: 0, a: 0.126, d: 0, theta: 0}
joints:
  - {name: base_yaw, lower: -150, upper: 150, max_speed: 180, max_effort: 1.5}
  - {name: shoulder, lower: -30,  upper: 120, max_speed: 180, max_effort: 1.5}
  - {name: elbow,    lower: -135, upper: 90,  max_speed: 180, max_effort: 1.5}
  - {name: wrist,    lower: -120, upper: 90,  max_speed: 180, max_effort: 1.5}
home: [0, 90, -90, -20]
table_height: 0.0
# Workspace choice: the paper's rectangle (0.2,-0.15)..(0.5,0.15) lies mostly beyond this arm's
# reach (0.287 m from the base axis with the arm stretched flat, less when it must point down at
# a block). `fkdrl robots check arm4 --workspace 0.2,-0.15,0.5,0.15` reports how little of it is
# reachable; the default below is a rectangle that `fkdrl robots check arm4` finds fully
# reachable with the target rule below.
workspace: {x: [0.12, 0.22], y: [-0.12, 0.12]}
block: {size: 0.03}
# Target pose rule: the tool tip 5 mm above the block's top face (the block is solid: the
# finger below stops short of it, whatever the approach's tilt), heading toward the block
# (atan2(y, x), the only heading joint 1 can give), roll fixed at 90 deg by the geometry,
# and a pitch (tool x axis below horizontal) interpolated over the radial distance: steep
# near the base, shallower far out, so the pose stays inside the arm's reach.
target: {rule: toward_block, tip_height: 0.035, roll: 90, pitch_table: [[0.10, 60], [0.26, 20]]}
# The tool link ends in a finger: its last 40 mm a capsule of 4 mm radius whose round end is the
# tool point (policies/collision.py); the rest of the arm, capsules of the link radius.
geometry: {link_radius: 0.012, density: 1200, servo_mass: 0.06, finger: {length: 0.04, radius: 0.004}}
servos:
  family: feetech
  model: sts3215
  ticks_per_rev: 4096
sources:
  dh: "Chen et al., Machines 2024, 12(10), 667, Table 2 (modified D-H)"
  joints: "chosen for this arm model: the paper gives no joint ranges"
  table_height: "stated: the base frame's origin on the table (a D-H arm has no base mesh)"
  collision: "derived from geometry: capsules of the link radius along the D-H links and the finger (policies/collision.py)"
