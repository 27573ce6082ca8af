# S6b, SML K5 with the lab's obstacle: S6's team and arena, plus the static obstacle of the
#   later SML nodes, and a human on robot 5 who drives the team past it and back.
# Reproduces: the obstacle setting of the SML experiments (a point obstacle at
#   (-0.13, -0.14) m with safe distance 0.5 m in the centralized nodes, h = |p_i - c|^2 - r^2
#   on the robot centre); the team, graph, radii, arena and key rates are S6's
#   (docs/scenarios.md, shipped-scenario S6). The thesis has no 5-robot run with the obstacle,
#   so this file combines the two; the family and its row are in docs/algorithms.md.
# What you should see (trajectories.png, barriers.png): the human drives robot 5 up (+x) from
#   t = 3 s; the K follows and passes below the obstacle, robot 4 sliding along its rim
#   (obstacle:1:4 near zero from t = 5 s). From t = 10 s the human drives left (+y), which
#   pushes robots 1 and 4 into the disk: both stop on its rim and slide around it while the
#   rest of the K turns (obstacle:1:1 near zero from t = 10.6 s). From t = 16 s the human
#   drives down (-x) and the team comes back past the obstacle to the x_min wall, robot 4
#   sliding along the rim until t = 22 s. No robot centre ever gets closer to the obstacle's
#   centre than 0.50 m. Min h (sampled-data rows, the default): cm 0.0032, oa 1e-6, arena
#   0.0063, obstacle 0.0001; filter active on 96 % of robot-ticks; no fallbacks. The
#   filter keeps the robots out of the disk, it does not plan around it: what the team does
#   at the obstacle follows from the human's legs and the formation pulling on each robot.
# Deviations: as S6 (scripted human at the teleop rates, hand-placed starts inside every
#   safe set, max_speed 1 m/s, which never binds: peak 0.47 m/s; exact plant). The starts
#   are S6's shifted to (-0.8, -0.7), so the team begins in the lower left of the arena.
name: s6b_sml_k5_obstacle
description: "S6b SML K5b on E6 with the lab's obstacle (0.5 m at (-0.13, -0.14)), human on robot 5 drives the team past it and back"
robots:
  start: [[-1.7, -0.3], [-1.5, -1.1], [-1.7, -1.9], [-0.8, -0.7], [-0.8, -1.6]]
formation:
  shape: [[0, 0.75], [0, 0], [0, -0.75], [1, 0.75], [1, -0.75]]   # K5b
  edges: [[1, 2], [1, 4], [2, 3], [2, 4], [2, 5], [3, 5]]        # E6
  gain: 1.0
safety:
  alpha: 1.0
  communication: {radius: 1.0}
  collision: {radius: 0.7, pairs: edges}
  arena: {x: [-1.9, 1.9], y: [-3.1, 2.0]}
  obstacles:
    - {center: [-0.13, -0.14], radius: 0.5}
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
      - {t: 3, v: [1, 0]}         # up (+x)
      - {t: 10, v: [0, 0.5]}      # left (+y): robots 1 and 4 meet the obstacle
      - {t: 16, v: [-1, 0]}       # down (-x), back past the obstacle
      - {t: 25, v: [0, 0]}        # released
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
