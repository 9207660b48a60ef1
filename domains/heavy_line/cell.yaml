# Three arms and two workers where the weights decide who may carry what: the casting
# (3.5 kg) is too heavy for every arm, so only a worker brings it to the bench; the finished
# pump (casting, impeller and seal, 8.3 kg) is too heavy for worker_a (8 kg), so only worker_b
# takes it to the dock. Seals lie on two shelves, one on each side of the line: each is taken
# from the cheaper one. No terms are pinned.
cell: heavy_line
description: Three arms and two workers build a pump whose casting no arm can lift.

gains:
  K_C: 3.0
  C_H: 0.2
  C_R: 1.0
  C_K:
    robot: {pick: 0.4, place: 0.4, move: 0.6}
    human: {pick: 0.1, place: 0.1, move: 0.4}

locations:
  casting_rack: {position: [-0.70, 0.80, 0.10]}
  impeller_rack: {position: [0.60, -0.70, 0.10]}
  seal_left: {position: [0.00, -0.60, 0.10]}
  seal_right: {position: [1.20, -0.60, 0.10]}
  bench: {position: [0.60, 0.00, 0.10]}
  dock: {position: [0.60, 1.40, 0.10]}

paths:
  casting_path: {between: [casting_rack, bench]}
  impeller_path: {between: [impeller_rack, bench]}
  seal_left_path: {between: [seal_left, bench]}
  seal_right_path: {between: [seal_right, bench]}
  dock_path: {between: [bench, dock]}
  dock_back: {between: [dock, casting_rack]}

parts:
  casting: {weight: 3.5, at: casting_rack}
  impeller: {weight: 2.8, at: impeller_rack}
  seal: {weight: 2.0, at: [seal_left, seal_right]}

products:
  pump: {host: casting, add: [impeller, seal], at: bench}

goal:
  - {kind: pump, at: dock}

agents:
  arm_left:
    kind: robot
    payload: 3.0
    reach: 0.9
    base: {position: [0.0, 0.0, 0.0]}
    at: seal_left
    reachability: {seal_left: 85, bench: 60, seal_left_path: 70}
  arm_mid:
    kind: robot
    payload: 3.0
    reach: 0.75
    base: {position: [0.6, -0.35, 0.0]}
    at: impeller_rack
    reachability: {impeller_rack: 90, bench: 75, impeller_path: 80, seal_left: 30,
                   seal_right: 30}
  arm_right:
    kind: robot
    payload: 3.0
    reach: 0.9
    base: {position: [1.2, 0.0, 0.0]}
    at: seal_right
    reachability: {seal_right: 45, bench: 60, seal_right_path: 50}
  worker_a:
    kind: human
    strength: 8.0
    at: casting_rack
  worker_b:
    kind: human
    strength: 20.0
    at: dock
