# S11, K3 avoiding a human-driven extra agent (robot 4 on the keyboard).
# Reproduces: draft Fig. 2.11 (no plots in the draft); source launch/SML/k3_cbf_extra_huil.launch:
#   S9's team, constraints and spawn, plus robot 4 as an extra agent with r_e = 1.0 m, driven
#   from the keyboard at 0.5 m/s by the node itself. No robot of the team is human-driven.
#   docs/scenarios.md, shipped-scenario S11.
# What you should see: the triangle gathers as in S9 (CM always active). From t = 5 s the
#   human walks up the right side of the arena, then left across the top towards the team,
#   stops, and walks back. The team yields down and to the left. Robot 1 ends against the
#   x_min wall, and OA and the arena come close (min h oa 0.019, arena 0.001). The closest
#   approach of the human is 1.41 m (min h extra 0.98). No fallbacks.
# Deviations from the thesis:
#   - The extra-agent rows use the worst-case robust term b = alpha h - 2(|dx| v_x + |dy| v_y)
#     with v = 0.5 m/s, the keyboard rate and so the true bound of a keyboard-driven agent.
#     The 2021 node used b = alpha h with no term for the human's motion, which does not
#     protect against a moving human.
#   - The human is a scripted extra agent (the schema has no keyboard input for extra
#     agents). Its legs are key combinations at 0.5 m/s. Its start (1.5, -2.5) is made up;
#     the spawn of robot 4 is not recorded.
#   - safety.margin 0.001, for the same reason and with the same choice as S9: the CM rows
#     start negative, and cm:2-3 would otherwise never be counted.
#   - max_speed 1 m/s (the thesis had none). Never binds (peak 0.68 m/s).
#   - safety.reaction_time 0.01: the extra-agent rows also hold for a robot whose command
#     starts up to 10 ms into its period (it stands still until then while the agent keeps
#     coming; docs/safety-filter.md, "Late commands and the extra agent"). With the plain rows
#     (reaction_time 0) every method breaks extra:1:2 once commands land 15-20 ms late, and
#     the team lets the human come to 1.17 m (min h extra 0.37).
#   - True positions instead of mocap; exact single-integrator plant.
name: s11_k3_extra
description: "S11 K3 (CM 1 / OA 0.5, 2021 SML arena) yields to an extra human agent (r 1 m, robust v 0.5)"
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
  max_speed: 1.0
  tolerance: 0.01
  margin: 0.001
  reaction_time: 0.01           # extra-agent rows that hold for a command up to 10 ms late
extra_agents:
  - start: [1.5, -2.5]
    radius: 1.0
    max_speed: [0.5, 0.5]       # keyboard rate, used by the robust term
    script:
      - {t: 5, v: [0, 0.5]}     # up the right side
      - {t: 12, v: [-0.5, 0]}   # left across the top, towards the team
      - {t: 15, v: [0, 0]}      # stops
      - {t: 17, v: [0.5, 0]}    # back right
      - {t: 20, v: [0, -0.5]}   # back down
      - {t: 26, v: [0, 0]}
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
