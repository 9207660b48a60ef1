"""franky-sim processes for the Franka adapter's tests, benchmark and demos.

libfranka fixes the robot's ports (1337 arm, 1338 gripper), so each simulated arm gets
its own loopback address in 127.0.0.0/8 instead of its own port. Tests run each arm in its
own process, so that one can be killed mid-motion like a cut cable; arms that must see each
other's parts share one process and one MuJoCo world.

The simulated scene adds what the paper's cell needs and franky-sim does not ship:
storage surfaces with parts on them (so a grasp can close on something real, or on
nothing), and a "human hand": a spring force on the gripper toward a target sent on the
process's stdin, which is how a COOPERATE guidance is injected into the simulator.

Run the paper cell's two arms in one world by hand (see docs/franka.md):
    python -m lab.franka_sim --arm 127.0.0.2:0,0,0,0 --arm 127.0.0.3:1,0,0,180 \
        --part base_1:0.2,-0.4,0.12,0.04 --part ring_1:0.8,-0.4,0.115,0.03 --surface 0.5,0,0.1
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import subprocess
import sys
import threading
import time
import types
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

LIBFRANKA_PORTS = (1337, 1338)
READY = "franka-sim ready"
GUIDE_STIFFNESS = 400.0  # N/m of the simulated hand; stiffer than the compliant arm
GUIDE_DAMPING = 40.0
GUIDE_MAX_FORCE = 60.0
PART_MASS = 0.1
# Start folded (TCP 0.36 m out, pointing down): franky-sim's default posture reaches 0.55 m,
# so two arms 1 m apart facing each other, as in the paper cell, would start in collision.
READY_Q = (0.0, -0.6, 0.0, -2.6, 0.0, 2.0, 0.785)


@dataclass(frozen=True)
class SimPart:
    """A box part resting on a storage surface, in the robot's base frame (metres)."""

    name: str
    xyz: tuple[float, float, float]
    size: float

    @classmethod
    def parse(cls, text: str) -> SimPart:
        """Parse `name:x,y,z,size` from the command line."""
        name, _, rest = text.partition(":")
        x, y, z, size = (float(v) for v in rest.split(","))
        return cls(name, (x, y, z), size)

    def arg(self) -> str:
        """The command-line form that `parse` reads back."""
        x, y, z = self.xyz
        return f"{self.name}:{x},{y},{z},{self.size}"


@dataclass(frozen=True)
class Mount:
    """Where one arm stands in the simulated world, and the loopback address it serves on."""

    host: str
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Mount:
        """Parse `host` or `host:x,y,z,yaw_deg` from the command line."""
        host, _, rest = text.partition(":")
        if not rest:
            return cls(host)
        x, y, z, yaw = (float(v) for v in rest.split(","))
        return cls(host, (x, y, z), yaw)

    def arg(self) -> str:
        """The command-line form that `parse` reads back."""
        x, y, z = self.xyz
        return f"{self.host}:{x},{y},{z},{self.yaw_deg}"


def address_is_free(host: str) -> bool:
    """True when both libfranka ports can be bound on `host` right now."""
    for port in LIBFRANKA_PORTS:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((host, port))
            except OSError:
                return False
    return True


# What this process handed out (simulator addresses, test ports), each claimed until it exits.
_claims: dict[str, socket.socket] = {}


def claim(name: str) -> bool:
    """Claim `name` against every other process on the machine (a test run beside this one
    may be between choosing the same address or port and binding it): an abstract Unix
    socket named after it, which the kernel lets one process bind and frees when that
    process exits. False when another process (or this one) holds it."""
    if name in _claims:
        return False
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.bind(f"\0shopfloor-test-{name}")
    except OSError:
        sock.close()
        return False
    _claims[name] = sock
    return True


def free_loopback_address(exclude: Sequence[str] = ()) -> str:
    """A 127.0.0.x address whose libfranka ports are free (other tests may hold some) and that
    no other call, in this process or another, has handed out."""
    for last in range(2 + os.getpid() % 50, 255):
        host = f"127.0.0.{last}"
        if host not in exclude and f"franka-sim-{host}" not in _claims \
                and address_is_free(host) and claim(f"franka-sim-{host}"):
            return host
    raise RuntimeError("no free loopback address for a simulated Franka")


