"""The web server: the phone page over HTTP(S) and TidyBot++'s Socket.IO endpoint, in a thread of its own.

``GET /`` is the page (``static/index.html``), ``/static/`` its scripts. Each Socket.IO ``message``
is answered at once with an ``echo`` of its ``timestamp`` (the page shows the round-trip time)
and handed to ``receive`` (the session), which never raises on bad input. Every
``STATUS_PERIOD_S`` every page gets a ``status`` event with ``status()`` (recording or not, ...).
"""

from __future__ import annotations

import asyncio
import math
import ssl
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import socketio
from aiohttp import web

STATIC_DIR = Path(__file__).resolve().parent / "static"
START_TIMEOUT_S = 10.0
STATUS_PERIOD_S = 0.5


def build_app(receive: Callable[[Any], None], status: Callable[[], dict[str, Any]]) -> web.Application:
    """The aiohttp application: page, scripts and the Socket.IO server."""
    sio = socketio.AsyncServer(async_mode="aiohttp")
    app = web.Application()
    sio.attach(app)

    async def broadcast_status(_app: web.Application) -> Any:
        async def loop() -> None:
            while True:
                await sio.emit("status", status())
                await asyncio.sleep(STATUS_PERIOD_S)

        task = asyncio.create_task(loop())
        yield
        task.cancel()

    app.cleanup_ctx.append(broadcast_status)

    @sio.on("message")
    async def message(sid: str, data: Any) -> None:
        timestamp = data.get("timestamp") if isinstance(data, dict) else None
        if isinstance(timestamp, (int, float)) and not isinstance(timestamp, bool) and math.isfinite(timestamp):
            await sio.emit("echo", timestamp, to=sid)
        receive(data)

    async def index(_request: web.Request) -> web.FileResponse:
        return web.FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    app.router.add_get("/", index)
    app.router.add_static("/static/", STATIC_DIR)
    return app


class TeleopServer:
    """Serves :func:`build_app` on ``host:port`` (``port`` 0 picks a free one) until :meth:`stop`."""

    def __init__(
        self,
        receive: Callable[[Any], None],
        status: Callable[[], dict[str, Any]],
        host: str,
        port: int,
        ssl_context: ssl.SSLContext | None = None,
    ) -> None:
        self.receive, self.status = receive, status
        self.host, self.port, self.ssl_context = host, port, ssl_context
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def scheme(self) -> str:
        return "https" if self.ssl_context is not None else "http"

    def start(self) -> None:
        """Bind and serve in a daemon thread; raises what binding raised (a port in use, say)."""
        self._thread = threading.Thread(target=self._serve, name="homer-teleop-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S):
            raise TimeoutError(f"the teleop server did not start within {START_TIMEOUT_S} s")
        if self._error is not None:
            raise self._error

    def _serve(self) -> None:
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        self._loop = loop
        try:
            loop.run_until_complete(self._start_site())
        except BaseException as exc:  # reported to start()'s caller
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        loop.run_forever()
        loop.run_until_complete(self._runner.cleanup())  # type: ignore[union-attr]
        pending = asyncio.all_tasks(loop)  # Socket.IO's ping and service tasks
        for task in pending:
            task.cancel()
        loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
        loop.close()

    async def _start_site(self) -> None:
        self._runner = web.AppRunner(build_app(self.receive, self.status), access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port, ssl_context=self.ssl_context)
        await site.start()
        self.port = self._runner.addresses[0][1]

    def stop(self) -> None:
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=START_TIMEOUT_S)
