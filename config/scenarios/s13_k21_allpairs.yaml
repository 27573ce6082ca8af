# S13, 21 robots with collision avoidance between all 210 pairs, a human on robot 21.
# Reproduces: the 21-robot run of the thesis video; source python_simulator/distributed/main.py
#   @cab3f03 with the K21 comment: K21 formation, the complete graph K_21 as formation graph
#   (so OA covers every pair), OA 1.1 m only (no CM), alpha 1, the simulated human (rectangle
#   at 2 m/s, legs of 5 s from t = 5 s to 25 s) on robot 21, uniform random starts in
#   [-7.5, 7.5]^2. docs/scenarios.md, shipped-scenario S13.
# What you should see: the complete-graph nominal is strong (degree 20: |u_nom| up to 370 m/s
#   at t = 0), so the robots run at the 10 m/s bound for about 2 s and the team is in K21 by
#   about t = 5 s. OA rows go active where paths cross during this transient (min h oa 0.023
#   at t = 3.6 s), and no two robots come closer than 1.1 m. Once the formation is reached the
#   filter goes inactive (active on 0-0.2 % of robot-ticks after t = 10 s). The human barely
#   deflects robot 21 (20 neighbours pull it back), and the whole K21 translates with it.
#   Filter active on 17 % of robot-ticks; no fallbacks.
# Deviations from the thesis:
#   - Method: centralized (the reference filter) instead of the thesis's distributed method
#     (d), and sim at 200 Hz instead of 400 Hz.
#   - Random starts are drawn once and written out, not drawn anew on every run. They are the
#     same as in s13b_k21_tree.yaml (see there for the exact numpy loop, seed 21): no two
#     robots start within 1.1 m.
#   - max_speed 10 m/s: the thesis simulator clipped each component to 10 after the filter
#     (which breaks the CBF guarantee); here the bound is inside the QP. It binds during the
#     first 2 s.
#   - pairs: all with the complete graph as edges: every pair is in the formation graph
#     anyway. With CM off, this matches the thesis's OA-only run.
#   - No margin: OA is convex in the positions, so a zero-order hold only helps it.
name: s13_k21_allpairs
description: "S13 21 robots, OA 1.1 m between all 210 pairs, human on robot 21 (rectangle 2 m/s): no collisions"
robots:
  start: [[1.84, 5.52], [2.63, 2.43], [7.50, -4.15], [-3.32, 4.80], [-5.06, 4.05], [1.28, -2.44], [-4.59, -4.25], [-7.37, 0.23], [3.63, -3.23], [-6.12, 0.77], [-0.92, 7.19], [6.07, 3.18], [-1.49, -0.49], [-0.48, 4.09], [2.01, -3.49], [-2.83, -5.84], [-6.98, -5.29], [-2.94, -7.06], [4.65, -5.13], [-1.64, -3.89], [-1.96, 2.77]]
formation:
  shape: [[0, 10], [0, 8], [0, 6], [0, 4], [0, 2], [0, 0], [0, -2], [0, -4], [0, -6], [0, -8], [0, -10], [10, 10], [8, 8], [6, 6], [4, 4], [2, 2], [2, -2], [4, -4], [6, -6], [8, -8], [10, -10]]
  edges: [
    [1, 2], [1, 3], [1, 4], [1, 5], [1, 6], [1, 7], [1, 8], [1, 9], [1, 10], [1, 11], [1, 12], [1, 13], [1, 14], [1, 15], [1, 16], [1, 17], [1, 18], [1, 19], [1, 20], [1, 21],
    [2, 3], [2, 4], [2, 5], [2, 6], [2, 7], [2, 8], [2, 9], [2, 10], [2, 11], [2, 12], [2, 13], [2, 14], [2, 15], [2, 16], [2, 17], [2, 18], [2, 19], [2, 20], [2, 21],
    [3, 4], [3, 5], [3, 6], [3, 7], [3, 8], [3, 9], [3, 10], [3, 11], [3, 12], [3, 13], [3, 14], [3, 15], [3, 16], [3, 17], [3, 18], [3, 19], [3, 20], [3, 21],
    [4, 5], [4, 6], [4, 7], [4, 8], [4, 9], [4, 10], [4, 11], [4, 12], [4, 13], [4, 14], [4, 15], [4, 16], [4, 17], [4, 18], [4, 19], [4, 20], [4, 21],
    [5, 6], [5, 7], [5, 8], [5, 9], [5, 10], [5, 11], [5, 12], [5, 13], [5, 14], [5, 15], [5, 16], [5, 17], [5, 18], [5, 19], [5, 20], [5, 21],
    [6, 7], [6, 8], [6, 9], [6, 10], [6, 11], [6, 12], [6, 13], [6, 14], [6, 15], [6, 16], [6, 17], [6, 18], [6, 19], [6, 20], [6, 21],
    [7, 8], [7, 9], [7, 10], [7, 11], [7, 12], [7, 13], [7, 14], [7, 15], [7, 16], [7, 17], [7, 18], [7, 19], [7, 20], [7, 21],
    [8, 9], [8, 10], [8, 11], [8, 12], [8, 13], [8, 14], [8, 15], [8, 16], [8, 17], [8, 18], [8, 19], [8, 20], [8, 21],
    [9, 10], [9, 11], [9, 12], [9, 13], [9, 14], [9, 15], [9, 16], [9, 17], [9, 18], [9, 19], [9, 20], [9, 21],
    [10, 11], [10, 12], [10, 13], [10, 14], [10, 15], [10, 16], [10, 17], [10, 18], [10, 19], [10, 20], [10, 21],
    [11, 12], [11, 13], [11, 14], [11, 15], [11, 16], [11, 17], [11, 18], [11, 19], [11, 20], [11, 21],
    [12, 13], [12, 14], [12, 15], [12, 16], [12, 17], [12, 18], [12, 19], [12, 20], [12, 21],
    [13, 14], [13, 15], [13, 16], [13, 17], [13, 18], [13, 19], [13, 20], [13, 21],
    [14, 15], [14, 16], [14, 17], [14, 18], [14, 19], [14, 20], [14, 21],
    [15, 16], [15, 17], [15, 18], [15, 19], [15, 20], [15, 21],
    [16, 17], [16, 18], [16, 19], [16, 20], [16, 21],
    [17, 18], [17, 19], [17, 20], [17, 21],
    [18, 19], [18, 20], [18, 21],
    [19, 20], [19, 21],
    [20, 21]
  ]
safety:
  alpha: 1.0
  collision: {radius: 1.1, pairs: all}
  max_speed: 10.0
  tolerance: 0.01
human:
  robot: 21
  gain: 1.0
  nominal_gain: 1.0
  priority: 1.0
  input:
    # the thesis simulators' simulated human: zero for T/6, four 5 s legs at 2 m/s, zero for T/6
    script: [{t: 5, v: [0, -2]}, {t: 10, v: [2, 0]}, {t: 15, v: [0, 2]}, {t: 20, v: [-2, 0]}, {t: 25, v: [0, 0]}]
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
