"""A raw Zenoh session on loopback that puts arbitrary bytes on a cell's keys, as any client
of the bus could: for tests of what receivers refuse. `bad_messages` is the catalogue of
malformed, hostile and oversized messages, by class."""

from __future__ import annotations

import json
import random
import time
from collections.abc import Iterable
from typing import Any

import zenoh

from runtime.bus.config import BusConfig
from runtime.bus.keys import Keys
from runtime.bus.session import open_session


class RawPublisher:
    """Puts bytes as they are on `keys` of one cell; no encoding, no screening."""

    def __init__(self, config: BusConfig, cell: str) -> None:
        self.keys = Keys(cell)
        self.cell = cell
        self.session = open_session(config)
        self.sent = 0

    def put(self, key: str, payload: bytes) -> None:
        # Blocking, not Zenoh's default of dropping under congestion: a flood must arrive.
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        self.sent += 1

    def put_all(self, messages: Iterable[tuple[str, bytes]]) -> None:
        for key, payload in messages:
            self.put(key, payload)

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> RawPublisher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def wire(obj: dict[str, Any]) -> bytes:
    """A message as the wire carries it (NaN written as the non-JSON token NaN)."""
    return json.dumps(obj, allow_nan=True).encode()


class Forge:
    """Well-formed message dicts for one cell, to be broken on purpose."""

    def __init__(self, cell: str) -> None:
        self.cell = cell

    def _base(self, kind: str, **fields: Any) -> dict[str, Any]:
        return {"type": kind, "schema": 1, "cell": self.cell, "action_id": None,
                "plan_version": None, "stamp": time.time(), **fields}

    def status(self, agent: str, action_id: str | None, state: str = "succeeded",
               **kw: Any) -> dict[str, Any]:
        return {**self._base("status", agent=agent, state=state, reason=None, progress=None,
                             learned=[]), "action_id": action_id, "plan_version": 1, **kw}

    def knowledge(self, agent: str, item: str, known: bool = True, value: Any = None,
                  **kw: Any) -> dict[str, Any]:
        return {**self._base("knowledge", agent=agent, item=item, known=known, value=value,
                             source="chaos"), **kw}

    def order(self, goal: Any) -> dict[str, Any]:
        return self._base("order", goal=goal)

    def query(self, agent: str, action_id: str) -> dict[str, Any]:
        return {**self._base("query", agent=agent), "action_id": action_id, "plan_version": 1}

    def command(self, agent: str, action_id: str, **kw: Any) -> dict[str, Any]:
        return {**self._base("command", agent=agent, action="pick", args=[agent], agents=[agent],
                             role="lead", duration=0.0, timeout=1.0, details={}),
                "action_id": action_id, "plan_version": 1, **kw}

    def heartbeat(self, agent: str) -> dict[str, Any]:
        return self._base("heartbeat", agent=agent, seq=1, busy=None)


DEEP = 100_000
TEN_MB = 10 * 1024 * 1024


