# The paper's simulation as a networked cell: three pinhole cameras about 2 m from the scene,
# seeing the xz-, yz- and xy-planes, 70 px/mm sensors with f = 20 mm, tracking noise of
# variance 5 px^2 on tool and target, a kinematic robot (no rendering).
name: default
backend: kinematic
seed: 1
robot:
  start_mm: [150.0, 250.0, 0.0]
target:
  position_mm: [-50.0, 340.0, 163.0]
cameras:
  - {id: cam-xz, eye_mm: [0.0, -1700.0, 80.0], look_at_mm: [50.0, 300.0, 80.0]}
  - {id: cam-yz, eye_mm: [2050.0, 300.0, 80.0], look_at_mm: [50.0, 300.0, 80.0]}
  - {id: cam-xy, eye_mm: [50.0, 300.0, 2080.0], look_at_mm: [50.0, 300.0, 80.0], up: [0.0, 1.0, 0.0]}
servo:
  criterion: {estimate_mm: 1.5}