class FrankaSim:
    """One franky-sim process: one arm, or several sharing one MuJoCo world (`mounts`).

    Parts and surfaces are in the world frame, which is the first arm's base frame when it
    stands at the origin (the default). Stop it with `stop()`, or `kill()` it like a cut cable.
    """

    def __init__(
        self,
        host: str | None = None,
        parts: Sequence[SimPart] = (),
        realtime: float = 1.0,
        timeout: float = 30.0,
        surfaces: Sequence[Sequence[float]] = (),
        mounts: Sequence[Mount] = (),
    ) -> None:
        self.mounts = tuple(mounts) or (Mount(host or free_loopback_address()),)
        self.host = self.mounts[0].host
        self.parts = tuple(parts)
        cmd = [sys.executable, str(Path(__file__).resolve()), "--realtime", str(realtime)]
        for mount in self.mounts:
            cmd += ["--arm", mount.arg()]
        for part in self.parts:
            cmd += ["--part", part.arg()]
        for x, y, top in surfaces:
            cmd += ["--surface", f"{x},{y},{top}"]
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True,
        )
        self._wait_ready(timeout)

    def _wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        seen: list[str] = []
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if ready:
                line = self.proc.stdout.readline()
                if not line:
                    break
                seen.append(line.rstrip())
                if line.startswith(READY):
                    return
            elif self.proc.poll() is not None:
                break
        self.kill()
        raise RuntimeError(f"franky-sim on {self.host} did not start: {' | '.join(seen[-5:])}")

    def _send(self, message: dict) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(message) + "\n")
        self.proc.stdin.flush()

    def guide(self, target_xyz: Sequence[float], arm: int = 0) -> None:
        """Pull an arm's gripper toward `target_xyz` (its base frame) like a human's hand."""
        self._send({"arm": arm, "guide": [float(v) for v in target_xyz]})

    def release(self, arm: int = 0) -> None:
        """Let go of an arm's gripper."""
        self._send({"arm": arm, "guide": None})

    def kill(self) -> None:
        """Kill the process at once, as if the robot lost power or its cable."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        """Stop the process politely, then for sure."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.kill()
        for stream in (self.proc.stdin, self.proc.stdout):
            if stream is not None:
                stream.close()

    def __enter__(self) -> FrankaSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ---- inside the simulator process -------------------------------------------------


def _keep_udp_on_loopback() -> None:
    """franky-sim binds its UDP state sockets to 0.0.0.0; bind them to 127.0.0.1 instead
    (libfranka answers to whatever address the state came from)."""
    import franky_sim.franka_server as server_module

    class LoopbackSocket(socket.socket):
        def bind(self, address):  # noqa: D401 - socket API
            bind_host, port = address
            super().bind(("127.0.0.1" if bind_host in ("", "0.0.0.0") else bind_host, port))

    patched = types.SimpleNamespace(**vars(socket))
    patched.socket = LoopbackSocket
    server_module.socket = patched


def _add_scene(sim, parts: Sequence[SimPart], surfaces: Sequence[Sequence[float]]) -> None:
    """Storage surfaces, one free box part on each part's own, added before the scene compiles."""
    import xml.etree.ElementTree as ET

    tops = [(*part.xyz[:2], part.xyz[2] - part.size / 2) for part in parts]
    for i, (x, y, top) in enumerate([*tops, *surfaces]):
        ET.SubElement(
            sim.worldbody, "geom", name=f"surface_{i}", type="box",
            pos=f"{x} {y} {top / 2}", size=f"0.06 0.06 {top / 2}", rgba="0.6 0.45 0.3 1",
        )
    for part in parts:
        x, y, z = part.xyz
        half = part.size / 2
        body = ET.SubElement(sim.worldbody, "body", name=f"part_{part.name}", pos=f"{x} {y} {z}")
        ET.SubElement(body, "freejoint", name=f"part_{part.name}_joint")
        ET.SubElement(
            body, "geom", type="box", size=f"{half} {half} {half}", mass=str(PART_MASS),
            friction="1.5 0.02 0.001", rgba="0.9 0.4 0.1 1",
        )


