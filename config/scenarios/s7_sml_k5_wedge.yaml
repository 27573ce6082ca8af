# S7, SML experiment 2: five robots in the K5c formation on E*, kept inside a wedge.
# Reproduces: thesis experiment 2 in the SML lab; source launch/SML/k5_cbf_huil_wedge.launch and
#   src/SML/k_cbf_huil_wedge.py (Jul 2022 -> HEAD): CM 1.0 m, OA 0.5 m, arena x [-1.9, 1.8],
#   y [-2.9, 2.0], wedge slope k = 2.5/4 = 0.625 and offset c = 1.25 (apex at (2, 0)), robot 5
#   on the keyboard at 0.5 m/s. docs/scenarios.md, shipped-scenario S7.
# What you should see: the human drives robot 5 towards the apex, then diagonally down, then
#   back. Robots 4 and 5 slide along the upper and lower wedge lines (a wedge row is active on
#   69 % of the ticks after t = 5 s) and every robot stays inside the wedge (min h wedge
#   4e-7). K5c wants edges 24 and 25 at 1.06 m, so CM holds them at 1.0 m whenever the wedge
#   does not squeeze them shorter (35-45 % of the ticks after t = 5 s; min h cm -0.0001).
#   Pushing robot 5 back towards robot 2 brings OA close (min h oa 0.008). Arena rows stay far
#   (min h 0.46): the wedge is the binding set.
# Deviations from the thesis:
#   - Scripted human instead of the keyboard (simulate has no keyboard). The legs are key
#     combinations at 0.5 m/s; the timing is made up.
#   - Starts: the Gazebo spawn listed for this launch, (-1, 1.7), (0, 0), (0, -1.7), (2, 1.7),
#     (2, -1.7), lies outside this arena (x = 2 > x_max = 1.8), outside the wedge (robots 4
#     and 5 are 1.7 m off the axis at the apex) and outside CM (edges 24 and 25 are 2.6 m).
#     The starts below are that spawn scaled by 0.35 about robot 2. They are inside every
#     set at t = 0, so every row, the wedge included, is counted from the first tick.
#   - max_speed 1 m/s (the thesis nodes had none). It never binds (peak 0.51 m/s).
#   - True positions at 50 Hz instead of mocap; exact single-integrator plant.
name: s7_sml_k5_wedge
description: "S7 SML exp. 2: K5c on E*, CM 1 / OA 0.5, wedge k 0.625 c 1.25, human on robot 5; all stay in the wedge"
robots:
  start: [[-0.35, 0.595], [0.0, 0.0], [0.0, -0.595], [0.7, 0.595], [0.7, -0.595]]   # 0.35 x Gazebo spawn
formation:
  shape: [[0, 0.75], [0, 0], [0, -0.75], [0.75, 0.75], [0.75, -0.75]]   # K5c
  edges: [[1, 2], [2, 3], [2, 4], [2, 5]]                              # E*
  gain: 1.0
safety:
  alpha: 1.0
  communication: {radius: 1.0}
  collision: {radius: 0.5, pairs: edges}
  arena: {x: [-1.9, 1.8], y: [-2.9, 2.0]}
  wedge: {slope: 0.625, offset: 1.25}   # upper: y <= 1.25 - 0.625 x ; lower: y >= -1.25 + 0.625 x
  max_speed: 1.0
  tolerance: 0.01
human:
  robot: 5
  gain: 1.0
  nominal_gain: 1.0
  priority: 1.0
  input:
    keyboard: {forward: 0.5, backward: 0.5, lateral: 0.5, hold_s: 0.4, rate_hz: 50}
    script:
      - {t: 5, v: [0.5, 0]}       # up: towards the apex
      - {t: 12, v: [0.5, -0.5]}   # up + right: into the lower wedge line
      - {t: 16, v: [0, 0]}        # released
      - {t: 17, v: [-0.5, 0]}     # down: back from the apex
      - {t: 21, v: [-0.5, 0.5]}   # down + left: towards robot 2
      - {t: 25, v: [0, 0]}        # released
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
