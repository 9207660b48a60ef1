"""An ASGI app served by uvicorn on a thread of its own: the dashboard's and the worker
screen's web server.

Both run inside processes that have other work (the daemon's loop, an agent's adapter), so
the server must not take the main thread: uvicorn runs in a thread with its own event loop,
no signal handlers (uvicorn installs none off the main thread; the host process owns
SIGTERM), and `close()` ends it within a
bounded time. The port is bound before `start` returns, so a busy port is a clear error
at once and `url` is the real address (port 0 picks a free one).
"""

from __future__ import annotations

import asyncio
import socket
import threading
from pathlib import Path
from typing import Any

import uvicorn
from starlette.requests import Request
from starlette.responses import JSONResponse

from runtime.errors import ShopfloorError

DEFAULT_HOST = "127.0.0.1"  # HTTP binds loopback unless told otherwise
STATIC = Path(__file__).with_name("static")  # the pages and the vendored libraries


def parse_address(text: str, what: str = "--http") -> tuple[str, int]:
    """`HOST:PORT` (or `:PORT`, meaning loopback) as a host and a port number."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ShopfloorError(f"{what} {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    return host.strip("[]") or DEFAULT_HOST, int(port)


async def json_object(request: Request) -> dict[str, Any] | JSONResponse:
    """A POST's JSON object, or the error response to send instead. Only
    `application/json` is taken: a plain cross-site form cannot send it, so another page
    in the worker's or supervisor's browser cannot press a button for them."""
    if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
        return JSONResponse({"error": "send application/json"}, 415)
    try:
        body = await request.json()
    except ValueError as err:
        return JSONResponse({"error": f"not JSON: {err}"}, 400)
    if not isinstance(body, dict):
        return JSONResponse({"error": "a JSON object is expected"}, 400)
    return body


class Streams:
    """The open event streams of an app. Each is an asyncio queue on the server's loop that
    ends its stream when it yields None; closing the server ends them all first, so no
    stream is cut in the middle of a send."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._open: dict[asyncio.Queue, asyncio.AbstractEventLoop] = {}

    def open(self, size: int = 0) -> asyncio.Queue:
        """A new stream's queue (call on the server's loop)."""
        queue: asyncio.Queue = asyncio.Queue(size)
        with self._lock:
            self._open[queue] = asyncio.get_running_loop()
        return queue

    def close(self, queue: asyncio.Queue) -> None:
        """The stream has ended."""
        with self._lock:
            self._open.pop(queue, None)

    def end_all(self, timeout: float = 2.0) -> None:
        """Ask every open stream to end and wait (bounded) until they have."""
        with self._lock:
            for queue, loop in self._open.items():
                loop.call_soon_threadsafe(queue.put_nowait, None)
        pause = threading.Event()
        for _ in range(int(timeout / 0.02)):
            with self._lock:
                if not self._open:
                    return
            pause.wait(0.02)


class ThreadedServer:
    """uvicorn serving one ASGI app on a background thread; `url` is where it listens.
    With `tls` (a certificate and its key, PEM files) it serves HTTPS only."""

    def __init__(self, app: Any, host: str, port: int, *, name: str = "http",
                 streams: Streams | None = None, tls: tuple[Path, Path] | None = None) -> None:
        self._streams = streams
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        # IPPROTO_TCP named: asyncio sets TCP_NODELAY on accepted sockets only then, and
        # without it each response's body waited ~40 ms for the ACK of its headers.
        self._socket = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._socket.bind((host, port))
        except OSError as err:
            self._socket.close()
            raise ShopfloorError(f"cannot serve HTTP on {host}:{port}: {err.strerror}") from err
        self._socket.listen(64)
        self.host, self.port = host, self._socket.getsockname()[1]
        shown = f"[{host}]" if family == socket.AF_INET6 else host
        self.url = f"{'https' if tls else 'http'}://{shown}:{self.port}"
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off", log_config=None,
                                timeout_graceful_shutdown=1,
                                ssl_certfile=str(tls[0]) if tls else None,
                                ssl_keyfile=str(tls[1]) if tls else None)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self._thread.start()
        self._started()

    def _serve(self) -> None:
        asyncio.run(self._server.serve(sockets=[self._socket]))

    def _started(self, timeout: float = 10.0) -> None:
        """Wait until uvicorn accepts connections (bounded)."""
        pause = threading.Event()
        for _ in range(int(timeout / 0.02)):
            if self._server.started or not self._thread.is_alive():
                break
            pause.wait(0.02)
        if not self._server.started:
            self.close()
            raise ShopfloorError(f"the HTTP server on {self.url} did not start")

    def close(self, timeout: float = 5.0) -> None:
        """End the open streams, stop serving and wait for the thread, bounded."""
        if self._streams is not None:
            self._streams.end_all()
        self._server.should_exit = True
        self._server.force_exit = True
        self._thread.join(timeout)
        self._socket.close()