class _Hands:
    """Simulated human hands: a damped spring from an arm's TCP to a target, per arm."""

    def __init__(self, mounts: Sequence[Mount]) -> None:
        self.mounts = tuple(mounts)
        self.targets: dict[int, tuple[float, ...]] = {}
        self.lock = threading.Lock()

    def read_stdin(self) -> None:
        for line in sys.stdin:
            try:
                message = json.loads(line)
                arm, target = int(message.get("arm", 0)), message.get("guide")
            except (json.JSONDecodeError, AttributeError, TypeError, ValueError):
                continue
            with self.lock:
                if target is None:
                    self.targets.pop(arm, None)
                else:
                    self.targets[arm] = tuple(float(v) for v in target)

    def apply(self, sim) -> None:
        import mujoco
        import numpy as np

        model, data = sim.model, sim.data
        with self.lock:
            targets = dict(self.targets)
        for arm, mount in enumerate(self.mounts):
            hand = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"robot{arm}_hand")
            if arm not in targets:
                data.xfrc_applied[hand, :] = 0.0
                continue
            yaw = np.radians(mount.yaw_deg)
            to_world = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0],
                                 [0, 0, 1]])
            target = to_world @ np.array(targets[arm]) + np.array(mount.xyz)
            rot = data.xmat[hand].reshape(3, 3)
            tcp = data.xpos[hand] + rot @ np.array([0.0, 0.0, 0.1034])
            velocity = np.zeros(6)
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, hand, velocity, 0)
            force = GUIDE_STIFFNESS * (target - tcp) - GUIDE_DAMPING * velocity[3:]
            norm = np.linalg.norm(force)
            if norm > GUIDE_MAX_FORCE:
                force *= GUIDE_MAX_FORCE / norm
            data.xfrc_applied[hand, :3] = force
            # The force acts at the TCP, not at the hand's centre of mass.
            data.xfrc_applied[hand, 3:] = np.cross(tcp - data.xipos[hand], force)


def serve(mounts: Sequence[Mount], parts: Sequence[SimPart],
          surfaces: Sequence[Sequence[float]], realtime: float) -> None:
    """Run the simulated arms until killed."""
    import math

    # libfranka makes the thread that opens a robot SCHED_FIFO 99 (even with
    # RealtimeConfig.Ignore, and it succeeds as root), and every process spawned from that
    # thread inherits it. A real-time simulator that cannot keep its 1 kHz pace never sleeps
    # and starves the client's control loop, whose commands then stall and jump (Ruckig
    # errors, "closed on nothing"). The simulator is not the robot: run it time-shared.
    if hasattr(os, "sched_setscheduler"):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    _keep_udp_on_loopback()
    import franky_sim
    from franky_sim.mujoco_simulator import MujocoSimulator

    hands = _Hands(mounts)
    with MujocoSimulator() as sim:
        for mount in mounts:
            sim.add_robot(position=mount.xyz, initial_q=READY_Q)
            half = math.radians(mount.yaw_deg) / 2
            # add_robot appends the arm's base body last; turn it about the vertical axis.
            sim.worldbody[-1].set("quat", f"{math.cos(half)} 0 0 {math.sin(half)}")
        _add_scene(sim, parts, surfaces)
        sim.register_pre_step_callback(hands.apply)
        hosts = [m.host for m in mounts]
        with franky_sim.SimulationServer(sim, hostname_candidates=hosts) as server:
            served = [robot.hostname for robot in sim.robots]
            if served != hosts:
                raise SystemExit(f"could not bind {hosts} (got {served})")
            threading.Thread(target=hands.read_stdin, daemon=True).start()
            print(f"{READY} on {' '.join(hosts)}", flush=True)
            server.run_forever(realtime=realtime if realtime > 0 else False)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Serve one simulated Franka arm (franky-sim, MuJoCo) on a loopback address. "
        "Send {\"guide\": [x, y, z]} or {\"guide\": null} lines on stdin to push the gripper "
        "like a guiding human."
    )
    parser.add_argument(
        "--arm", action="append", default=[], type=Mount.parse,
        help="an arm: host[:x,y,z,yaw_deg], its loopback address (ports 1337/1338) and where "
        "it stands in the world (repeatable: arms share one world; default 127.0.0.2)",
    )
    parser.add_argument(
        "--part", action="append", default=[], type=SimPart.parse,
        help="a part on its own surface: name:x,y,z,size (world frame, metres; repeatable)",
    )
    parser.add_argument(
        "--surface", action="append", default=[],
        type=lambda text: tuple(float(v) for v in text.split(",")),
        help="an empty surface: x,y,top (world frame, metres; repeatable)",
    )
    parser.add_argument(
        "--realtime", type=float, default=0.0,
        help="speed multiplier of the 1 kHz loop; 0 runs as fast as the CPU allows",
    )
    args = parser.parse_args(argv)
    mounts = args.arm or [Mount("127.0.0.2")]
    if not all(m.host.startswith("127.") for m in mounts):
        parser.error("the simulator only serves on loopback addresses (127.0.0.0/8)")
    serve(mounts, args.part, args.surface, args.realtime)
    return 0


if __name__ == "__main__":
    sys.exit(main())
