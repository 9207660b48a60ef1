# The paper's Section V experiment (Chen and Pan): two Franka arms and one worker assemble a
# ring onto a base part and bring the finished part to storage_3.
#
# Positions are in metres in the cell frame. They are chosen so that each robot's range
# (a sphere of `reach` around its base) covers exactly the places the paper says it covers.
# Reachability indices D are the paper's. D at storage_1/storage_2 is printed only as "> 60";
# 96 is the value that the paper's own worker safety figure (2.976 = (3 + 0.1) * 96 / 100)
# implies.
cell: paper_cell
description: Two arms and one worker assemble base + ring and store the finished part.

gains:
  K_C: 3.0        # intersection gain: a worker whose trajectory crosses a robot's range
  C_H: 0.2        # cooperation criterion for humans
  C_R: 1.0        # cooperation criterion for robots
  C_K:            # risk gain per agent kind and action type
    robot: {pick: 0.4, place: 0.4, move: 0.6}
    human: {pick: 0.1, place: 0.1, move: 0.4}

locations:
  storage_1: {position: [0.20, -0.40, 0.10]}
  storage_2: {position: [0.80, -0.40, 0.10]}
  storage_3: {position: [0.20, 0.80, 0.10]}
  workspace: {position: [0.50, 0.00, 0.10]}

paths:
  path_1: {between: [storage_1, workspace], waypoints: [[0.35, -0.20, 0.20]]}
  path_2: {between: [storage_2, workspace], waypoints: [[0.65, -0.20, 0.20]]}
  path_3: {between: [workspace, storage_3], waypoints: [[0.35, 0.40, 0.20]]}

parts:
  base: {weight: 0.135, at: storage_1, count: 1}   # count is per cycle
  ring: {weight: 0.073, at: storage_2, count: 1}

products:
  finished_part: {host: base, add: [ring], at: workspace}

goal:
  - {kind: finished_part, at: storage_3, count: 1}   # per cycle

agents:
  robot1:
    kind: robot
    payload: 3.0
    reach: 0.855
    base: {position: [0.0, 0.0, 0.0]}
    at: storage_1
    reachability: {storage_1: 96, workspace: 55.5, storage_3: 11.1, path_1: 55.5, path_3: 11.1}
  robot2:
    kind: robot
    payload: 3.0
    reach: 0.855
    base: {position: [1.0, 0.0, 0.0]}
    at: workspace
    reachability: {storage_2: 96, workspace: 55.5, path_2: 55.5}
    # robot2 does not know where the base part lies on the workspace until a worker guides it.
    requires: {place: {workspace: base_pose_at_workspace}}
  worker:
    kind: human
    strength: 23.0
    at: storage_3

# How the daemon runs the cell. Every field is optional and these values are the defaults;
# durations are seconds, scaled by `shopfloor run --time-scale`.
execution:
  durations: {pick: 3.0, place: 3.0, assemble: 4.0, move: 6.0, cooperate: 10.0}
  timeout_factor: 4.0      # an action times out after duration * factor + heartbeat_timeout
  heartbeat_period: 0.5    # s between an agent's heartbeats
  heartbeat_timeout: 3.0   # s without one and the agent is unreachable
  recovery_grace: 15       # s an unreachable agent keeps its actions before it is lost
  max_order_count: 100     # goal units one order may add
  max_open_goals: 1000     # goal units not yet reached, orders included
  human_timeout: 120       # wall-clock s a worker has to answer an order (not time-scaled)

# What a failure costs an agent (these values are the defaults). An action that failed bans
# its (agent, action, place) from plans until `after_actions` other actions succeeded or
# `after_seconds` passed, whichever comes first (`ban: never`: until an operator lifts it
# with `shopfloor unban` or `shopfloor service in`). The same failure more than `attempts`
# times in a row takes the agent out of service until an operator puts it back.
# An action interrupted by a restart of its agent is no failure: it is tried again.
retry:
  attempts: 3              # the same failure in a row before an agent goes out of service
  backoff: 1.0             # s a failed agent waits for new work; doubles with each failure
  ban: {after_actions: 10, after_seconds: 60}
  # agents: {robot1: {attempts: 1, ban: never}}   # an agent's own rule

# Table I of the paper, as printed. Several of its figures cannot be derived from the paper's
# own equations (e.g. robot1's safety 0 at storage_1 although D > 60); pinning them makes
# Tables II and III come out exactly. `shopfloor costs --computed` ignores these pins.
pinned:
  - {agents: [robot1], actions: [pick, place], places: [storage_1], terms: {R_R: 0, C_S: 0}}
  - {agents: [robot1], actions: [pick, place], places: [storage_3], terms: {R_R: 9.09, C_S: 0}}
  - {agents: [robot1, robot2], actions: [pick, place], places: [workspace],
     terms: {R_R: 0.455, C_S: 0.637}}
  - {agents: [robot2], actions: [pick, place], places: [storage_2], terms: {R_R: 0, C_S: 0}}
  - {agents: [worker], actions: [pick, place], places: [storage_1, storage_2],
     terms: {C_S: 2.976}}
  - {agents: [worker], actions: [pick, place], places: [storage_3], terms: {C_S: 0.404}}
  - {agents: [worker], actions: [pick, place], places: [workspace], terms: {C_S: 0.637}}
  - {agents: [robot1], actions: [move], places: [path_1], terms: {R_R: 0, C_S: 0.637}}
  - {agents: [robot1], actions: [move], places: [path_3], terms: {R_R: 9.09, C_S: 0}}
  - {agents: [robot2], actions: [move], places: [path_2], terms: {R_R: 0, C_S: 0.637}}
  - {agents: [worker], actions: [move], places: [path_1, path_2], terms: {C_S: 2.976}}
  - {agents: [worker], actions: [move], places: [path_3], terms: {C_S: 0.637}}
