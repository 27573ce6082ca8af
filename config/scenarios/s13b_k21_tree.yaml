# S13b, 21 robots on the 20-edge tree E21 with CM and OA, a human on robot 21: a scaling test.
# Reproduces: the commented-out 21-robot lists in python_simulator/centralized/main.py
#   (thesis code, not a thesis figure). K21 formation, tree E21 (path 1-...-11; arm
#   12-13-14-15-16-6; arm 6-17-18-19-20-21), CM 2 m, OA 1.1 m on the edges, alpha 1, the
#   simulated human (rectangle at 2 m/s, legs of 5 s from t = 5 s to 25 s) on robot 21,
#   uniform random starts in [-7.5, 7.5]^2, 50 Hz, 30 s. docs/scenarios.md, shipped-scenario S13b.
# What you should see: from the random starts every CM row is far outside its safe set (h down
#   to -193). The CBFs pull the tree together at rate alpha, and each CM row is counted from
#   the tick it first reaches h >= 0 (all by t = 6.1 s). The diagonal arm edges (desired 2.83
#   m) are held just inside the 2 m radius, which squeezes the K21, and the path edges
#   (desired exactly 2 m) settle a little shorter. While the human drives robot 21 round its
#   rectangle, the lower arm is dragged along, with CM active on its edges (h < 0.12 on 41-42
#   % of the ticks after t = 5 s for edges 19-20 and 20-21). Min h (counted): cm 0.0002,
#   oa 0.1003. Filter active on 60 % of robot-ticks; no fallbacks.
# Deviations from the thesis:
#   - Random starts are drawn once and written out, not drawn anew on every run. They come
#     from this loop, which took the 60th draw:
#       rng = numpy.random.default_rng(21)
#       while True:
#           P = numpy.round(rng.uniform(-7.5, 7.5, size=(21, 2)), 2)
#           if scipy.spatial.distance.pdist(P).min() >= 1.1: break
#     So no two robots start within the 1.1 m collision radius (closest pair 1.22 m).
#     s13_k21_allpairs.yaml uses the same starts.
#   - safety.margin 0.1, for two sampled-data reasons (docs/scenarios.md):
#     (1) the four upper-arm edges (12-13 ... 15-16) want 2.83 m but are capped at 2 m, and
#         they approach the boundary from outside; with the exact filter they never reach
#         h >= 0 and are never counted;
#     (2) while the human drags robot 21, edge 20-21 slides along its CM boundary with a
#         tangential relative speed of about 0.8 m/s. The zero-order hold then dips h to
#         about -dt v_t^2 / alpha = -0.014 (measured -0.0145, 40 violating ticks).
#     For the centralized filter 0.01 is enough (min h cm -0.0045; 0.001 still violates at
#     -0.0135). The distributed methods (cbfmix simulate --method admm|dual) slide the arm
#     faster: with 0.01, admm at K = 10 dips edges 14-15 and 15-16 to -0.046 (83 violating
#     ticks, all with certified commands: a pure sampled-data dip). 0.1 is the smallest power
#     of ten with zero violations for the centralized filter, admm at K = 1, 3, 10 and dual at
#     K = 10 (dual at K = 1 and 3 still fails certification here: docs/distributed.md).
#     Reason (2) was measured with continuous-time rows (safety.sampled_data: off); the default
#     sampled-data rows do not dip under the hold.
#   - max_speed 4 m/s: the thesis simulators clipped each component to 10 after the filter
#     (which breaks the CBF guarantee); here the bound is inside the QP. It never binds in this
#     run (peak 3.5 m/s; with safety.sampled_data: off the run is the same with 4 and with 10).
#     It also sizes the sampled-data rows' bound of the hold on CM rows, 8 max_speed^2
#     (docs/safety-filter.md): with 10 m/s the CM pairs entering their disc are asked to close
#     at up to 4 m/s and the start transient is infeasible (222 ticks with RELAXED robots).
#   - No arena: the thesis simulator drew a +-15 m arena but did not enforce it.
#   - Method: centralized (the reference filter), integrated at 200 Hz.
name: s13b_k21_tree
description: "S13b 21 robots on the tree E21, CM 2 / OA 1.1, human on robot 21 (rectangle 2 m/s): scaling test"
robots:
  start: [[1.84, 5.52], [2.63, 2.43], [7.50, -4.15], [-3.32, 4.80], [-5.06, 4.05], [1.28, -2.44], [-4.59, -4.25], [-7.37, 0.23], [3.63, -3.23], [-6.12, 0.77], [-0.92, 7.19], [6.07, 3.18], [-1.49, -0.49], [-0.48, 4.09], [2.01, -3.49], [-2.83, -5.84], [-6.98, -5.29], [-2.94, -7.06], [4.65, -5.13], [-1.64, -3.89], [-1.96, 2.77]]
formation:
  shape: [[0, 10], [0, 8], [0, 6], [0, 4], [0, 2], [0, 0], [0, -2], [0, -4], [0, -6], [0, -8], [0, -10], [10, 10], [8, 8], [6, 6], [4, 4], [2, 2], [2, -2], [4, -4], [6, -6], [8, -8], [10, -10]]
  edges: [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7], [7, 8], [8, 9], [9, 10], [10, 11], [12, 13], [13, 14], [14, 15], [15, 16], [16, 6], [6, 17], [17, 18], [18, 19], [19, 20], [20, 21]]
safety:
  alpha: 1.0
  communication: {radius: 2.0}
  collision: {radius: 1.1, pairs: edges}
  max_speed: 4.0
  tolerance: 0.01
  margin: 0.1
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
