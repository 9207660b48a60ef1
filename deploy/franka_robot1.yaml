# robot1 of the paper cell (domains/paper_cell, paper Section V): a Franka arm driven over
# libfranka by `shopfloor agent franka --config deploy/franka_robot1.yaml`.
#
# Poses are in the cell frame (metres, degrees) of domains/paper_cell/cell.yaml; `base` places
# the arm in that frame and the adapter converts every pose to the arm's base frame.
# rpy_deg defaults to [180, 0, 0]: the gripper points straight down.
# Simulation: one franky-sim per arm, see docs/franka.md. A real arm: set robot.host to its
# FCI address (and bus.allow_remote if the router is on another host).
cell: paper_cell
agent: robot1
robot:
  host: 127.0.0.2            # libfranka fixes ports 1337/1338, so each arm has its own address
  enforce_realtime: false    # true on a real arm's PREEMPT_RT controller PC
base:
  xyz: [0.0, 0.0, 0.0]       # agents.robot1.base.position of the cell
  yaw_deg: 0.0
locations:                   # named poses, by the cell's location names
  storage_1:                 # base parts (cell position [0.20, -0.40, 0.10]); D > 60
    approach: {xyz: [0.20, -0.40, 0.22]}
    grasp:    {xyz: [0.20, -0.40, 0.12]}
  workspace:                 # assembly (cell position [0.50, 0.00, 0.10]); D = 55.5
    approach: {xyz: [0.50, 0.00, 0.24]}
    grasp:    {xyz: [0.50, 0.00, 0.12]}
  storage_3:                 # finished parts (cell position [0.20, 0.80, 0.10]); D = 11.1.
    # The area's centre is beyond an FR3's reach with the gripper down: use its near edge.
    approach: {xyz: [0.20, 0.70, 0.22]}
    grasp:    {xyz: [0.20, 0.70, 0.12]}
paths:                       # MOVE waypoints (the cell's paths)
  path_1: [[0.35, -0.20, 0.20]]
  path_3: [[0.35, 0.40, 0.20]]
parts:                       # gripper width that means "holding this part" (m), by kind
  base: 0.04
  finished_part: 0.04
motion:
  dynamics_factor: 0.2       # franky's relative dynamics factor for point-to-point moves
  move_speed: 0.15           # m/s cruise speed along a MOVE path
  lift: 0.05                 # MOVE starts by lifting this far (paper: 5 cm)
  tolerance: 0.01            # a motion fails if the state says it stopped farther than this
  timeout_s: 30              # no single motion may take longer
gripper:
  open_width: 0.08
  speed: 0.1
  force: 20.0
  held_tolerance: 0.01       # held width may differ this much from the part's width
  empty_width: 0.005         # closed narrower than this = nothing in the gripper
  timeout_s: 10
cooperate:                   # compliance while the worker guides the arm
  translational_stiffness: 60.0
  rotational_stiffness: 10.0
  timeout_s: 120             # fail if the worker never says "finish"
reconnect:                   # backoff while the arm is unreachable
  initial_s: 0.5
  max_s: 10.0
bus:                         # the Zenoh session (see docs/bus.md); loopback router by default
  mode: client
  connect: ["tcp/127.0.0.1:7447"]
heartbeat_period: 0.5        # seconds; heartbeats stop while the arm is unreachable
