# S4, the constrained K with a human on robot 5 (keyboard teleop at 0.5 m/s).
# Reproduces: thesis Sec. 5.1.1, Fig. 5.4 (Gazebo, CM 1.3 m, OA 0.9 m, robot 5 on the
#   keyboard). docs/scenarios.md, shipped-scenario S4.
# What you should see: the shrunken K of S2 forms in the first 10 s. Then the human's keys
#   slide robot 5 around robot 2. The nominal pull outwards (about 1.5 m/s on robot 5)
#   outweighs the 0.5 m/s keys, so edge 25 stays on its CM circle. All four CM rows stay
#   active for the whole run: h is held at the margin, and robot 5 sliding along its
#   boundary dips it to min h = -0.0004, inside the 0.01 tolerance. |u - u_nom| stays above
#   2 m/s to the end. OA is never approached (min h 0.88: no edge ever gets shorter than
#   1.3 m).
# Deviations from the thesis:
#   - Scripted human instead of the keyboard (simulate has no keyboard). The legs are key
#     combinations at the teleop rate of 0.5 m/s. The first key comes at t = 10 s, after the
#     shrunken K has formed and every CM row is counted; the timing is made up.
#   - safety.margin 0.001, for the same reason as in S2: every CM row starts negative and,
#     with the exact filter, only approaches h = 0 from below, so it would never be counted.
#     0.001 is the smallest power of ten that gets every CM row counted before the first key
#     (the last at t = 9.6 s; with 0.0001 the last is counted only at t = 12.4 s) and keeps
#     h >= -tolerance while robot 5 slides along its CM boundary. Measured min h (counted
#     ticks): cm -0.0004, oa 0.879.
#   - max_speed 2 m/s (the thesis had none). Never binds (peak 1.5 m/s).
#   - No arena; exact single-integrator plant at 200 Hz, 50 Hz zero-order hold.
name: s4_k_constrained_huil
description: "S4 constrained K + human on robot 5 at 0.5 m/s (thesis Fig. 5.4): CM always active, never crossed"
robots:
  start: [[-1.0, 3.0], [0.0, 0.0], [0.0, -3.0], [3.0, 3.0], [3.0, -2.0]]   # as S1
formation:
  shape: [[0, 2], [0, 0], [0, -2], [2, 2], [2, -2]]   # K5a
  edges: [[1, 2], [2, 3], [2, 4], [2, 5]]            # E*
  gain: 1.0
safety:
  alpha: 1.0
  communication: {radius: 1.3}
  collision: {radius: 0.9, pairs: edges}
  max_speed: 2.0
  tolerance: 0.01
  margin: 0.001
human:
  robot: 5
  gain: 1.0
  nominal_gain: 1.0
  priority: 1.0
  input:
    keyboard: {forward: 0.5, backward: 0.5, lateral: 0.5, hold_s: 0.4, rate_hz: 50}
    script:
      - {t: 10, v: [0, 0.5]}      # left
      - {t: 14, v: [-0.5, 0]}     # down
      - {t: 18, v: [-0.5, 0.5]}   # down + left: towards robot 2
      - {t: 22, v: [0.5, -0.5]}   # up + right: away from robot 2
      - {t: 25, v: [0, 0]}        # released
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
