"""The worker screen: the current order in a browser, answered with buttons.

A second text fallback beside the terminal console, for a worker at a tablet or a wall
screen: the one current order in large text, and Finish, Problem and Repeat buttons. It
is a `Responder` of the human agent proxy (agents.human): `order()` shows the order and
blocks until the worker presses Finish or Problem, or the proxy stops. Only orders and the
worker's own answers appear on the screen, never a log line.

The page follows the responder by server-sent events, so a new order shows at once; an
answer names the order it is for (the nonce handed out when it was shown:
runtime.bus.evidence), so a press on a screen that still shows the last order cannot
answer the next one, and a finish counts once. The page shows the time left to answer;
when it runs out the screen says the order timed out and what happens next.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sse_starlette.sse import EventSourceResponse
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from agents.human import PROBLEM_REASON, FinishGate, FinishRefused
from agents.protocol import Outcome
from hmi.phrasing import Phrasebook, order_request
from runtime.bus.messages import Command
from runtime.dashboard.auth import HttpGuard
from runtime.dashboard.web import STATIC, Streams, ThreadedServer, json_object

ANSWERS = ("finish", "problem", "repeat")
MAX_REASON = 200  # characters of a typed problem reason kept


@dataclass(frozen=True)
class ShownOrder:
    """What the screen shows: the order's number, action id, nonce, sentence, when it was
    shown and until when it may be answered (UTC s)."""

    number: int
    action_id: str | None
    nonce: str
    text: str
    since: float
    until: float
    repeats: int = 0

    def to_json(self) -> dict[str, Any]:
        return {"number": self.number, "action_id": self.action_id, "nonce": self.nonce,
                "text": self.text, "since": self.since, "until": self.until,
                "left_s": max(0.0, round(self.until - time.time(), 1)),
                "repeats": self.repeats}


class ScreenResponder:
    """Shows each order on the worker's browser screen and waits for Finish or Problem."""

    def __init__(self, phrasebook: Phrasebook | None = None, *, host: str = "127.0.0.1",
                 port: int = 0, addressee: str = "Worker", agent: str = "worker",
                 guard: HttpGuard | None = None, tls: tuple[Path, Path] | None = None) -> None:
        self.phrasebook = phrasebook or Phrasebook()
        self.addressee, self.agent = addressee, agent
        self.orders = 0
        self._lock = threading.Lock()
        self._current: ShownOrder | None = None
        self._answer: tuple[str, str, Outcome | None] | None = None
        self._gate: FinishGate | None = None
        self._answered = threading.Condition(self._lock)
        self._cancelled = False
        self._said = ""  # the last confirmation, shown until the next order
        self._listeners: list[Any] = []
        self._streams = Streams()
        # who may see and answer: with logins, only the worker's own (runtime.dashboard.auth)
        self.guard = guard or HttpGuard("open", (host,))
        self._http = ThreadedServer(self._app(), host, port, name=f"screen-{agent}",
                                    streams=self._streams, tls=tls)
        self.url = self._http.url

    # -- the Responder -------------------------------------------------------------------

    def order(self, cmd: Command, gate: FinishGate | None = None) -> Outcome:
        """Show the order, then wait for the worker's answer (or a cancel, or the order's
        time running out)."""
        gate = gate or FinishGate(cmd)
        text = self.phrasebook.order(order_request(cmd), self.addressee)
        with self._lock:
            self.orders += 1
            delivery = gate.deliver("screen")
            self._gate = gate
            self._current = ShownOrder(self.orders, cmd.action_id, delivery.nonce, text,
                                       delivery.delivered, delivery.delivered + gate.left())
            self._answer, self._said = None, ""
            self._publish()
            while self._answer is None and not self._cancelled and gate.left() > 0:
                self._answered.wait(min(0.5, max(gate.left(), 0.01)))
            answer, reason, finished = self._answer or (
                "cancelled" if self._cancelled else "timeout", "", None)
            self._current, self._gate = None, None
            if answer == "finish":
                self._said = self.phrasebook.reply("confirm.finish")
            elif answer == "problem":
                self._said = self.phrasebook.reply("confirm.problem")
            elif answer == "timeout":
                self._said = (f"Order {self.orders} timed out: no answer within "
                              f"{gate.timeout:.0f} s. The cell plans on without it; do not "
                              "finish it now, wait for the next order.")
            self._publish()
        if finished is not None:
            return finished
        if answer == "timeout":
            return gate.timed_out()
        if answer == "problem":
            return Outcome(False, f"{PROBLEM_REASON}: {reason}" if reason else PROBLEM_REASON)
        return Outcome(False, "order cancelled")

    def cancel(self) -> None:
        """End a pending order at once (the proxy is stopping)."""
        with self._lock:
            self._cancelled = True
            self._answered.notify_all()
            self._publish()  # the page says the work is over before the server goes

    def close(self) -> None:
        """Cancel any order and stop serving the screen."""
        self.cancel()
        self._http.close()

    # -- what the page sees ----------------------------------------------------------

    def view(self) -> dict[str, Any]:
        """The screen's content as JSON data."""
        with self._lock:
            return self._view()

    def _view(self) -> dict[str, Any]:
        return {"agent": self.agent, "order": self._current.to_json() if self._current else None,
                "said": self._said, "stopped": self._cancelled}

    def _publish(self) -> None:
        """Hand the screen's new content to every open page (the lock is held)."""
        text = json.dumps(self._view())
        for hand_on in list(self._listeners):
            hand_on(text)

    def answer(self, word: str, nonce: str | None, reason: str = "",
               identity: str | None = None) -> str | None:
        """The worker pressed a button on the order shown as `nonce`, as `identity` (the
        screen's login; default, with no logins: the worker the order is for); None if
        taken, else why not."""
        if word not in ANSWERS:
            return f"unknown answer {word!r} (expected {', '.join(ANSWERS)})"
        with self._lock:
            current, gate = self._current, self._gate
            if current is None or gate is None or self._answer is not None:
                return "there is no order waiting for an answer"
            if nonce != current.nonce:
                return "that answer is for another order than the one waiting"
            finished = None
            if word == "finish":
                try:
                    finished = gate.finish(nonce, identity or gate.agent)
                except FinishRefused as err:
                    return f"not taken: {err}"
            if word == "repeat":
                self._current = dataclasses.replace(current, repeats=current.repeats + 1)
                self._said = self.phrasebook.reply("confirm.repeat")
            else:
                self._answer = (word, reason.strip()[:MAX_REASON], finished)
                self._answered.notify_all()
            self._publish()
        return None

    def _app(self) -> Starlette:
        page = STATIC / "screen.html"

        async def index(request: Request) -> Response:
            return FileResponse(page)

        async def state(request: Request) -> Response:
            return JSONResponse(self.view())

        async def stream(request: Request) -> Response:

            async def events():
                # set up when the response starts, so the finally below always undoes it
                loop = asyncio.get_running_loop()
                updates: asyncio.Queue[str | None] = self._streams.open()

                def hand_on(text: str) -> None:
                    loop.call_soon_threadsafe(updates.put_nowait, text)

                with self._lock:
                    self._listeners.append(hand_on)
                    first = json.dumps(self._view())
                try:
                    yield {"event": "screen", "data": first}
                    while (text := await updates.get()) is not None:
                        yield {"event": "screen", "data": text}
                finally:
                    with self._lock:
                        self._listeners.remove(hand_on)
                    self._streams.close(updates)

            return EventSourceResponse(events(), ping=10)

        async def answer(request: Request) -> Response:
            who = self.guard.person(request)
            if self.guard.mode == "login" and (who is None or who.name != self.agent):
                return JSONResponse({"error": f"only {self.agent} answers {self.agent}'s "
                                     "orders"}, 403)
            body = await json_object(request)
            if isinstance(body, Response):
                return body
            refused = self.answer(str(body.get("answer")), body.get("order"),
                                  str(body.get("reason") or ""),
                                  who.name if self.guard.mode == "login" and who else None)
            if refused:
                return JSONResponse({"error": refused}, 409)
            return JSONResponse({"taken": body.get("answer")})

        worker = self.guard.guard("worker")
        return Starlette(routes=[
            Route("/", worker(index)), Route("/api/screen", worker(state)),
            Route("/api/stream", worker(stream)),
            Route("/api/answer", worker(answer), methods=["POST"]), *self.guard.routes(),
            Mount("/static", app=StaticFiles(directory=STATIC), name="static"),
        ])
