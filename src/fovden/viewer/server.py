"""The viewer's web server: a Starlette app served by uvicorn (``fovden view``).

Endpoints (``docs/viewer.md`` describes them for a client's author):

=========================  ======================================================================
``GET /``                  the page (``static/index.html``; ``static/viewer.js``, ``viewer.css``)
``WS /ws``                 a page's stream: control messages in (JSON text), frames out (binary,
                           :func:`fovden.viewer.session.pack_frame`); ``?session=ID`` resumes
                           that session after a reconnect, ``?paused=1`` starts paused
``POST /api/gaze``         one external gaze sample ``{"x", "y"[, "normalized"][, "origin"]}``
``WS /ws/gaze``            a stream of the same JSON objects (an eye tracker's client)
``GET /api/info``          the sequence, the methods, the sessions (JSON)
``GET /api/sessions/ID/gaze.csv``  that session's gaze recording, ``pass,frame,x,y``
=========================  ======================================================================
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import logging
import socket
from pathlib import Path

from ..errors import FovdenError
from .session import Sessions, Shared, ViewerSession

STATIC = Path(__file__).with_name("static")
log = logging.getLogger("fovden.view")


def bind_socket(host: str, port: int) -> socket.socket:
    """A bound, listening TCP socket for ``host:port`` (0 = any free port), or a one-line FovdenError."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise FovdenError(f"--host {host}: cannot resolve it ({exc.strerror})") from None
    family, kind, proto, _, addr = infos[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise FovdenError(f"port {port} on {host} is in use (another `fovden view`?); "
                              "choose another with --port") from None
        if exc.errno == errno.EACCES:
            raise FovdenError(f"port {port} on {host}: permission denied; use a port above 1023") from None
        raise FovdenError(f"cannot listen on {host}:{port} ({exc.strerror})") from None
    sock.listen(128)   # pages that connect before uvicorn runs wait in the backlog
    return sock


class Stream:
    """One WebSocket connection showing a session: a receiver and a producer task."""

    #: Longest wait (s) for the page to acknowledge the previous frame before the next is sent.
    ACK_TIMEOUT_S = 5.0
    #: WebSocket close code telling a page that another connection took its session over.
    TAKEN_OVER = 4001

    def __init__(self, session: ViewerSession, ws, shared: Shared):
        self.s, self.ws, self.shared = session, ws, shared
        self.sent, self.acked = 0, 0
        self.ack_event = asyncio.Event()
        self.tasks: list[asyncio.Task] = []

    async def kick(self) -> None:
        """Stop this connection: another one took its session over."""
        for t in self.tasks:
            t.cancel()
        with contextlib.suppress(Exception):
            await self.ws.close(code=self.TAKEN_OVER, reason="session taken over by another connection")

    async def run(self) -> None:
        self.tasks = tasks = [asyncio.create_task(self._receive()), asyncio.create_task(self._produce())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()
            results = await asyncio.gather(*tasks, return_exceptions=True)
        for r in results:
            if isinstance(r, FovdenError):
                with contextlib.suppress(Exception):
                    await self.ws.send_text(json.dumps({"type": "error", "message": str(r)}))
            elif isinstance(r, Exception) and not _is_disconnect(r):
                log.error("fovden view: session %d stopped: %r", self.s.number, r)

    async def _receive(self) -> None:
        while True:
            text = await self.ws.receive_text()
            try:
                msg = json.loads(text)
            except json.JSONDecodeError:
                await self.ws.send_text(json.dumps({"type": "error", "message": "not JSON"}))
                continue
            if isinstance(msg, dict) and msg.get("type") == "ack":
                seq = msg.get("seq")
                if isinstance(seq, int):
                    self.acked = max(self.acked, seq)
                    self.ack_event.set()
                continue
            error = self.s.handle(msg)
            if error:
                await self.ws.send_text(json.dumps({"type": "error", "message": error}))

    async def _wait_ack(self) -> None:
        """Wait until the page acknowledged every frame before the one about to be sent (``sent``)."""
        async def acked():
            while self.acked < self.sent - 1:
                self.ack_event.clear()
                await self.ack_event.wait()
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(acked(), self.ACK_TIMEOUT_S)

    async def _send(self, payload: bytes) -> None:
        await self._wait_ack()
        await self.ws.send_bytes(payload)

    async def _produce(self) -> None:
        loop = asyncio.get_running_loop()
        run = lambda *a: loop.run_in_executor(self.shared.executor, *a)   # noqa: E731
        s = self.s
        if s.last is not None:    # a resumed session: show where it stands
            self.sent += 1
            await self._send(await run(s.encode, s.last, s.views, self.sent, True))
        while True:
            while not (s.playing or s.steps or s.rerender):
                s.wake.clear()
                await s.wake.wait()
            if s.rerender and not (s.playing or s.steps):
                s.rerender = False
                if s.last is not None:
                    self.sent += 1
                    await self._send(await run(s.encode, s.last, s.views, self.sent, True))
                continue
            s.rerender = False
            if s.steps:
                s.steps -= 1
            start = loop.time()
            out = await run(s.advance)
            self.sent += 1
            payload = await run(s.encode, out, s.views, self.sent, False)
            await self._send(payload)
            if s.playing:
                delay = start + s.period_s - loop.time()
                if delay > 0:
                    s.wake.clear()
                    with contextlib.suppress(asyncio.TimeoutError):   # a pause / step cuts the wait short
                        await asyncio.wait_for(s.wake.wait(), delay)


def _is_disconnect(exc: BaseException) -> bool:
    from starlette.websockets import WebSocketDisconnect

    return isinstance(exc, (WebSocketDisconnect, asyncio.CancelledError, ConnectionError)) or \
        type(exc).__name__ in ("ConnectionClosed", "ConnectionClosedOK", "ConnectionClosedError", "ClientDisconnected")


def build_app(shared: Shared, sessions: Sessions):
    """The Starlette application of the viewer."""
    from starlette.applications import Starlette
    from starlette.responses import FileResponse, JSONResponse, PlainTextResponse
    from starlette.routing import Mount, Route, WebSocketRoute
    from starlette.staticfiles import StaticFiles
    from starlette.websockets import WebSocketDisconnect

    from .gaze import parse_gaze_payload

    seq = shared.seq

    async def index(request):
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    async def info(request):
        return JSONResponse({
            "width": seq.width, "height": seq.height, "frames": len(seq), "fps": seq.info.fps,
            "methods": shared.methods, "oidn_unavailable": shared.oidn.unavailable, "oidn_cache": str(shared.oidn.folder),
            "sessions": [{"number": s.number, "attached": s.attached, "pass": s.pass_index, "next_frame": s.next_frame,
                          "frames_denoised": s.frames_denoised, "source": s.source}
                         for s in sessions.by_id.values()],
        })

    def external(payload) -> dict:
        xy, t = parse_gaze_payload(payload, seq.width, seq.height)
        shared.external.put(xy, t)
        return {"ok": True, "x": xy[0], "y": xy[1],
                "sessions": sum(1 for s in sessions.by_id.values() if s.attached and s.source in ("auto", "external"))}

    async def post_gaze(request):
        try:
            payload = await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError):
            return JSONResponse({"ok": False, "error": "body must be JSON like {\"x\": 960, \"y\": 540}"}, 400)
        try:
            return JSONResponse(external(payload))
        except ValueError as exc:
            return JSONResponse({"ok": False, "error": str(exc)}, 400)

    async def ws_gaze(ws):
        await ws.accept()
        try:
            while True:
                text = await ws.receive_text()
                try:
                    external(json.loads(text))
                except (ValueError, json.JSONDecodeError) as exc:
                    await ws.send_text(json.dumps({"ok": False, "error": str(exc)}))
        except WebSocketDisconnect:
            pass

    async def record(request):
        s = sessions.by_id.get(request.path_params["sid"])
        if s is None:
            return PlainTextResponse("no such session (it ended, or the server restarted)\n", 404)
        return PlainTextResponse(s.csv_text(), media_type="text/csv",
                                 headers={"Content-Disposition": f'attachment; filename="gaze-s{s.number}.csv"'})

    async def ws_view(ws):
        await ws.accept()
        wanted = ws.query_params.get("session")
        session, resumed = sessions.attach(wanted, paused=ws.query_params.get("paused") == "1")
        stream, old = Stream(session, ws, shared), session.stream
        session.stream = stream
        if old is not None:
            await old.kick()
        try:
            await ws.send_text(json.dumps(dict(session.describe(), resumed=resumed)))
            await stream.run()
        except Exception as exc:   # a page that went away during the hello
            if not _is_disconnect(exc):
                raise
        finally:
            if session.stream is stream:
                sessions.detach(session)

    routes = [
        Route("/", index),
        Route("/api/info", info),
        Route("/api/gaze", post_gaze, methods=["POST"]),
        Route("/api/sessions/{sid}/gaze.csv", record),
        WebSocketRoute("/ws", ws_view),
        WebSocketRoute("/ws/gaze", ws_gaze),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    return Starlette(routes=routes)


def serve(shared: Shared, sock: socket.socket, url: str, log_fn=print) -> None:
    """Serve until Ctrl-C (SIGINT) or SIGTERM; then close every session and the shared state."""
    import uvicorn

    sessions = Sessions(shared)
    app = build_app(shared, sessions)
    config = uvicorn.Config(app, log_level="warning", access_log=False, timeout_graceful_shutdown=3,
                            ws_ping_interval=20.0, ws_ping_timeout=20.0)
    server = uvicorn.Server(config)
    log_fn(f"fovden view: {url}  ({len(shared.seq)} frames {shared.seq.width}x{shared.seq.height}; Ctrl-C to stop)",
           flush=True)
    try:
        server.run(sockets=[sock])   # uvicorn handles SIGINT / SIGTERM: a graceful shutdown
    except KeyboardInterrupt:        # ... after which it re-raises the signal it caught
        pass
    finally:
        sessions.close()
        shared.close()
        sock.close()
    total = sum(s.frames_denoised for s in sessions.by_id.values())
    log_fn(f"fovden view: stopped ({sessions.count} session(s), {total} frames denoised)", flush=True)


__all__ = ["bind_socket", "build_app", "serve", "Stream"]
