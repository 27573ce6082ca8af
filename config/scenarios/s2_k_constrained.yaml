# S2, the constrained K: as S1, but the communication radius is 1.3 m.
# Reproduces: thesis Fig. 5.2; source launch/Simulated/cbf_formation_centralized.launch
#   @4aa63b6 and the Nov 2021 progress note (CM 1.3 m, OA 0.9 m). docs/scenarios.md, shipped-scenario S2.
# What you should see: the desired K5a edges (2 m and 2.83 m) are longer than 1.3 m, so the K
#   cannot form. CM holds all four edges at the radius and the team settles into a shrunken K
#   (every edge about 1.3 m long). The CM rows stay active to the end: |u - u_nom| stays at
#   about 2.2 m/s (it does not go to 0 as it does in S1).
# Deviations from the thesis:
#   - safety.margin 0.001 (sampled-data opt-in, see docs/scenarios.md "Sampled-data effects").
#     Every edge starts longer than 1.3 m, so every CM row starts negative. The nominal keeps
#     pulling outwards, so with the exact filter each row only approaches its boundary from
#     outside: h -> 0- like h0*exp(-alpha t), and the zero-order hold keeps h just below 0.
#     Such a row never reaches h >= 0, so it is never counted, and the summary lists all four
#     CM rows under "never entered the safe set". The check would be empty.
#     With a margin m the filter aims at h = m > 0, so every row crosses 0 after about
#     ln(|h0|/m)/alpha s and is counted from then on. 0.001 is the smallest power of ten that
#     does this: all CM rows counted by t = 9.7 s, min h counted 3e-6 (cm) and 0.879 (oa).
#     It shifts the held edge length by 0.4 mm.
#   - max_speed 2 m/s (the thesis had none). Never binds here (peak 1.51 m/s).
#   - No arena; exact single-integrator plant at 200 Hz, 50 Hz zero-order hold.
name: s2_k_constrained
description: "S2 constrained K (thesis Fig. 5.2): CM 1.3 m / OA 0.9 m; CM stays active, |u - u_nom| > 0"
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
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
