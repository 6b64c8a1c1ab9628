# Three contractors and one spare: the default scene seen by a fourth camera from the -x side.
name: four-cameras
backend: kinematic
seed: 5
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
  task_deadline_s: 60
  staffing_timeout_s: 15
  min_move_interval_ms: 40  # a fault injected at the third iteration has the task's rest to act
servo:
  criterion: {estimate_mm: 1.5}
