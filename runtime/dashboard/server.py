"""The dashboard's web app: pages, a live stream per cell, controls and /metrics.

Routes (all on one port):

    /                          the factory view: every followed cell (one cell: its page)
    /cell/{cell}               the cell's page
    /api/cells                 the followed cells
    /api/cell/{cell}/state     the cell's view now (JSON)
    /api/cell/{cell}/stream    server-sent events: `snapshot` once, then a `delta` per change
    /api/cell/{cell}/runs/{run}  an earlier run, kept read-only (the list is in the state)
    /api/cell/{cell}/control   POST a control (JSON {command, target?, goal?, reason?})
    /api/factory               the factory coordinator's state (with `dashboard --factory`)
    /metrics                   Prometheus text
    /static/...                the page's files and the vendored libraries (no CDN)

Controls go to the daemon as `Control` messages on the cell's control key, from the
dashboard's bus session (the `operator` identity on a secure bus); the daemon answers with
a `control` event, which the page shows as it shows every event. A control must come as
JSON (`runtime.dashboard.web.json_object`).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sse_starlette.sse import EventSourceResponse
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from runtime.bus.interface import Bus
from runtime.bus.messages import BusMessageError, Control
from runtime.cell.model import Cell
from runtime.dashboard.auth import HttpGuard
from runtime.dashboard.follower import Follower
from runtime.dashboard.metrics import CONTENT_TYPE, exposition
from runtime.dashboard.model import CellView
from runtime.dashboard.web import STATIC, Streams, ThreadedServer, json_object

PING_S = 10  # keep-alive comments on idle streams (proxies drop silent ones)
STREAM_QUEUE = 10_000  # deltas a slow page may lag behind before it is cut off
CONTROL_LISTENER_S = 1.0  # how long to look for the daemon's control subscriber


@dataclass
class FollowedCell:
    """One cell the dashboard follows: its bus, its view and what feeds the view."""

    cell: Cell
    bus: Bus
    view: CellView
    follower: Follower


def build_app(cells: dict[str, FollowedCell], streams: Streams, *, controls: bool = True,
              operator: str = "dashboard", guard: HttpGuard | None = None,
              factory: Callable[[], dict | None] | None = None) -> Starlette:
    """The ASGI app over the followed cells, its page streams in `streams`;
    `controls=False` makes the page read-only. `guard` decides who may read and who may
    send controls (runtime.dashboard.auth; default: open, loopback names only); a control
    sent by a signed-in person is journaled as theirs (`by=alice (operator)`)."""
    guard = guard or HttpGuard("open", ())
    read, press = guard.guard("viewer", "operator"), guard.guard("operator")

    def may_press(request: Request) -> bool:
        """Whether the page shows the controls live: not --read-only, and an operator's."""
        who = guard.person(request)
        return controls and who is not None and who.role == "operator"

    def followed(request: Request) -> FollowedCell | None:
        return cells.get(request.path_params["cell"])

    async def index(request: Request) -> Response:
        if len(cells) == 1:
            return RedirectResponse(f"/cell/{next(iter(cells))}")
        return FileResponse(STATIC / "index.html")

    async def cell_page(request: Request) -> Response:
        if followed(request) is None:
            return _not_followed(request)
        return FileResponse(STATIC / "cell.html")

    async def cell_list(request: Request) -> Response:
        return JSONResponse({"cells": [{"name": n, "description": c.cell.description}
                                       for n, c in cells.items()],
                             "controls": may_press(request)})

    async def state(request: Request) -> Response:
        fc = followed(request)
        if fc is None:
            return _not_followed(request)
        return JSONResponse({**fc.view.snapshot(), "controls": may_press(request)})

    async def past_run(request: Request) -> Response:
        fc = followed(request)
        if fc is None:
            return _not_followed(request)
        past = fc.view.past_run(request.path_params["run"])
        if past is None:
            return JSONResponse({"error": f"run {request.path_params['run']!r} is not kept "
                                 "here"}, 404)
        return JSONResponse({**past, "controls": False})

    async def stream(request: Request) -> Response:
        fc = followed(request)
        if fc is None:
            return _not_followed(request)

        async def events():
            # Everything is set up here, when the response starts, so that the finally
            # below undoes it whatever becomes of the connection.
            loop = asyncio.get_running_loop()
            deltas: asyncio.Queue[tuple[int, str] | None] = streams.open(STREAM_QUEUE)

            def hand_on(rev: int, delta: str) -> None:  # on a bus thread, under the lock
                loop.call_soon_threadsafe(_put, deltas, (rev, delta))

            stop = fc.view.listen(hand_on)
            try:
                first = {**fc.view.snapshot(), "controls": may_press(request)}
                yield {"event": "snapshot", "data": json.dumps(first)}
                while True:
                    item = await deltas.get()
                    if item is None:  # the page fell too far behind: it reconnects
                        return
                    if item[0] > first["rev"]:  # not already in the snapshot
                        yield {"event": "delta", "data": item[1]}
            finally:
                stop()
                streams.close(deltas)

        return EventSourceResponse(events(), ping=PING_S)

    async def control(request: Request) -> Response:
        fc = followed(request)
        if fc is None:
            return _not_followed(request)
        if not controls:
            return JSONResponse({"error": "this dashboard is read-only (--read-only)"}, 403)
        body = await json_object(request)
        if isinstance(body, Response):
            return body
        try:
            who = guard.person(request)
            msg = Control(cell=fc.cell.name, command=body.get("command"),
                          target=body.get("target"), goal=body.get("goal") or [],
                          reason=str(body.get("reason") or ""),
                          by=who.label if guard.mode == "login" and who else operator)
        except (ValueError, TypeError, BusMessageError) as err:
            return JSONResponse({"error": str(err)}, 400)
        sent = await asyncio.to_thread(_send_control, fc.bus, msg)
        if not sent:
            return JSONResponse({"error": f"no daemon of cell {fc.cell.name} is listening for "
                                 "controls"}, 409)
        return JSONResponse({"sent": msg.to_dict()}, 202)

    async def factory_state(request: Request) -> Response:
        """The factory coordinator's state (orders, quotes, where each went and why)."""
        if factory is None:
            return JSONResponse({"error": "this dashboard follows no factory"}, 404)
        state = await asyncio.to_thread(factory)
        if state is None:
            return JSONResponse({"error": "no coordinator answered"}, 503)
        return JSONResponse(state)

    async def metrics(request: Request) -> Response:
        body = await asyncio.to_thread(exposition, [c.view for c in cells.values()])
        return Response(body, media_type=CONTENT_TYPE)

    return Starlette(routes=[
        Route("/", read(index)),
        Route("/cell/{cell}", read(cell_page)),
        Route("/api/cells", read(cell_list)),
        Route("/api/cell/{cell}/state", read(state)),
        Route("/api/cell/{cell}/stream", read(stream)),
        Route("/api/cell/{cell}/runs/{run}", read(past_run)),
        Route("/api/cell/{cell}/control", press(control), methods=["POST"]),
        Route("/api/factory", read(factory_state)),
        Route("/metrics", metrics),  # for scrapers: counts, no controls
        *guard.routes(),
        Mount("/static", app=StaticFiles(directory=STATIC), name="static"),
    ])


