# The thesis's K formation (five robots, star graph E*) with a human steering robot 5.
# Reproduces: thesis Sec. 5.1.1 (S3 in the shipped-scenario table of docs/scenarios.md): Gazebo K with CM 3 m and OA 0.9 m,
# the human drives robot 5 around a rectangle (the simulated-human legs of the thesis code).
# What you should see: the K forms; while the human pushes, robot 5 drags the team and the
# CM/OA barriers spike towards zero but never cross it; after t = 25 s the formation settles.
name: k5_huil
robots:
  start: [[-1.0, 3.0], [0.0, 0.0], [0.0, -3.0], [3.0, 3.0], [3.0, -2.0]]
  start_yaw: [0, 0, 0, 0, 0]
formation:
  shape: [[0, 2], [0, 0], [0, -2], [2, 2], [2, -2]]
  edges: [[1, 2], [2, 3], [2, 4], [2, 5]]
  gain: 1.0
safety:
  alpha: 1.0
  communication: {radius: 3.0}
  collision: {radius: 0.9, pairs: edges}
  arena: {x: [-5.0, 5.0], y: [-5.0, 5.0]}
  max_speed: 2.0
  tolerance: 0.01
human:
  robot: 5
  gain: 1.0
  nominal_gain: 1.0
  priority: 1.0
  input:
    script: [{t: 5, v: [0, -1]}, {t: 10, v: [1, 0]}, {t: 15, v: [0, 1]}, {t: 20, v: [-1, 0]}, {t: 25, v: [0, 0]}]
control: {rate_hz: 50, method: centralized}
sim: {rate_hz: 200, duration_s: 30, seed: 0}
