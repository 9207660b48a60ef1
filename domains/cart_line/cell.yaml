# A cart in three stages, on seven agents: a frame gets an axle, a wheel and a cap at the jig,
# and finished carts go to dispatch. Four arms (arm_a's reachability from the Panda's
# capability map) and three workers. Wheels lie on two shelves, one on each side of the
# line; the walkway from the bench to dispatch is out of every arm's range, so only the
# workers use it. arm_c does not know the frame's pose on the jig until a worker guides it
# once. No terms are pinned.
cell: cart_line
description: Four arms and three workers build a cart (frame, axle, wheel, cap) in three stages.

gains:
  K_C: 3.0
  C_H: 0.2
  C_R: 1.0
  C_K:
    robot: {pick: 0.4, place: 0.4, move: 0.6}
    human: {pick: 0.1, place: 0.1, move: 0.4}

locations:
  frame_rack: {position: [0.10, -0.55, 0.10]}
  axle_rack: {position: [0.90, -0.55, 0.10]}
  wheel_left: {position: [-0.30, 0.30, 0.10]}
  wheel_right: {position: [1.30, 0.30, 0.10]}
  cap_rack: {position: [0.50, 0.75, 0.10]}
  jig: {position: [0.50, 0.00, 0.10]}
  dispatch: {position: [0.50, 1.70, 0.10]}
  bench: {position: [-0.90, 1.40, 0.10]}

paths:
  frame_path: {between: [frame_rack, jig]}
  axle_path: {between: [axle_rack, jig]}
  wheel_left_path: {between: [wheel_left, jig]}
  wheel_right_path: {between: [wheel_right, jig]}
  cap_path: {between: [cap_rack, jig]}
  out_path: {between: [jig, dispatch]}
  walkway: {between: [bench, dispatch], waypoints: [[-0.40, 1.90, 0.10]]}
  bench_wheels: {between: [bench, wheel_left], waypoints: [[-1.00, 0.60, 0.10]]}

parts:
  frame: {weight: 2.5, at: frame_rack}
  axle: {weight: 1.2, at: axle_rack}
  wheel: {weight: 0.8, at: [wheel_left, wheel_right]}
  cap: {weight: 0.2, at: cap_rack}

products:
  cart: {host: frame, add: [axle, wheel, cap], at: jig}

goal:
  - {kind: cart, at: dispatch}

agents:
  arm_a:
    kind: robot
    model: panda
    payload: 3.0
    reach: 1.0   # outer bound; the capability map decides D
    base: {position: [0.10, -0.10, 0.0]}
    at: frame_rack
    reachability: computed
  arm_b:
    kind: robot
    payload: 3.0
    reach: 0.9
    base: {position: [0.90, -0.10, 0.0]}
    at: axle_rack
    reachability: {axle_rack: 90, jig: 70, wheel_right: 40, axle_path: 80, wheel_right_path: 45}
  arm_c:
    kind: robot
    payload: 3.0
    reach: 0.9
    base: {position: [0.00, 0.40, 0.0]}
    at: wheel_left
    reachability: {wheel_left: 85, jig: 60, cap_rack: 40, wheel_left_path: 70, cap_path: 35}
    requires: {place: {jig: frame_pose_on_jig}}
  arm_d:
    kind: robot
    payload: 3.0
    reach: 0.9
    base: {position: [1.00, 0.50, 0.0]}
    at: wheel_right
    reachability: {wheel_right: 85, cap_rack: 60, jig: 55, cap_path: 50, wheel_right_path: 70}
  worker_1:
    kind: human
    strength: 20.0
    at: bench
  worker_2:
    kind: human
    strength: 20.0
    at: dispatch
  worker_3:
    kind: human
    strength: 20.0
    at: cap_rack
