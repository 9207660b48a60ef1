# robot2 of the paper cell (domains/paper_cell, paper Section V): a Franka arm driven over
# libfranka by `shopfloor agent franka --config deploy/franka_robot2.yaml`.
# Field notes are in franka_robot1.yaml. robot2 does not know where the base part lies on
# the workspace until a worker guides it there (COOPERATE); the learned pose then replaces
# the configured workspace grasp pose and is published on knowledge/robot2.
cell: paper_cell
agent: robot2
robot:
  host: 127.0.0.3
  enforce_realtime: false
base:
  xyz: [1.0, 0.0, 0.0]       # agents.robot2.base.position of the cell
  yaw_deg: 180.0             # facing the workspace
locations:
  storage_2:                 # rings (cell position [0.80, -0.40, 0.10]); D > 60
    approach: {xyz: [0.80, -0.40, 0.22]}
    grasp:    {xyz: [0.80, -0.40, 0.115]}
  workspace:                 # D = 55.5; the grasp height is a guess until guided
    approach: {xyz: [0.50, 0.00, 0.24]}
    grasp:    {xyz: [0.50, 0.00, 0.14]}
paths:
  path_2: [[0.65, -0.20, 0.20]]
parts:
  ring: 0.03
motion:
  dynamics_factor: 0.2
  move_speed: 0.15
  lift: 0.05
  tolerance: 0.01
  timeout_s: 30
gripper:
  open_width: 0.08
  speed: 0.1
  force: 20.0
  held_tolerance: 0.01
  empty_width: 0.005
  timeout_s: 10
cooperate:
  translational_stiffness: 60.0
  rotational_stiffness: 10.0
  timeout_s: 120
reconnect:
  initial_s: 0.5
  max_s: 10.0
bus:
  mode: client
  connect: ["tcp/127.0.0.1:7447"]
heartbeat_period: 0.5
