# S9, K3 with a human on robot 3 (the draft's SML tests, Dec 2021 - Jan 2022).
# Reproduces: draft Sec. 2 tests; source launch/SML/k3_cbf_huil.launch: three robots in the K3
#   formation on the triangle E (12, 13, 23), CM 1.0 m, OA 0.5 m, arena x [-1.4, 2.0],
#   y [-3.0, 1.8], robot 3 on the keyboard at 0.5 m/s, spawn (-2, 0.5), (-0.5, 1.7), (0, -1).
#   docs/scenarios.md, shipped-scenario S9.
# What you should see: K3 wants edges of 1.06 m (12, 13) and 1.5 m (23), all beyond the 1.0 m
#   communication radius, so CM is always active. From t = 5 s to the end some CM row is
#   binding on every tick. Edge 23 (desired 1.5 m) is held at the radius; edges 12 and 13
#   settle at about 0.9 m. Robot 1 spawns 0.6 m
#   outside the x_min wall; the arena row pulls it in by t = 1.6 s and then counts. The
#   human drives robot 3 round a square from t = 10 s, and the triangle follows, squeezed
#   by CM. Min h (counted): cm 9e-6, oa 0.37, arena 0.002. No fallbacks.
# Deviations from the thesis:
#   - Scripted human instead of the keyboard (simulate has no keyboard). The legs are key
#     combinations at 0.5 m/s. The first key comes at t = 10 s, after the team has gathered
#     from its spawn (the timing is made up).
#   - safety.margin 0.001: every edge starts longer than 1 m. Edge 23 (desired 1.5 m) is
#     pulled outwards for the whole run, so with the exact filter its CM row only approaches
#     h = 0 from below. It is never counted, and the summary lists cm:2-3 as never safe.
#     0.001 is the smallest power of ten with which every CM row is counted (the last at
#     t = 8.6 s, before the first key) and h >= -tolerance holds throughout.
#   - max_speed 1 m/s (the thesis nodes had none; the fastest key is 0.5 m/s). Never binds
#     (peak 0.68 m/s).
#   - True positions instead of mocap; exact single-integrator plant.
name: s9_k3_huil
description: "S9 K3 on a triangle, CM 1 / OA 0.5, 2021 SML arena, human on robot 3; CM always active"
robots:
  start: [[-2.0, 0.5], [-0.5, 1.7], [0.0, -1.0]]   # spawn of k3_cbf_huil.launch
formation:
  shape: [[0, 0], [0.75, 0.75], [0.75, -0.75]]     # K3
  edges: [[1, 2], [1, 3], [2, 3]]                  # E triangle
  gain: 1.0
safety:
  alpha: 1.0
  communication: {radius: 1.0}
  collision: {radius: 0.5, pairs: edges}
  arena: {x: [-1.4, 2.0], y: [-3.0, 1.8]}
  max_speed: 1.0
  tolerance: 0.01
  margin: 0.001
human:
  robot: 3
  gain: 1.0
  nominal_gain: 1.0
  priority: 1.0
  input:
    keyboard: {forward: 0.5, backward: 0.5, lateral: 0.5, hold_s: 0.4, rate_hz: 50}
    script:
      - {t: 10, v: [0.5, 0]}      # up
      - {t: 14, v: [0, -0.5]}     # right
      - {t: 18, v: [-0.5, 0]}     # down
      - {t: 22, v: [0, 0.5]}      # left
      - {t: 25, v: [0, 0]}        # released
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
