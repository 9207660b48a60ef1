# Malformed on purpose: expect "retry.backoff: must be positive"
cell: paper_cell
description: Two arms and one worker assemble base + ring and store the finished part.
gains:
  K_C: 3.0
  C_H: 0.2
  C_R: 1.0
  C_K:
    robot:
      pick: 0.4
      place: 0.4
      move: 0.6
    human:
      pick: 0.1
      place: 0.1
      move: 0.4
locations:
  storage_1:
    position:
    - 0.2
    - -0.4
    - 0.1
  storage_2:
    position:
    - 0.8
    - -0.4
    - 0.1
  storage_3:
    position:
    - 0.2
    - 0.8
    - 0.1
  workspace:
    position:
    - 0.5
    - 0.0
    - 0.1
paths:
  path_1:
    between:
    - storage_1
    - workspace
    waypoints:
    - - 0.35
      - -0.2
      - 0.2
  path_2:
    between:
    - storage_2
    - workspace
    waypoints:
    - - 0.65
      - -0.2
      - 0.2
  path_3:
    between:
    - workspace
    - storage_3
    waypoints:
    - - 0.35
      - 0.4
      - 0.2
parts:
  base:
    weight: 0.135
    at: storage_1
    count: 1
  ring:
    weight: 0.073
    at: storage_2
    count: 1
products:
  finished_part:
    host: base
    add:
    - ring
    at: workspace
goal:
- kind: finished_part
  at: storage_3
  count: 1
agents:
  robot1:
    kind: robot
    payload: 3.0
    reach: 0.855
    base:
      position:
      - 0.0
      - 0.0
      - 0.0
    at: storage_1
    reachability:
      storage_1: 96
      workspace: 55.5
      storage_3: 11.1
      path_1: 55.5
      path_3: 11.1
  robot2:
    kind: robot
    payload: 3.0
    reach: 0.855
    base:
      position:
      - 1.0
      - 0.0
      - 0.0
    at: workspace
    reachability:
      storage_2: 96
      workspace: 55.5
      path_2: 55.5
    requires:
      place:
        workspace: base_pose_at_workspace
  worker:
    kind: human
    strength: 23.0
    at: storage_3
execution:
  durations:
    pick: 3.0
    place: 3.0
    assemble: 4.0
    move: 6.0
    cooperate: 10.0
  timeout_factor: 4.0
  heartbeat_period: 0.5
  heartbeat_timeout: 3.0
retry:
  backoff: 0
pinned:
- agents:
  - robot1
  actions:
  - pick
  - place
  places:
  - storage_1
  terms:
    R_R: 0
    C_S: 0
- agents:
  - robot1
  actions:
  - pick
  - place
  places:
  - storage_3
  terms:
    R_R: 9.09
    C_S: 0
- agents:
  - robot1
  - robot2
  actions:
  - pick
  - place
  places:
  - workspace
  terms:
    R_R: 0.455
    C_S: 0.637
- agents:
  - robot2
  actions:
  - pick
  - place
  places:
  - storage_2
  terms:
    R_R: 0
    C_S: 0
- agents:
  - worker
  actions:
  - pick
  - place
  places:
  - storage_1
  - storage_2
  terms:
    C_S: 2.976
- agents:
  - worker
  actions:
  - pick
  - place
  places:
  - storage_3
  terms:
    C_S: 0.404
- agents:
  - worker
  actions:
  - pick
  - place
  places:
  - workspace
  terms:
    C_S: 0.637
- agents:
  - robot1
  actions:
  - move
  places:
  - path_1
  terms:
    R_R: 0
    C_S: 0.637
- agents:
  - robot1
  actions:
  - move
  places:
  - path_3
  terms:
    R_R: 9.09
    C_S: 0
- agents:
  - robot2
  actions:
  - move
  places:
  - path_2
  terms:
    R_R: 0
    C_S: 0.637
- agents:
  - worker
  actions:
  - move
  places:
  - path_1
  - path_2
  terms:
    C_S: 2.976
- agents:
  - worker
  actions:
  - move
  places:
  - path_3
  terms:
    C_S: 0.637
