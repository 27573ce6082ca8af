# S1, the wide K: five robots on the star graph E* (edges 12, 23, 24, 25), no human.
# Reproduces: thesis Fig. 5.1 (Gazebo run "K_cm_oa"); source
#   launch/Simulated/cbf_formation_centralized.launch (CM 3 m, OA 0.9 m, alpha 1, 50 Hz,
#   Gazebo spawn points as below). See docs/scenarios.md, shipped-scenario S1.
# What you should see: the K5a formation forms from the spawn points within about 5 s. Three
#   edges (12, 24, 25) start longer than the 3 m communication radius, so their CM rows start
#   negative and are only counted once they have entered the safe set (CBFs pull them back at
#   rate alpha). Edge 23 starts exactly on the CM boundary (h = 0), which is the reported
#   min h for cm. The desired edges (2 m and 2.83 m) lie inside the
#   [0.9 m, 3 m] slab, so the barriers go inactive: |u - u_nom| is 0 from t = 1 s to the end.
# Deviations from the thesis:
#   - max_speed 2 m/s: the thesis node had no input bound (it applied the QP output directly).
#     In this run the bound never binds (peak |u_x|, |u_y| = 1.0 m/s), so the trajectory is
#     the unbounded one. The bound is a NEXUS-plausible limit in case the file is edited.
#   - No arena: the Gazebo run had none (k5_huil.yaml adds a +-5 m arena).
#   - Plant: exact single integrator p' = u at 200 Hz with a 50 Hz zero-order hold, not Gazebo.
name: s1_k_wide
description: "S1 wide K (thesis Fig. 5.1): CM 3 m / OA 0.9 m, no human; filter goes inactive"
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
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
