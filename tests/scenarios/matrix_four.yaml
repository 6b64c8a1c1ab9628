# The fault matrix's cell: three contractors and one spare around the default scene. Moves are
# paced so that a fault injected at iteration 3 lands mid-task; the deadline bounds every run.
name: matrix-four
backend: kinematic
seed: 11
robot:
  start_mm: [150.0, 250.0, 0.0]
target:
  position_mm: [-50.0, 340.0, 163.0]
cameras:
  - {id: cam-xz, eye_mm: [0.0, -1700.0, 80.0], look_at_mm: [50.0, 300.0, 80.0]}
  - {id: cam-yz, eye_mm: [2050.0, 300.0, 80.0], look_at_mm: [50.0, 300.0, 80.0]}
  - {id: cam-xy, eye_mm: [50.0, 300.0, 2080.0], look_at_mm: [50.0, 300.0, 80.0], up: [0.0, 1.0, 0.0]}
  - {id: cam-mx, eye_mm: [-1900.0, 350.0, 300.0], look_at_mm: [50.0, 300.0, 80.0]}
contracts:
  max_contractors: 3
  task_deadline_s: 45
  staffing_timeout_s: 10
  min_move_interval_ms: 200
servo:
  criterion: {estimate_mm: 1.5}
