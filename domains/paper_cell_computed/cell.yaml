# The paper's Section V cell (see ../paper_cell/cell.yaml) with every reachability index D
# computed from the Panda's URDF (capability map, runtime/capability.py) instead of entered.
#
# Bases and storages are placed so that the maps reproduce the paper's pattern:
#   robot1: storage_1 best (D > 60), workspace suitable (20 < D <= 60), storage_3 unsuitable
#           (D <= 20), storage_2 out of reach (D = 0);
#   robot2: storage_2 best, workspace suitable, storage_1 and storage_3 out of reach.
# In each robot's base frame (z up, x ahead): a storage 0.40 m to the side at table height is
# in the best region, the workspace 0.72 m ahead is suitable (the paper's 55.5), and
# storage_3 0.90 m to the side is at the edge of reach. robot2 faces robot1 (yaw pi), so the
# shared workspace lies straight ahead of both. No term is pinned: `shopfloor costs` shows the
# computed figures. `shopfloor capability domains/paper_cell_computed` prints D per place.
cell: paper_cell_computed
description: The paper cell with reachability from the robots' kinematics (capability maps).

gains:
  K_C: 3.0
  C_H: 0.2
  C_R: 1.0
  C_K:
    robot: {pick: 0.4, place: 0.4, move: 0.6}
    human: {pick: 0.1, place: 0.1, move: 0.4}

locations:
  storage_1: {position: [0.00, -0.40, 0.10]}
  storage_2: {position: [1.44, -0.40, 0.10]}
  storage_3: {position: [0.00, 0.90, 0.10]}
  workspace: {position: [0.72, 0.00, 0.10]}

paths:
  path_1: {between: [storage_1, workspace], waypoints: [[0.40, -0.30, 0.20]]}
  path_2: {between: [storage_2, workspace], waypoints: [[1.04, -0.30, 0.20]]}
  path_3: {between: [workspace, storage_3], waypoints: [[0.50, 0.55, 0.20]]}

parts:
  base: {weight: 0.135, at: storage_1, count: 1}
  ring: {weight: 0.073, at: storage_2, count: 1}

products:
  finished_part: {host: base, add: [ring], at: workspace}

goal:
  - {kind: finished_part, at: storage_3, count: 1}

agents:
  robot1:
    kind: robot
    model: panda
    payload: 3.0
    reach: 1.0   # outer bound (also the worker's intersection test); the map decides D
    base: {position: [0.0, 0.0, 0.0], rpy: [0.0, 0.0, 0.0]}
    at: storage_1
    reachability: computed
  robot2:
    kind: robot
    model: panda
    payload: 3.0
    reach: 1.0
    base: {position: [1.44, 0.0, 0.0], rpy: [0.0, 0.0, 3.141592653589793]}
    at: workspace
    reachability: computed
    # robot2 does not know where the base part lies on the workspace until a worker guides it.
    requires: {place: {workspace: base_pose_at_workspace}}
  worker:
    kind: human
    strength: 23.0
    at: storage_3

execution:
  durations: {pick: 3.0, place: 3.0, assemble: 4.0, move: 6.0, cooperate: 10.0}
  timeout_factor: 4.0
  heartbeat_period: 0.5
  heartbeat_timeout: 3.0
