"""The human agent proxy: a command for a worker becomes an order given through an HMI.

The proxy speaks the same bus protocol as a robot adapter, so the dispatcher does not care
who is doing the work. How the order reaches the worker (speech, console, a script) is a
`Responder`; `ScriptedResponder` lets the runtime run complete without audio.
"""

from __future__ import annotations

import argparse
import secrets
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Protocol

from agents.journal import ExecutionJournal, configured_journal
from agents.protocol import Adapter, AgentConfig, Outcome, Report, serve
from runtime.bus.evidence import Delivery, Finish, finish_problem
from runtime.bus.interface import Bus
from runtime.bus.messages import Command
from runtime.errors import ShopfloorError

PROBLEM_REASON = "worker reported a problem"
TIMED_OUT = "the worker did not answer in time"


class FinishRefused(ShopfloorError):
    """A finish the rule does not let count; the message is for the worker."""


class FinishGate:
    """The finish rule (runtime.bus.evidence) at the worker's end, for one command.

    The channel calls `deliver` at the moment the order is shown or spoken: that hands out
    a fresh nonce and reports the delivery to the daemon. `finish` then turns the worker's
    answer into a succeeded Outcome carrying its evidence, only for that delivery, dated
    after it, from the worker's identity, once, and before `deadline`: the time the daemon
    gives up on the order, counted from when the command arrived (monotonic s), so the HMI
    closes an order before the daemon replans it away."""

    def __init__(self, cmd: Command, report: Callable[[Delivery], None] | None = None,
                 received: float | None = None) -> None:
        self.cmd, self.agent = cmd, cmd.agent
        self.timeout = cmd.timeout
        self.deadline = (time.monotonic() if received is None else received) + cmd.timeout
        self.delivery: Delivery | None = None
        self._report = report or (lambda _delivery: None)
        self._used: set[str] = set()
        self._lock = threading.Lock()

    def deliver(self, channel: str) -> Delivery:
        """The order is being shown on `channel` now: its new nonce (an earlier delivery of
        the same command, on another channel, no longer counts)."""
        delivery = Delivery(secrets.token_hex(8), channel, time.time())
        with self._lock:
            self.delivery = delivery
        self._report(delivery)
        return delivery

    def left(self) -> float:
        """Seconds until the order times out (negative once it has)."""
        return self.deadline - time.monotonic()

    def finish(self, nonce: str | None, identity: str, *, at: float | None = None,
               transcript: str | None = None, confidence: str | None = None) -> Outcome:
        """The worker's finish for the order `nonce`, taken at `at` (UTC s, default now);
        raises FinishRefused, saying why, if it does not count."""
        with self._lock:
            delivery = self.delivery
            if delivery is None or nonce != delivery.nonce:
                raise FinishRefused("that answer was for another order than the one shown")
            finish = Finish(delivery.nonce, delivery.channel, identity, delivery.delivered,
                            time.time() if at is None else at, transcript, confidence)
            problem = finish_problem(delivery, finish, self.agent, self._used)
            if problem is None and self.left() <= 0:
                problem = "the order had already timed out"
            if problem is not None:
                raise FinishRefused(problem)
            self._used.add(nonce)
        return Outcome(True, evidence=finish.to_json())

    def timed_out(self) -> Outcome:
        """The failure an HMI answers with once `left()` ran out."""
        return Outcome(False, f"{TIMED_OUT} ({self.timeout:.0f} s)")


class Responder(Protocol):
    """Gives one order to the worker and blocks until they answer ("finish" or a problem).

    The order is delivered through `gate` (a gate of its own when None: a responder used
    alone), and a finish counts only through it. A responder may also have `cancel()`,
    which the proxy calls on stop to end a pending order early.
    """

    def order(self, cmd: Command, gate: FinishGate | None = None) -> Outcome: ...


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

    def order(self, cmd: Command, gate: FinishGate | None = None) -> Outcome:
        gate = gate or FinishGate(cmd)
        with self._lock:
            number = len(self.answers) + 1
            answer = "problem" if number in self.problem_at else "finish"
            self.answers.append(answer)
        delivery = gate.deliver("scripted")
        if self._cancel.wait(cmd.duration if self.delay is None else self.delay):
            return Outcome(False, "order cancelled")
        if answer == "problem":
            return Outcome(False, PROBLEM_REASON)
        return gate.finish(delivery.nonce, gate.agent)

    def cancel(self) -> None:
        """End a pending order at once (the proxy is stopping)."""
        self._cancel.set()


class HumanProxy(Adapter):
    """Adapter for a human worker: each command is one order through the responder, given
    through a FinishGate whose deliveries go to the daemon as progress statuses with their
    evidence. The order's time runs from when its command arrived."""

    def __init__(self, bus: Bus, agent_id: str, responder: Responder,
                 heartbeat_period: float = 0.5, *, journal: str | Path | None = None) -> None:
        super().__init__(bus, agent_id, heartbeat_period, journal=journal)
        self.responder = responder
        self._arrived: dict[str, float] = {}  # action id -> when its command came (monotonic)

    def on_receive(self, cmd: Command, count: int) -> None:
        self._arrived[cmd.action_id or ""] = time.monotonic()

    def execute(self, cmd: Command, report: Report) -> Outcome:
        report(f"order given to {self.agent_id}", None)

        def delivered(delivery: Delivery) -> None:
            self._publish(cmd, "progress", reason=f"order delivered on the {delivery.channel}",
                          evidence=delivery.to_json())

        gate = FinishGate(cmd, delivered, self._arrived.pop(cmd.action_id or "", None))
        return self.responder.order(cmd, gate)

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
