# The rendered cell tracked by fiducials: the Puma's tool carries an AprilTag (36h11, id 0) on a
# flag, and a plate with an AprilTag (id 1) stands beside the target cube, level with its top. Sensor
# units find both by their markers (cv2.aruco, sub-pixel corners, the centre where the
# diagonals cross), not by colour or motion. Three undistorted views about 1 m away, 640x480,
# below 48 degrees of elevation over the target's plate.
name: apriltag
backend: pybullet
seed: 3
robot:
  start_mm: [470.0, -60.0, 240.0]
  max_step_mm: 250.0
  workspace_min_mm: [200.0, -450.0, 5.0]
  workspace_max_mm: [850.0, 450.0, 650.0]
target:
  position_mm: [550.0, 100.0, 60.0]   # the hole centre on the cube's top face (x, y place the cube)
cameras:   # fov 36: the tool's start box with its test moves and the goal fill the middle of each view
  - {id: cam0, eye_mm: [1091.8, -613.8, 816.4], look_at_mm: [560.0, 20.0, 170.0], fov_deg: 36.0}
  - {id: cam1, eye_mm: [1436.4, 174.5, 816.6], look_at_mm: [560.0, 20.0, 170.0], fov_deg: 36.0}
  - {id: cam2, eye_mm: [954.0, 702.4, 785.7], look_at_mm: [560.0, 20.0, 170.0], fov_deg: 36.0}
markers:
  dictionary: apriltag_36h11
  tool_id: 0
  target_id: 1
  tool_size_mm: 50.0
  target_size_mm: 60.0
  # The tool marker level with the tool sphere's centre, the target's on a stand level with the
  # cube's top: the goal offset is 87.5 mm (as in the pybullet scenario), and the flag at the goal
  # is high enough above the plate not to hide it from views up to 51 degrees of elevation.
  tool_offset_mm: [70.0, 0.0, 62.5]   # from the peg tip
  target_offset_mm: [70.0, 0.0, 0.0]  # from the hole centre
tracking:
  tool: marker
  target: marker
contracts:
  staffing_timeout_s: 40.0
  move_timeout_ms: 20000
  measure_timeout_ms: 3000
servo:
  # d_rel: the tool marker's centre goes this far above the target marker's, which leaves the
  # peg tip 25 mm above the hole (the scenario check computes it from the markers' offsets).
  goal_offset_mm: [0.0, 0.0, 87.5]
  test_moves_mm: [[0.0, 0.0, 50.0], [50.0, 0.0, 0.0], [0.0, 50.0, 0.0]]
  criterion: {estimate_mm: 1.0}
insert_peg: true
insert_depth_mm: 60.0
insert_force_n: 20.0
render:
  encoding: jpeg
  hover_mm: 25.0
