# Two robots that can both carry the part from `inlet` to `outlet`; pinned safety terms make
# their costs differ below 1e-3, so only exact costs tell which one is cheaper.
cell: two_robots
locations:
  inlet: {position: [0.0, 0.0, 0.0]}
  outlet: {position: [0.5, 0.0, 0.0]}
paths:
  belt: {between: [inlet, outlet]}
parts:
  part: {weight: 1.0, at: inlet}
goal:
  - {kind: part, at: outlet}
agents:
  ra:
    kind: robot
    payload: 3.0
    reach: 2.0
    at: inlet
    reachability: {inlet: 100, outlet: 100, belt: 100}
  rb:
    kind: robot
    payload: 3.0
    reach: 2.0
    at: inlet
    reachability: {inlet: 100, outlet: 100, belt: 100}
pinned:  # C = 1 + C_S: ra picks and places for 1.0004 each, rb for 1.0007 and 1.0 (1e-4 less)
  - {agents: [ra, rb], actions: [move], places: [belt], terms: {C_S: 0}}
  - {agents: [ra], actions: [pick, place], places: [inlet, outlet], terms: {C_S: 0.0004}}
  - {agents: [rb], actions: [pick], places: [inlet], terms: {C_S: 0.0007}}
  - {agents: [rb], actions: [place], places: [outlet], terms: {C_S: 0}}
