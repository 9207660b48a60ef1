# Variant of ../paper_cell_computed_s3near: storage_3 stays 0.40 m to robot1's side, where it
# is in robot1's best region, but now sits under a shelf board (obstacle "shelf", 3 cm thick,
# its underside 7.5 cm above the storage). Only approaches from below and from the sides remain, and the arm
# must keep its links off the board, so the map among the cell's obstacles makes storage_3
# unsuitable for robot1. The finished parts then go back to the worker, as in the paper.
# robot2 counts as an obstacle for robot1 (and robot1 for robot2), parked in the Panda's
# ready pose. `shopfloor costs domains/paper_cell_computed_shelf --computed --json` names the
# shelf as what lowers robot1's D at storage_3.
cell: paper_cell_computed_shelf
description: The computed paper cell with storage_3 in robot1's best region, under a shelf.

obstacles:
  shelf: {box: [0.5, 0.5, 0.03], position: [0.0, 0.40, 0.19]}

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
  storage_3: {position: [0.00, 0.40, 0.10]}
  workspace: {position: [0.72, 0.00, 0.10]}

paths:
  path_1: {between: [storage_1, workspace], waypoints: [[0.40, -0.30, 0.20]]}
  path_2: {between: [storage_2, workspace], waypoints: [[1.04, -0.30, 0.20]]}
  path_3: {between: [workspace, storage_3], waypoints: [[0.40, 0.30, 0.20]]}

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
