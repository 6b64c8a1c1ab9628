# Four units around the default scene; cam-blind cannot see the target, so it must refuse the
# tender. Two contractors are wanted, so one of the three seeing units is kept as a spare.
name: four-one-blind
backend: kinematic
seed: 3
robot:
  start_mm: [150.0, 250.0, 0.0]
target:
  position_mm: [-50.0, 340.0, 163.0]
cameras:
  - {id: cam-xz, eye_mm: [0.0, -1700.0, 80.0], look_at_mm: [50.0, 300.0, 80.0]}
  - {id: cam-yz, eye_mm: [2050.0, 300.0, 80.0], look_at_mm: [50.0, 300.0, 80.0]}
  - {id: cam-xy, eye_mm: [50.0, 300.0, 2080.0], look_at_mm: [50.0, 300.0, 80.0], up: [0.0, 1.0, 0.0]}
  - {id: cam-blind, eye_mm: [-1900.0, 300.0, 80.0], look_at_mm: [50.0, 300.0, 80.0], sees_target: false}
contracts:
  max_contractors: 2
  # The task lasts about 3 s, so that a unit that had no frame yet at the first call (or
  # answered late) is called again and can bid: the manager calls it every 0.5-4 s.
  min_move_interval_ms: 150
servo:
  criterion: {estimate_mm: 1.5}
