"""The human agent proxy: a command for a worker becomes an order given through an HMI.

The proxy speaks the same bus protocol as a robot adapter, so the dispatcher does not care
who is doing the work. How the order reaches the worker (speech, console, a script) is a
`Responder`; `ScriptedResponder` lets the runtime run complete without audio.
"""

from __future__ import annotations

import argparse
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import Protocol

from agents.journal import ExecutionJournal, configured_journal
from agents.protocol import Adapter, AgentConfig, Outcome, Report, serve
from runtime.bus.interface import Bus
from runtime.bus.messages import Command
from runtime.errors import ShopfloorError

PROBLEM_REASON = "worker reported a problem"


class Responder(Protocol):
    """Gives one order to the worker and blocks until they answer ("finish" or a problem).

    A responder may also have `cancel()`, which the proxy calls on stop to end a pending
    order early.
    """

    def order(self, cmd: Command) -> Outcome: ...


class ScriptedResponder:
    """Answers "finish" after `delay` seconds (None: after the order's own duration, as the
    daemon scaled it); the orders numbered in `problem_at` (1-based) are answered "problem"
    instead."""

    def __init__(self, delay: float | None = 0.0, problem_at: Iterable[int] = ()) -> None:
        if delay is not None and delay < 0:
            raise ShopfloorError(f"responder delay must be >= 0, got {delay}")
        self.delay = delay
        self.problem_at = set(problem_at)
        self.answers: list[str] = []  # what the "worker" said, in order
        self._lock = threading.Lock()
        self._cancel = threading.Event()

    def order(self, cmd: Command) -> Outcome:
        with self._lock:
            number = len(self.answers) + 1
            answer = "problem" if number in self.problem_at else "finish"
            self.answers.append(answer)
        if self._cancel.wait(cmd.duration if self.delay is None else self.delay):
            return Outcome(False, "order cancelled")
        if answer == "problem":
            return Outcome(False, PROBLEM_REASON)
        return Outcome(True)

    def cancel(self) -> None:
        """End a pending order at once (the proxy is stopping)."""
        self._cancel.set()


class HumanProxy(Adapter):
    """Adapter for a human worker: each command is one order through the responder.

    An answer that comes after the daemon gave up on the order (its timeout) is still
    journaled and published as the final status of the original action id."""

    def __init__(self, bus: Bus, agent_id: str, responder: Responder,
                 heartbeat_period: float = 0.5, *, journal: str | Path | None = None) -> None:
        super().__init__(bus, agent_id, heartbeat_period, journal=journal)
        self.responder = responder

    def execute(self, cmd: Command, report: Report) -> Outcome:
        report(f"order given to {self.agent_id}", None)
        return self.responder.order(cmd)

    def stop(self, timeout: float = 5.0) -> None:
        cancel = getattr(self.responder, "cancel", None)
        if callable(cancel):
            cancel()
        super().stop(timeout)


def worker_journal(config: AgentConfig) -> ExecutionJournal:
    """The execution journal of a worker's agent config whose only option is `journal`
    (the console, speech and screen HMIs); any other key is refused, naming the file."""
    options = dict(config.options)
    journal = configured_journal(options.pop("journal", None), config.cell, config.agent,
                                 config.source)
    if options:
        raise ShopfloorError(f"{config.source}: unknown key(s) {', '.join(sorted(options))}")
    return journal


def serve_worker(config: AgentConfig, responder: Responder, journal: ExecutionJournal,
                 kind: str) -> int:
    """Run the worker `config` names, answered by `responder`, until SIGTERM (`serve`)."""

    def make(bus: Bus, conf: AgentConfig) -> HumanProxy:
        return HumanProxy(bus, conf.agent, responder, conf.heartbeat_period, journal=journal)

    return serve(config, make, kind)


def main(config_path: str, argv: list[str]) -> int:
    """`shopfloor agent human --config FILE`: a human proxy as its own process. The YAML
    holds cell, agent, bus, heartbeat_period, journal and `responder: {kind: scripted,
    delay: s, problem_at: [k, ...]}`."""
    parser = argparse.ArgumentParser(
        prog="shopfloor agent human",
        description="Run one human agent proxy on the bus until SIGTERM.",
    )
    parser.parse_args(argv)
    config = AgentConfig.load(config_path)
    opts = dict(config.options)
    spec = opts.pop("responder", {"kind": "scripted"})
    journal = configured_journal(opts.pop("journal", None), config.cell, config.agent,
                                 config.source)
    if opts:
        raise ShopfloorError(f"{config.source}: unknown key(s) {', '.join(sorted(opts))}")
    if not isinstance(spec, dict) or spec.get("kind") != "scripted":
        raise ShopfloorError(f"{config.source}: responder: only {{kind: scripted}} is built in")
    extra = sorted(set(spec) - {"kind", "delay", "problem_at"})
    if extra:
        raise ShopfloorError(f"{config.source}: responder: unknown key(s) {', '.join(extra)}")
    delay, problems = spec.get("delay", 0.0), spec.get("problem_at", [])
    if type(delay) not in (int, float) or not isinstance(problems, list) or not all(
        type(k) is int for k in problems
    ):
        raise ShopfloorError(f"{config.source}: responder: delay is seconds, problem_at a list "
                             "of order numbers")
    return serve_worker(config, ScriptedResponder(float(delay), problems), journal, "human")
