"""Franka adapter benchmark on franky-sim: wall time per primitive and command->motion latency.

    .venv/bin/python -m benchmarks.franka [--rounds 3] [--realtime 1] [--dynamics 0.2] [--json]

One simulated arm (robot1 of deploy/franka_robot1.yaml, its part on storage_1) runs rounds of
PICK storage_1, MOVE path_1, PLACE workspace, PICK workspace, MOVE back, PLACE storage_1,
then one guided COOPERATE. Latency is measured three ways:

- control: primitive called -> libfranka reports the arm in control (motion accepted);
- moving:  primitive called -> the robot state shows the TCP moved more than 1 mm;
- bus:     command published on a loopback Zenoh bus -> the adapter's first motion-start
           progress status arrives back (includes the accepted/running statuses before it).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from agents.franka.adapter import FrankaAdapter
from agents.franka.arm import FrankaArm
from agents.franka.config import ArmConfig, pose_matrix
from lab.franka_sim import FrankaSim, SimPart
from runtime.bus.config import BusConfig, free_port
from runtime.bus.messages import Command, Message, Status
from runtime.bus.session import ZenohBus

REPO = Path(__file__).resolve().parent.parent
MOVED_M = 0.001


class Latency:
    """Times from a primitive's call to 'in control' and to 'state shows motion'."""

    def __init__(self, arm: FrankaArm) -> None:
        self.arm = arm
        self.called = 0.0
        self.start_pose: np.ndarray | None = None
        self.control: list[float] = []
        self.moving: list[float] = []
        arm.on_motion_start = self._on_start

    def arm_timer(self) -> None:
        self.called = time.perf_counter()
        self.start_pose = self.arm.pose()

    def _on_start(self, _label: str) -> None:
        if self.start_pose is None:
            return
        self.control.append(time.perf_counter() - self.called)
        deadline = time.monotonic() + 2.0
        # A motion to where the arm already is never moves; it ends instead.
        while time.monotonic() < deadline and self.arm.robot.is_in_control:
            if np.linalg.norm(self.arm.pose()[:3, 3] - self.start_pose[:3, 3]) > MOVED_M:
                self.moving.append(time.perf_counter() - self.called)
                break
        self.start_pose = None  # only the first motion of a primitive counts


def primitive_times(arm: FrankaArm, sim: FrankaSim, rounds: int) -> tuple[dict, Latency]:
    config = arm.config
    latency = Latency(arm)
    times: dict[str, list[float]] = {"PICK": [], "PLACE": [], "MOVE": [], "COOPERATE": []}

    def timed(name: str, call) -> None:
        latency.arm_timer()
        start = time.perf_counter()
        call()
        times[name].append(time.perf_counter() - start)

    for i in range(rounds):
        print(f"round {i + 1}/{rounds} ...", file=sys.stderr, flush=True)
        timed("PICK", lambda: arm.pick("storage_1", "base_1"))
        timed("MOVE", lambda: arm.move("storage_1", "workspace", config.paths["path_1"]))
        timed("PLACE", lambda: arm.place("workspace"))
        timed("PICK", lambda: arm.pick("workspace", "base_1"))
        timed("MOVE", lambda: arm.move("workspace", "storage_1", config.paths["path_1"][::-1]))
        timed("PLACE", lambda: arm.place("storage_1"))
    print("guided COOPERATE ...", file=sys.stderr, flush=True)
    target = np.array([0.48, 0.05, 0.2])
    finish = threading.Event()

    def human() -> None:
        sim.guide(config.to_base(pose_matrix(target))[:3, 3])
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not finish.is_set():
            if np.linalg.norm(config.to_cell(arm.pose())[:3, 3] - target) < 0.015:
                break
            time.sleep(0.02)
        finish.set()

    helper = threading.Thread(target=human)
    helper.start()
    timed("COOPERATE", lambda: arm.cooperate("workspace", finish))
    helper.join()
    sim.release()
    arm.learned.clear()
    return times, latency


