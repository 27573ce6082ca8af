# S3, the wide K with a human on robot 5 (keyboard teleop at 0.5 m/s).
# Reproduces: thesis Sec. 5.1.1, Fig. 5.3 (Gazebo, CM 3 m, OA 0.9 m, robot 5 driven from
#   first_task_formation_cbf/src/key_teleop.py with all rates 0.5 m/s). docs/scenarios.md, shipped-scenario S3.
#   k5_huil.yaml is the quick-start variant of the same run: it uses the thesis simulators'
#   rectangle at 1 m/s and adds an arena.
# What you should see: the K forms as in S1 (|u - u_nom| = 0 by t = 1 s). From t = 5 s the
#   human's keys pull robot 5 away from robot 2. Edge 25 stretches past its desired 2.83 m, and
#   its CM barrier spikes to about 0 (min h = 0.0007 at t = 12.1 s; the summary's cm min of
#   0.0 is edge 23, which starts exactly on its boundary) but never crosses. OA stays
#   far (min h 2.8), because a 0.5 m/s key deflects robot 5 only about 0.4 m against the
#   formation gain 1. After the last key (t = 24 s) the filter goes inactive again and
#   |u - u_nom| returns to 0.
# Deviations from the thesis:
#   - `cbfmix simulate` has no keyboard, so a scripted human replaces the person at the keys.
#     Every leg is a key combination the teleop could send: up/down give u_x = +-0.5 and
#     left/right give u_y = +-0.5. The `keyboard` block holds the thesis's teleop rates for a
#     live operator; simulate plays the `script`. The timing of the key presses is made up
#     (the thesis does not give it).
#   - max_speed 2 m/s (the thesis had none). Never binds (peak 1.0 m/s).
#   - No arena; exact single-integrator plant at 200 Hz, 50 Hz zero-order hold.
name: s3_k_huil
description: "S3 wide K + human on robot 5 at keyboard rates 0.5 (thesis Fig. 5.3): CM spikes to ~0, never below"
robots:
  start: [[-1.0, 3.0], [0.0, 0.0], [0.0, -3.0], [3.0, 3.0], [3.0, -2.0]]   # Gazebo spawn
formation:
  shape: [[0, 2], [0, 0], [0, -2], [2, 2], [2, -2]]   # K5a
  edges: [[1, 2], [2, 3], [2, 4], [2, 5]]            # E*
  gain: 1.0
safety:
  alpha: 1.0
  communication: {radius: 3.0}
  collision: {radius: 0.9, pairs: edges}
  max_speed: 2.0
  tolerance: 0.01
human:
  robot: 5
  gain: 1.0            # u_ref = u_human + u_nom (thesis eq. 4.3)
  nominal_gain: 1.0
  priority: 1.0
  input:
    keyboard: {forward: 0.5, backward: 0.5, lateral: 0.5, hold_s: 0.4, rate_hz: 50}
    script:
      - {t: 5, v: [0.5, 0]}       # up: away from robot 2 in x
      - {t: 9, v: [0.5, -0.5]}    # up + right: straight away from robot 2, edge 25 hits CM
      - {t: 12, v: [0, 0]}        # keys released
      - {t: 14, v: [-0.5, 0.5]}   # down + left: back towards robot 2
      - {t: 20, v: [0, 0.5]}      # left
      - {t: 24, v: [0, 0]}        # released; the K settles
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
