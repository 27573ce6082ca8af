# S8, SML experiment 3: the K5b team of S6 yields to a human-driven extra agent.
# Reproduces: thesis experiment 3 in the SML lab; source launch/SML/k5_cbf_extra_huil.launch and
#   src/SML/k_cbf_extra_huil.py @3a2f4a6: CM 1.0 m, OA 0.7 m, arena as S6, extra agent =
#   mocap body nexus5 (human_robot = 6) with r_e = 1.0 m and speed bound v = 0.8 m/s per
#   axis, 50 Hz. No robot of the team is human-driven. docs/scenarios.md, shipped-scenario S8.
# What you should see: the team first steps away from the standing human: the robust row
#   keeps a still human about 2.1 m away along an axis and 2.6 m on a diagonal (see below).
#   It then holds its squeezed K5b (CM on edges 24/25 and OA active on every tick, as in
#   S6). From t = 5 s the human walks down the right side of the lab and back up; the
#   formation shifts left, away from the human, and keeps its shape. Min h: extra 3.7
#   (closest approach 2.2 m), cm -0.00003, oa 4e-10, arena 0.21. No fallbacks.
# Deviations from the thesis:
#   - Extra-agent rows use the worst-case robust term b = alpha h - 2(|dx| v_x + |dy| v_y),
#     not the thesis's signed term. The node also subtracted r_e^2 twice; that is not done
#     here. With alpha = 1 and v = 0.8, a still human is kept where
#     |d|^2 - 1 >= 1.6 (|dx| + |dy|), i.e. at >= 2.08 m along an axis and >= 2.64 m on a
#     diagonal. In a 3.8 m x 5.1 m arena there is room only while the human stays near a
#     side. A human walking through the middle corners the team, the exact QP becomes
#     infeasible and the relaxed fallback lets CM give way. A trial path left along the top
#     and then down through the team gave 486 fallback robot-ticks and CM h down to -0.85.
#     So the human's path here keeps to the side.
#   - The human is a scripted extra agent: the schema has no keyboard input for extra
#     agents. The legs use the lateral key rate 0.5 m/s (the K5 teleop's u_y rate). A 1 m/s
#     forward key, the thesis's rate, would exceed the thesis's own 0.8 m/s bound, and the
#     schema rejects a script faster than max_speed.
#   - Starts: as in S6 (a plausible hand-placed K5b, every team row >= 0 at t = 0). The
#     human starts in the top-right corner (1.5, 1.7), 2.3 m from the nearest robot.
#   - max_speed 1 m/s, as in S6 (never binds; peak 0.31 m/s). True positions instead of
#     mocap; exact single-integrator plant.
name: s8_sml_k5_extra
description: "S8 SML exp. 3: K5b team (CM 1 / OA 0.7, SML arena) yields to an extra human agent (r 1 m, robust v 0.8)"
robots:
  start: [[-0.9, 0.4], [-0.7, -0.4], [-0.9, -1.2], [0.0, 0.0], [0.0, -0.9]]   # as S6
formation:
  shape: [[0, 0.75], [0, 0], [0, -0.75], [1, 0.75], [1, -0.75]]   # K5b
  edges: [[1, 2], [1, 4], [2, 3], [2, 4], [2, 5], [3, 5]]        # E6
  gain: 1.0
safety:
  alpha: 1.0
  communication: {radius: 1.0}
  collision: {radius: 0.7, pairs: edges}
  arena: {x: [-1.9, 1.9], y: [-3.1, 2.0]}
  max_speed: 1.0
  tolerance: 0.01
extra_agents:
  - start: [1.5, 1.7]
    radius: 1.0
    max_speed: [0.8, 0.8]       # the node's v_x = v_y bound, used by the robust term
    script:
      - {t: 5, v: [0, -0.5]}    # walks down the right side of the lab
      - {t: 14, v: [0, 0]}      # stops near the bottom-right corner
      - {t: 16, v: [0, 0.5]}    # walks back up
      - {t: 25, v: [0, 0]}      # stops where it started
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