def bad_messages(cell: str, agents: list[str], steps: int,
                 rng: random.Random) -> dict[str, list[tuple[str, bytes]]]:
    """Every class of message the daemon and the agents must drop without acting on it,
    as (key, payload) lists by class. `steps` is the first plan's length: the step ids
    forged for steps never dispatched lie outside it (another version, index or run)."""
    keys, f = Keys(cell), Forge(cell)
    robot = agents[0]
    status, cmd, knowledge, order = (keys.status(robot), keys.cmd(robot), keys.knowledge(robot),
                                     keys.order())
    everywhere = (status, cmd, knowledge, order)
    deep = b"[" * DEEP + b"]" * DEEP
    nested = wire(f.status(robot, "deep-1", learned=[{"item": "x", "value": 0}])).replace(
        b'"value": 0', b'"value": ' + deep)
    never = [f"v{v}s{i}" for v in (2, 99) for i in range(steps + 3)] + [
        f"v1s{steps + k}" for k in range(3)] + [f"chaosrun-v1s{i}" for i in range(steps)]
    garbage = [rng.randbytes(rng.randint(1, 400)) for _ in range(30)]
    return {
        "invalid JSON": [(k, p) for k in everywhere for p in (
            b"{not json", b"\xff\xfe\x00", b"", b"null", b"[1, 2]", b'{"type": "status"')],
        "nesting 100k deep": [(k, deep) for k in everywhere] + [(status, nested), (cmd, nested)],
        "wrong schema": [
            (status, wire(f.status(robot, "ws-1", schema=2))),
            (status, wire(f.status(robot, "ws-2", schema="1"))),
            (status, wire({k: v for k, v in f.status(robot, "ws-3").items() if k != "state"})),
            (status, wire(f.status(robot, "ws-4", evil=True))),
            (cmd, wire(f.command(robot, "ws-5", schema=0))),
            (order, wire({**f.order([]), "type": "orders"})),
        ],
        "type confusion": [
            (status, wire(f.status(robot, "tc-1", state=5))),
            (status, wire(f.status(robot, "tc-2", plan_version="1"))),
            (status, wire(f.status(robot, "tc-3", progress="0.5"))),
            (status, wire(f.status(robot, "tc-4", learned="x"))),
            (status, wire({**f.status(robot, "tc-5"), "agent": 7})),
            (status, wire(f.status(robot, 12))),
            (cmd, wire(f.command(robot, "tc-6", args={"a": 1}))),
            (cmd, wire(f.command(robot, "tc-7", duration="fast"))),
            (knowledge, wire(f.knowledge(robot, "x", known="yes"))),
            (order, wire(f.order([{"kind": "finished_part", "at": "storage_3", "count": "3"}]))),
            (order, wire(f.order([{"kind": "finished_part", "at": "storage_3", "count": -1}]))),
            (order, wire(f.order("everything"))),
        ],
        "unknown and empty ids": [
            (status, wire(f.status(robot, "no-such-action"))),
            (status, wire(f.status(robot, ""))),
            (status, wire(f.status(robot, None))),
            (status, wire(f.status("", "v1s0"))),
            (cmd, wire(f.query(robot, "no-such-action"))),
            (cmd, wire(f.query(robot, ""))),
        ],
        "success for steps never dispatched": [
            (keys.status(a), wire(f.status(a, i))) for a in agents for i in never],
        "foreign agent names": [
            (keys.status("intruder"), wire(f.status(robot, "v1s0"))),
            *[(keys.status("intruder"), wire(f.status("intruder", f"v1s{i}")))
              for i in range(steps)],
            (keys.heartbeat("intruder"), wire(f.heartbeat("intruder"))),
            (keys.status(agents[1]), wire(f.status(robot, "v1s0"))),
            (cmd, wire(f.command(agents[1], "foreign-1"))),
            (keys.knowledge("intruder"), wire(f.knowledge(robot, "base_pose_at_workspace"))),
        ],
        "unicode garbage": [(k, p) for p in garbage for k in (status, cmd)] + [
            (status, wire(f.status(robot, "uni-1", state="failed",
                                   reason="\u202e\u0000\uffff\U0001f4a5 e\u0301"))),
            (status, wire(f.status(robot, "\u202euni-2"))),
            (cmd, wire(f.query(robot, "uni-\u200b3"))),
        ],
        "10 MB payload": [(k, b'{"type": "status", "reason": "' + b"x" * TEN_MB + b'"}')
                          for k in (status, cmd, order)],
        "flood of 10,000 messages": [
            (keys.status(agents[i % len(agents)]),
             wire(f.status(agents[i % len(agents)], f"flood-{i}"))) for i in range(5000)] + [
            (keys.cmd(agents[i % len(agents)]),
             wire(f.query(agents[i % len(agents)], f"flood-q{i}"))) for i in range(5000)],
        "knowledge with NaN value": [
            (knowledge, wire(f.knowledge(robot, "base_pose_at_workspace", value=float("nan")))),
            (knowledge, wire(f.knowledge(robot, "base_pose_at_workspace",
                                         value=[float("inf"), 0]))),
            (knowledge, wire(f.knowledge(robot, "base_pose_at_workspace", value=1)).replace(
                b'"value": 1', b'"value": 1e999')),
        ],
        "status with NaN in learned": [
            (status, wire(f.status(robot, "nan-1", learned=[{"item": "x",
                                                              "value": float("nan")}]))),
            (status, wire(f.status(robot, "nan-2", progress=float("nan"), state="progress"))),
        ],
        "lone surrogates": [
            (status, wire(f.status(robot, "sur-1", reason="x")).replace(b'"x"', b'"\\ud800"')),
            (status, wire(f.status(robot, "sur-2")).replace(b'"sur-2"', b'"\\udfff"')),
            (knowledge, wire(f.knowledge(robot, "x")).replace(b'"x"', b'"\\ud800x"')),
            (cmd, wire(f.query(robot, "sur-3")).replace(b'"sur-3"', b'"\\ud83d"')),
        ],
    }
