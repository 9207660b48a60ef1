# Three arms and two workers on one line: a frame gets a motor and a lid at the press, and
# finished units go out on either side. Every arm reaches its own shelf, the press and one
# exit; the workers walk anywhere but pay for crossing the arms' ranges. No terms are pinned.
cell: five_agents
description: Three arms and two workers mount a motor and a lid on a frame at the press.

gains:
  K_C: 3.0
  C_H: 0.2
  C_R: 1.0
  C_K:
    robot: {pick: 0.4, place: 0.4, move: 0.6}
    human: {pick: 0.1, place: 0.1, move: 0.4}

locations:
  frame_rack: {position: [0.00, -0.60, 0.10]}
  motor_rack: {position: [0.60, -0.70, 0.10]}
  lid_rack: {position: [1.20, -0.60, 0.10]}
  press: {position: [0.60, 0.00, 0.10]}
  exit_left: {position: [0.00, 0.60, 0.10]}
  exit_right: {position: [1.20, 0.60, 0.10]}
  bench: {position: [0.60, 1.20, 0.10]}

paths:
  frame_path: {between: [frame_rack, press]}
  motor_path: {between: [motor_rack, press]}
  lid_path: {between: [lid_rack, press]}
  left_path: {between: [press, exit_left]}
  right_path: {between: [press, exit_right]}
  bench_left: {between: [bench, exit_left]}
  bench_right: {between: [bench, exit_right]}

parts:
  frame: {weight: 1.5, at: frame_rack, count: 2}
  motor: {weight: 1.1, at: motor_rack, count: 2}
  lid: {weight: 0.3, at: lid_rack, count: 2}

products:
  drive: {host: frame, add: [motor, lid], at: press}

goal:
  - {kind: drive, at: exit_left}
  - {kind: drive, at: exit_right}

agents:
  arm_left:
    kind: robot
    payload: 4.0
    reach: 0.9
    base: {position: [0.0, 0.0, 0.0]}
    at: frame_rack
    reachability: {frame_rack: 85, press: 60, exit_left: 80, frame_path: 70, left_path: 65}
  arm_mid:
    kind: robot
    payload: 4.0
    reach: 0.75
    base: {position: [0.6, -0.35, 0.0]}
    at: motor_rack
    reachability: {motor_rack: 90, press: 75, motor_path: 80, frame_rack: 30,
                   lid_rack: 30}
  arm_right:
    kind: robot
    payload: 4.0
    reach: 0.9
    base: {position: [1.2, 0.0, 0.0]}
    at: lid_rack
    reachability: {lid_rack: 85, press: 60, exit_right: 80, lid_path: 70, right_path: 65}
  worker_a:
    kind: human
    strength: 20.0
    at: bench
  worker_b:
    kind: human
    strength: 20.0
    at: bench
