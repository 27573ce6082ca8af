# S10, K3 with a human on robot 3, kept inside the 2021 wedge.
# Reproduces: draft Fig. 2.10; source launch/SML/k3_cbf_huil_wedge.launch: S9 plus the
#   wedge of draft eq. 2.11, slope k = 2.25/6 = 0.375 and offset c = 1.125 (apex at (3, 0),
#   beyond the arena's x_max = 2). docs/scenarios.md, shipped-scenario S10.
# What you should see: as S9 (CM always active), and robot 2, which spawns 0.39 m above the
#   upper wedge line, is brought inside by t = 0.7 s. From then on every robot stays in the
#   wedge. The human drives robot 3 towards the apex for 10 s and then down for 6 s. The
#   wedge narrows (half-width 0.79 m at x = 0.9). Robot 2 slides along the upper line, then
#   robot 3 along the lower line, where it rests at the end. A wedge row is at h < 0.01 on
#   36 % of the ticks after t = 10 s, and no robot leaves the wedge. Min h (counted): cm
#   9e-6, oa 0.49, arena 0.002, wedge 0.0016. No fallbacks.
# Deviations from the thesis:
#   - Scripted human instead of the keyboard (simulate has no keyboard). The legs are key
#     combinations at 0.5 m/s; the first key comes at t = 10 s (timing made up).
#   - safety.margin 0.001, for the same reason and with the same choice as S9: the CM rows
#     start negative, and cm:2-3 would otherwise never be counted.
#   - Starts: the thesis spawn, as S9, although robot 2 starts outside the wedge and robot
#     1 outside the arena. Their rows count from the tick they first reach h >= 0.
#   - max_speed 1 m/s (the thesis had none). Never binds (peak 0.68 m/s).
#   - True positions instead of mocap; exact single-integrator plant.
name: s10_k3_wedge
description: "S10 K3 + wedge k 0.375 c 1.125 (draft Fig. 2.10), human on robot 3; all robots stay in the wedge"
robots:
  start: [[-2.0, 0.5], [-0.5, 1.7], [0.0, -1.0]]   # as S9
formation:
  shape: [[0, 0], [0.75, 0.75], [0.75, -0.75]]     # K3
  edges: [[1, 2], [1, 3], [2, 3]]
  gain: 1.0
safety:
  alpha: 1.0
  communication: {radius: 1.0}
  collision: {radius: 0.5, pairs: edges}
  arena: {x: [-1.4, 2.0], y: [-3.0, 1.8]}
  wedge: {slope: 0.375, offset: 1.125}   # upper: y <= 1.125 - 0.375 x ; lower: y >= -1.125 + 0.375 x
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
      - {t: 10, v: [0.5, 0]}      # up: towards the apex; robot 2 meets the upper line
      - {t: 20, v: [0, -0.5]}     # right: down into the lower line
      - {t: 26, v: [0, 0]}        # released; robot 3 rests on the lower line
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
