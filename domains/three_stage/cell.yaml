# A product of four kinds in three stages: a housing gets a gear, a shaft and a cover, each
# from its own shelf. Two arms share the assembly fixture; robot2 does not know the housing's
# pose on the fixture until the worker guides it once. No terms are pinned: every cost comes
# from the equations.
cell: three_stage
description: Two arms and a worker mount gear, shaft and cover on a housing and store it.

gains:
  K_C: 3.0
  C_H: 0.2
  C_R: 1.0
  C_K:
    robot: {pick: 0.4, place: 0.4, move: 0.6}
    human: {pick: 0.1, place: 0.1, move: 0.4}

locations:
  housing_shelf: {position: [0.30, -0.50, 0.10]}
  gear_shelf: {position: [0.60, -0.50, 0.10]}
  shaft_shelf: {position: [0.90, -0.50, 0.10]}
  cover_shelf: {position: [1.20, -0.60, 0.10]}
  fixture: {position: [0.60, 0.00, 0.10]}
  outbox: {position: [0.30, 0.80, 0.10]}

paths:
  housing_path: {between: [housing_shelf, fixture]}
  gear_path: {between: [gear_shelf, fixture]}
  shaft_path: {between: [shaft_shelf, fixture]}
  cover_path: {between: [cover_shelf, fixture]}
  out_path: {between: [fixture, outbox], waypoints: [[0.45, 0.40, 0.20]]}

parts:
  housing: {weight: 1.2, at: housing_shelf}
  gear: {weight: 0.4, at: gear_shelf}
  shaft: {weight: 0.3, at: shaft_shelf}
  cover: {weight: 0.9, at: cover_shelf}

products:
  gearbox: {host: housing, add: [gear, shaft, cover], at: fixture}

goal:
  - {kind: gearbox, at: outbox}

agents:
  robot1:
    kind: robot
    payload: 3.0
    reach: 0.9
    base: {position: [0.0, 0.0, 0.0]}
    at: housing_shelf
    reachability: {housing_shelf: 90, gear_shelf: 45, fixture: 70, outbox: 25,
                   housing_path: 80, gear_path: 50, out_path: 30}
  robot2:
    kind: robot
    payload: 3.0
    reach: 0.9
    base: {position: [1.2, 0.0, 0.0]}
    at: shaft_shelf
    reachability: {gear_shelf: 40, shaft_shelf: 85, cover_shelf: 80, fixture: 65,
                   gear_path: 45, shaft_path: 75, cover_path: 70}
  worker:
    kind: human
    strength: 20.0
    at: outbox