def _put(deltas: asyncio.Queue, delta: tuple[int, str]) -> None:
    try:
        deltas.put_nowait(delta)
    except asyncio.QueueFull:
        while not deltas.empty():
            deltas.get_nowait()
        deltas.put_nowait(None)


def _send_control(bus: Bus, msg: Control) -> bool:
    key = bus.keys.control()
    if not bus.wait_for_subscriber(key, CONTROL_LISTENER_S):
        return False
    bus.publish(key, msg)
    return True


def _not_followed(request: Request) -> Response:
    return JSONResponse({"error": f"cell {request.path_params['cell']!r} is not followed here"},
                        404)


class DashboardServer:
    """The dashboard running: followers on the bus and the web server on a thread."""

    def __init__(self, cells: list[tuple[Bus, Cell]], host: str, port: int, *,
                 controls: bool = True, operator: str = "dashboard",
                 guard: HttpGuard | None = None, tls: tuple[Path, Path] | None = None,
                 factory: Callable[[], dict | None] | None = None) -> None:
        """`factory`: what answers the factory coordinator's state, for /api/factory."""
        self.cells: dict[str, FollowedCell] = {}
        try:
            for bus, cell in cells:
                view = CellView(cell)
                self.cells[cell.name] = FollowedCell(cell, bus, view, Follower(bus, view))
            streams = Streams()
            self.guard = guard or HttpGuard("open", (host,))
            self._http = ThreadedServer(build_app(self.cells, streams, controls=controls,
                                                  operator=operator, guard=self.guard,
                                                  factory=factory),
                                        host, port, name="dashboard", streams=streams, tls=tls)
        except BaseException:
            self._close_followers()
            raise
        self.url = self._http.url

    def view(self, cell: str) -> CellView:
        """The live view of one followed cell."""
        return self.cells[cell].view

    def _close_followers(self) -> None:
        for fc in self.cells.values():
            fc.follower.close()

    def close(self) -> None:
        """Stop serving and following (the buses stay open: they are the caller's)."""
        self._http.close()
        self._close_followers()


def serve(bus: Bus, cell: Cell, host: str, port: int, *, controls: bool = True,
          guard: HttpGuard | None = None,
          tls: tuple[Path, Path] | None = None) -> DashboardServer:
    """Serve one cell's dashboard from an open bus session, without blocking: the page at
    `url`, /metrics on the same port. The daemon calls this for `shopfloor run --http`
    (`controls=False`: --read-only)."""
    return DashboardServer([(bus, cell)], host, port, controls=controls, guard=guard, tls=tls)
