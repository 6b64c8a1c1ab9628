# The rendered cell with a Franka Panda (the URDF that pybullet_data ships) in place of the Puma:
# its closed fingers hold the shank of a red tool with a peg, a blue cube with a yellow-rimmed
# hole, three arbitrary undistorted views about 1.5 m from the scene at 640x480. Sensor units
# find the target by its colour and the tool from its motion; the manager servoes the tool
# above the hole and then inserts the peg with a force-guarded move.
name: panda
backend: pybullet
seed: 3
robot:
  arm: panda
  start_mm: [470.0, -60.0, 240.0]
  max_step_mm: 250.0
  workspace_min_mm: [200.0, -450.0, 5.0]
  workspace_max_mm: [850.0, 450.0, 650.0]
target:
  position_mm: [550.0, 100.0, 60.0]   # the hole centre on the cube's top face (x, y place the cube)
cameras:
  - {id: cam0, eye_mm: [1299.8, -1083.6, 783.9], look_at_mm: [520.0, 30.0, 150.0]}
  - {id: cam1, eye_mm: [1706.9, 348.0, 1010.4], look_at_mm: [520.0, 30.0, 150.0]}
  - {id: cam2, eye_mm: [986.0, 1310.4, 645.9], look_at_mm: [520.0, 30.0, 150.0]}
contracts:
  staffing_timeout_s: 40.0   # first renders are slow; units bid once they track
  move_timeout_ms: 20000     # the force-guarded insertion steps the physics for seconds on a busy host
  measure_timeout_ms: 3000   # a frame newer than the move: rendered, encoded, decoded and tracked
tracking:
  target_colour: {hue_lo: 18, hue_hi: 38, sat_lo: 100, val_lo: 150}   # the yellow rim
servo:
  # d_rel: the tracked tool point (the centre of the red tool sphere, 62.5 mm above the peg
  # tip) goes this far above the tracked target point (the rim's centroid, the hole centre),
  # which leaves the peg tip 25 mm above the hole.
  goal_offset_mm: [0.0, 0.0, 87.5]
  # The offset is projected with each camera's pinhole model fitted to the executed moves
  # (offset_model: pinhole, the default); the test moves' parallel model is the fallback, and
  # for it the vertical test move comes first, upwards (never into the cube).
  test_moves_mm: [[0.0, 0.0, 50.0], [50.0, 0.0, 0.0], [0.0, 50.0, 0.0]]
  criterion: {estimate_mm: 1.0}
insert_peg: true
insert_depth_mm: 60.0
insert_force_n: 20.0
render:
  encoding: jpeg
  hover_mm: 25.0
