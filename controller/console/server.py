"""The console's web server: one page, a websocket for live data, a small JSON API.

aiohttp serves everything from one asyncio loop: the static page (``static/``, with uPlot
vendored beside it, so the browser needs no network), ``/ws`` (every telemetry message,
event, heartbeat and status snapshot, as JSON, the moment the bridge receives it; the page
draws them once per animation frame), and ``/api/...``:

=====================================  ==========================================================
``POST /api/command``                  ``{"cmd": name, "args": {...}}`` -> one protocol command,
                                       the service's reply as it is (ok, state, result | error)
``GET /api/records``                   records the service can load (manifest, synthetic, files)
``GET /api/preview?record&scale&mass`` feasibility preview (same functions as the service's load)
``GET /api/runs``                      recorded runs, newest first
``GET /api/runs/NAME/report``          metrics, trips, figures, channels of one run
``GET /api/runs/NAME/figure/FILE.png`` one report figure
``GET /api/runs/NAME/channel?name=CH`` one recorded channel (min/max decimated)
``GET /api/extensions``                further pages (see :data:`EXTENSIONS`)
=====================================  ==========================================================

Security: with a token set, every request must carry it (cookie set by ``/?token=...``, or
the ``X-Operator-Token`` header).  Every request that is not a GET (the commands) must also
carry the ``X-Shaketable`` header, and the websocket a same-origin ``Origin``: a page from
another site cannot add the header without a CORS preflight this server never grants, so a
foreign page open in the operator's browser cannot press the buttons.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import tempfile
from pathlib import Path
from typing import Any, Callable

from aiohttp import WSMsgType, web

from controller.console import library as L
from controller.console.bridge import ServiceBridge
from controller.service import protocol as P

STATIC = Path(__file__).parent / "static"
TOKEN_COOKIE = "shaketable_token"
_WS_QUEUE = 4096

#: Further console pages.  Each entry is ``f(app, console) -> {"id", "title", "script"}``: it
#: adds its own routes to ``app`` (under ``/api/<id>/``) and names a script under ``static/``
#: that registers the tab with ``window.consolePages.push({...})``.  The identification,
#: compensation and drive-iteration steps of the accuracy workflow plug in here.
EXTENSIONS: list[Callable[[web.Application, "Console"], dict[str, str]]] = []


class Console:
    """The web console: a :class:`ServiceBridge` behind an aiohttp application."""

    def __init__(self, bridge: ServiceBridge, *, token: str | None = None,
                 report_dir: Path | None = None):
        self.bridge = bridge
        self.token = token or None
        self._tmp = None
        if report_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="shaketable-console-")
            report_dir = Path(self._tmp.name)
        self.report_dir = Path(report_dir)
        self.sockets: dict[web.WebSocketResponse, asyncio.Queue] = {}
        self.app = self._build_app()

    # -- application -------------------------------------------------------------------------
    def _build_app(self) -> web.Application:
        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._index)
        app.router.add_get("/favicon.ico", self._no_content)
        app.router.add_static("/static/", STATIC, append_version=False)
        app.router.add_get("/ws", self._ws)
        r = app.router
        r.add_post("/api/command", self._command)
        r.add_get("/api/records", self._records)
        r.add_get("/api/preview", self._preview)
        r.add_get("/api/runs", self._runs)
        r.add_get("/api/runs/{name}/report", self._report)
        r.add_get("/api/runs/{name}/figure/{file}", self._figure)
        r.add_get("/api/runs/{name}/channel", self._channel)
        self.extensions = [ext(app, self) for ext in EXTENSIONS]
        r.add_get("/api/extensions", self._extensions)
        app.on_startup.append(self._on_startup)
        app.on_cleanup.append(self._on_cleanup)
        return app

    async def _on_startup(self, app: web.Application) -> None:
        self.bridge.start(asyncio.get_running_loop(), self.publish)

    async def _on_cleanup(self, app: web.Application) -> None:
        for ws in list(self.sockets):
            await ws.close()
        await asyncio.get_running_loop().run_in_executor(None, self.bridge.close)
        if self._tmp is not None:
            self._tmp.cleanup()

    # -- security ----------------------------------------------------------------------------
    def _token_ok(self, request: web.Request) -> bool:
        if self.token is None:
            return True
        given = request.headers.get("X-Operator-Token") or request.cookies.get(TOKEN_COOKIE) or ""
        return hmac.compare_digest(given.encode(), self.token.encode())

    @web.middleware
    async def _guard(self, request: web.Request, handler):
        path = request.path
        if path == "/" and self.token is not None and "token" in request.query:
            if not hmac.compare_digest(request.query["token"].encode(), self.token.encode()):
                raise web.HTTPUnauthorized(text="wrong operator token")
            resp = web.HTTPFound("/")
            resp.set_cookie(TOKEN_COOKIE, self.token, httponly=True, samesite="Strict")
            raise resp
        if not self._token_ok(request):
            raise web.HTTPUnauthorized(text="operator token required: open /?token=<token>")
        if request.method != "GET" and request.headers.get("X-Shaketable") != "1":
            raise web.HTTPForbidden(text="missing X-Shaketable header (cross-site request refused)")
        if path == "/ws":
            origin = request.headers.get("Origin")
            if origin is not None and origin.split("://", 1)[-1] != request.host:
                raise web.HTTPForbidden(text=f"websocket from a foreign origin {origin!r} refused")
        return await handler(request)

    # -- live data -----------------------------------------------------------------------------
    def publish(self, message: dict[str, Any]) -> None:
        """On the loop: queue ``message`` for every open page (the oldest is dropped for a
        page that has fallen 4096 messages behind: a stale sample is worthless)."""
        text = json.dumps(message)
        for q in self.sockets.values():
            if q.full():
                q.get_nowait()
            q.put_nowait(text)

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(max_msg_size=1 << 16)
        await ws.prepare(request)
        q: asyncio.Queue = asyncio.Queue(_WS_QUEUE)
        q.put_nowait(json.dumps({"kind": "hello", "link": self.bridge.link,
                                 "status": self.bridge.snapshot,
                                 "service": self.bridge.command_endpoint,
                                 "commands": list(P.COMMANDS)}))
        self.sockets[ws] = q
        sender = asyncio.create_task(self._send_loop(ws, q))
        try:
            async for msg in ws:   # the page sends nothing; reading notices the close
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self.sockets.pop(ws, None)
            sender.cancel()
        return ws

    @staticmethod
    async def _send_loop(ws: web.WebSocketResponse, q: asyncio.Queue) -> None:
        while not ws.closed:
            text = await q.get()
            try:
                await ws.send_str(text)
            except (ConnectionError, RuntimeError):
                return

    # -- API -------------------------------------------------------------------------------------
    @staticmethod
    async def _no_content(request: web.Request) -> web.Response:
        return web.Response(status=204)

    async def _index(self, request: web.Request) -> web.FileResponse:
        return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def _command(self, request: web.Request) -> web.Response:
        try:
            body = await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise web.HTTPBadRequest(text="the body must be JSON: {\"cmd\": ..., \"args\": {...}}")
        if not isinstance(body, dict) or not isinstance(body.get("cmd"), str) \
                or not isinstance(body.get("args", {}), dict):
            raise web.HTTPBadRequest(text="the body must be {\"cmd\": str, \"args\": map}")
        return web.json_response(await self.bridge.command(body["cmd"], body.get("args", {})))

    def _paths(self) -> dict[str, Any]:
        snap = self.bridge.snapshot
        if not snap or "paths" not in snap:
            raise web.HTTPServiceUnavailable(text="no status from the service yet: "
                                                  + self.bridge.link["message"])
        return snap["paths"]

    async def _blocking(self, fn, *args):
        try:
            return await asyncio.get_running_loop().run_in_executor(None, fn, *args)
        except L.LibraryError as exc:
            raise web.HTTPNotFound(text=str(exc)) from None

    async def _records(self, request: web.Request) -> web.Response:
        return web.json_response(await self._blocking(L.list_records, self._paths()))

    async def _preview(self, request: web.Request) -> web.Response:
        q = request.query
        try:
            scale = float(q.get("scale", "1"))
            mass = float(q.get("mass_kg", "0"))
        except ValueError:
            raise web.HTTPBadRequest(text="scale and mass_kg must be numbers") from None
        if not q.get("record"):
            raise web.HTTPBadRequest(text="record is required")
        rate = float(self.bridge.snapshot.get("rate_hz", 1000)) if self.bridge.snapshot else 1000.0
        try:
            data = await asyncio.get_running_loop().run_in_executor(
                None, L.preview, self._paths(), rate, q["record"], scale, mass)
        except L.LibraryError as exc:
            raise web.HTTPUnprocessableEntity(text=str(exc)) from None
        return web.json_response(data)

    async def _runs(self, request: web.Request) -> web.Response:
        return web.json_response(await self._blocking(L.list_runs, self._paths()["recording_dir"]))

    async def _report(self, request: web.Request) -> web.Response:
        return web.json_response(await self._blocking(
            L.run_report, self._paths()["recording_dir"], request.match_info["name"], self.report_dir))

    async def _figure(self, request: web.Request) -> web.FileResponse:
        name, file = request.match_info["name"], request.match_info["file"]
        try:
            L.run_path(self._paths()["recording_dir"], name)   # a recording's name, nothing else
        except L.LibraryError as exc:
            raise web.HTTPNotFound(text=str(exc)) from None
        p = self.report_dir / name / file
        if "/" in file or "\\" in file or not file.endswith(".png") or not p.is_file():
            raise web.HTTPNotFound(text=f"no figure {file!r} for {name!r} (open its report first)")
        return web.FileResponse(p)

    async def _channel(self, request: web.Request) -> web.Response:
        return web.json_response(await self._blocking(
            L.run_channel, self._paths()["recording_dir"], request.match_info["name"],
            request.query.get("name", "")))

    async def _extensions(self, request: web.Request) -> web.Response:
        return web.json_response(self.extensions)


async def serve(console: Console, host: str, port: int, ready: Callable[[str], None] | None = None,
                stop: asyncio.Event | None = None) -> None:
    """Run the console on ``host:port`` until ``stop`` is set (forever without one)."""
    runner = web.AppRunner(console.app, access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    await site.start()
    try:
        if ready is not None:
            ready(f"http://{host if ':' not in host else f'[{host}]'}:{port}/")
        await (stop.wait() if stop is not None else asyncio.Event().wait())
    finally:
        await runner.cleanup()
