# cellgate default cell: the embedded default used by `cellgate demo` and the tests.
# Units: lengths in mm, angles in degrees, rates per second. See docs/config.md.
cell_id: "1"
cycle_ms: 2.0                 # real-time cycle = SYNC period, ms

kinematics:
  L_mm: 700.0                 # short link L; the long link is 2L = 1400 mm
  B0_mm: 1000.0               # slider home to short-link fixed pivot, horizontal
  S_mm: 1600.0                # support spacing A1 (rear, x=-S/2) to A2 (front, x=+S/2)
  tool_offset_mm: [1500.0, 0.0, 900.0]   # target centre in the turntable frame

# counts_per_unit: X, Y 10 mm ballscrew, B1, B2 5 mm ballscrew, C 100:1 worm; all 2^17 counts/rev.
axes:
  X:  {node_id: 1, counts_per_unit: 13107.2, min: -100.0, max: 3500.0, vmax: 60.0, amax: 100.0, jmax: 400.0, following_error_window: 2.0}
  Y:  {node_id: 2, counts_per_unit: 13107.2, min: -300.0, max: 300.0, vmax: 30.0, amax: 60.0, jmax: 300.0, following_error_window: 2.0}
  B1: {node_id: 3, counts_per_unit: 26214.4, min: 0.0, max: 600.0, vmax: 20.0, amax: 50.0, jmax: 250.0, following_error_window: 1.0}
  B2: {node_id: 4, counts_per_unit: 26214.4, min: 0.0, max: 600.0, vmax: 20.0, amax: 50.0, jmax: 250.0, following_error_window: 1.0}
  C:  {node_id: 5, counts_per_unit: 36408.888888888889, min: -20.0, max: 20.0, vmax: 5.0, amax: 10.0, jmax: 50.0, following_error_window: 0.1}

camera:
  fx: 2800.0
  fy: 2800.0
  cx: 1023.5
  cy: 767.5
  width: 2048
  height: 1536
  distance_mm: 4000.0         # on the nacelle axis, x in frame B, looking along -X_B
  noise_grey: 2.0             # expected sensor noise, grey levels (simulator, Cramer-Rao bound)
  blur_px: 1.0                # expected optical blur sigma, px (the pose fit measures its own)

target:
  ring_edges_mm: [15.0, 30.0, 45.0, 75.0, 105.0, 135.0, 165.0]   # black centre disc ... black outer ring; plate 396 mm

laser:
  range_mm: [80.0, 160.0]
  calibration: laser_cal.json # example from 30 simulated poses (cellgate laser calibrate)
  standoff_mm: 85.0
  validity: {max_residual_mm: 0.02, min_radius_mm: 2000.0}   # residual beyond what R >= 2000 skin gives
  tool_in_A: {position_mm: [1585.0, 0.0, 900.0], rpy_deg: [0.0, -90.0, 0.0]}   # drill along -X_A
  sensors:                    # nominal layout in the tool frame; beams converge at (0, 0, 120)
    - {origin_mm: [40.0, 0.0, 0.0], direction: [-0.316228, 0.0, 0.948683]}
    - {origin_mm: [0.0, 40.0, 0.0], direction: [0.0, -0.316228, 0.948683]}
    - {origin_mm: [-40.0, 0.0, 0.0], direction: [0.316228, 0.0, 0.948683]}
    - {origin_mm: [0.0, -40.0, 0.0], direction: [0.0, 0.316228, 0.948683]}

can:
  interface: virtual          # "socketcan" with channel vcan0/can0 on Linux
  channel: cellgate
  bitrate: 1000000

zenoh:                        # loopback only, multicast scouting always off
  mode: peer
  endpoint: tcp/127.0.0.1:7447   # the daemon listens here, every other process connects here

trajectory:
  path: standard_path.csv     # target-centre path in the nacelle frame B
  corridor_mm: 0.5
  velocity_fraction: 0.9      # share of each vmax the offline plan uses; the rest is for corrections
  acceleration_fraction: 0.85
  jerk_fraction: 0.85
  max_duration_s: 1800.0
  nacelle:                    # A_T_B (eq. 8): frame B in frame A
    position_mm: [1600.0, 20.0, 1050.0]
    beta_deg: 0.0

correction:                   # online correction from vision (docs/closed-loop.md)
  threshold_mm: 0.05          # a correction goes out when the estimate moves the path's end this far
  threshold_deg: 0.005
  max_step_mm: 5.0            # authority per measurement
  max_step_deg: 0.5
  max_total_mm: 15.0          # authority in total
  max_total_deg: 1.0
  max_age_s: 0.5              # older measurements (by stamp) are stale
  max_future_s: 0.05
  max_jump_mm: 25.0           # implausible deviation: rejected
  max_jump_deg: 2.0
  prior_mm: 10.0              # 1 sigma of the calibration itself (the estimator's prior)
  prior_deg: 1.0
  outlier_p: 0.001            # chi-square test of each pose against the nacelle estimate
  min_poses: 3                # agreeing poses before the estimate steers the plan
  final_align: true           # one alignment at rest after the path
  final_mm: 0.1
  final_deg: 0.01
  final_dwell_s: 1.0
  final_max_moves: 3
