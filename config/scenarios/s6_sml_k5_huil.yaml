# S6, SML experiment 1: five NEXUS robots in the K5b formation on E6, a human on robot 5.
# Reproduces: thesis experiment 1 in the SML lab (mocap, real NEXUS robots); source
#   launch/SML/k5_cbf_huil.launch and src/SML/k_cbf_huil.py @3a2f4a6: CM 1.0 m, OA 0.7 m,
#   arena x [-1.9, 1.9], y [-3.1, 2.0] (the node's numbers; the thesis text prints
#   [-2, 2] x [-3, 2]), teleop rates forward = backward = 1 m/s, lateral 0.5 m/s, 50 Hz.
#   docs/scenarios.md, shipped-scenario S6.
# What you should see: K5b wants edges 24 and 25 at 1.25 m, beyond the 1.0 m communication
#   radius. CM holds edge 24 at 1.0 m for the whole run, and edge 25 whenever the human is not
#   pushing robot 5 inwards (62 % of the ticks after t = 5 s). The squeeze pushes edge 12 or
#   23 onto its 0.7 m collision radius. Some CM row and some OA row are active on every tick
#   (filter active on 96 % of robot-ticks). The human drives robot 5 forward, right, then back
#   across the lab until robot 1 meets the x_min wall. The whole K follows at about 0.2 m/s (a
#   fifth of the key rate: robot 5 is locked in the squeezed K). Min h: cm -0.0006
#   (sampled-data, inside the tolerance), oa 1e-6, arena 0.0003. No fallbacks.
# Deviations from the thesis:
#   - Scripted human instead of the keyboard (simulate has no keyboard). The legs are key
#     combinations at the thesis's teleop rates (u_x in {-1, 0, 1}, u_y in {-0.5, 0, 0.5}).
#     The timing is made up.
#   - Starts: the lab run started from wherever mocap saw the robots, and there is no Gazebo
#     spawn for this node. The starts below are a plausible hand-placed loose K5b near the
#     arena centre, chosen so that every row (CM, OA, arena) is >= 0 at t = 0 and is
#     therefore counted from the first tick.
#   - max_speed 1 m/s: the thesis nodes applied the QP output unbounded. 1 m/s is the
#     fastest teleop key, so a key alone is never clipped. It also bounds the tangential
#     speed that drives the sampled-data dip (docs/scenarios.md). It never binds here (peak
#     0.44 m/s).
#   - True positions at 50 Hz instead of mocap; exact single-integrator plant.
name: s6_sml_k5_huil
description: "S6 SML exp. 1: K5b on E6, CM 1 / OA 0.7, SML arena, human on robot 5; edges 24, 25 held at 1.0 m"
robots:
  start: [[-0.9, 0.4], [-0.7, -0.4], [-0.9, -1.2], [0.0, 0.0], [0.0, -0.9]]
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
human:
  robot: 5
  gain: 1.0
  nominal_gain: 1.0
  priority: 1.0
  input:
    keyboard: {forward: 1.0, backward: 1.0, lateral: 0.5, hold_s: 0.4, rate_hz: 50}
    script:
      - {t: 5, v: [1, 0]}         # up (+x)
      - {t: 8, v: [0, 0]}         # released
      - {t: 9, v: [0, -0.5]}      # right (-y)
      - {t: 12, v: [-1, 0]}       # down (-x), held until robot 1 is at the x_min wall
      - {t: 23, v: [0, 0.5]}      # left (+y)
      - {t: 26, v: [0, 0]}        # released
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