def bus_latency(arm: FrankaArm, samples: int) -> list[float]:
    """Command publish -> first motion-start progress status, through a loopback Zenoh bus."""
    port = free_port()
    listen = BusConfig(mode="peer", listen=[f"tcp/127.0.0.1:{port}"])
    connect = BusConfig(mode="peer", connect=[f"tcp/127.0.0.1:{port}"])
    out: list[float] = []
    started: dict[str, float] = {}
    moving, ended = threading.Event(), threading.Event()

    def on_status(msg: Message) -> None:
        if not isinstance(msg, Status):
            return
        if msg.state == "progress" and msg.action_id in started:
            out.append(time.perf_counter() - started.pop(msg.action_id))
            moving.set()
        if msg.final:
            ended.set()

    with ZenohBus.open(listen, "bench") as daemon, ZenohBus.open(connect, "bench") as agent_bus:
        daemon.subscribe(daemon.keys.status(arm.config.arm), on_status)
        with FrankaAdapter(agent_bus, arm.config, 0.5, arm=arm):
            daemon.wait_for_subscriber(daemon.keys.cmd(arm.config.arm), 5.0)
            for i in range(samples):
                cmd = Command(cell="bench", action_id=f"b{i}", plan_version=1,
                              agent=arm.config.arm, action="place",
                              details={"location": ("workspace", "storage_1")[i % 2]})
                moving.clear()
                ended.clear()
                started[cmd.action_id] = time.perf_counter()
                daemon.publish(daemon.keys.cmd(arm.config.arm), cmd)
                moving.wait(10)
                ended.wait(30)  # the next sample starts from rest
    return out


def summary(values: list[float]) -> tuple[int, float, float, float]:
    return len(values), min(values), statistics.median(values), max(values)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3, help="pick-move-place rounds (each 2 ways)")
    ap.add_argument("--realtime", type=float, default=1.0,
                    help="simulator speed (1 = 1 kHz wall clock, 0 = as fast as it can)")
    ap.add_argument("--dynamics", type=float, default=None,
                    help="override motion.dynamics_factor of the config")
    ap.add_argument("--config", default=str(REPO / "deploy" / "franka_robot1.yaml"))
    ap.add_argument("--json", action="store_true", help="print one JSON object instead")
    args = ap.parse_args()

    config = ArmConfig.load(args.config)
    if args.dynamics is not None:
        config = replace(config, dynamics_factor=args.dynamics)
    part = SimPart("base_1", tuple(float(v) for v in
                                   config.to_base(config.locations["storage_1"].grasp)[:3, 3]),
                   0.04)
    workspace = config.to_base(config.locations["workspace"].grasp)[:3, 3]
    surface = (workspace[0], workspace[1], workspace[2] - 0.02)  # the part's bottom
    with FrankaSim(parts=[part], realtime=args.realtime, surfaces=[surface]) as sim:
        arm = FrankaArm(replace(config, host=sim.host))
        t0 = time.perf_counter()
        arm.connect()
        connect_s = time.perf_counter() - t0
        times, latency = primitive_times(arm, sim, args.rounds)
        print("bus latency ...", file=sys.stderr, flush=True)
        bus = bus_latency(arm, 4)

    rows = [(name, *summary(v)) for name, v in times.items()]
    rows += [("latency: call->in control", *summary(latency.control)),
             ("latency: call->state moving", *summary(latency.moving)),
             ("latency: bus cmd->motion start", *summary(bus))]
    if args.json:
        print(json.dumps({"realtime": args.realtime, "dynamics_factor": config.dynamics_factor,
                          "connect_s": connect_s,
                          "rows": [dict(zip(("what", "n", "min_s", "median_s", "max_s"), r))
                                   for r in rows]}))
        return 0
    print(f"franky-sim realtime={args.realtime}, dynamics_factor={config.dynamics_factor}, "
          f"move_speed={config.move_speed} m/s, connect {connect_s:.2f} s")
    print(f"{'what':32} {'n':>3} {'min':>10} {'median':>10} {'max':>10}")
    for what, n, *values in rows:
        # Primitives take seconds, latencies milliseconds.
        scale, unit = (1000, "ms") if what.startswith("latency") else (1, "s")
        cells = " ".join(f"{v * scale:>8.2f}{unit:<2}" for v in values)
        print(f"{what:32} {n:>3} {cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
