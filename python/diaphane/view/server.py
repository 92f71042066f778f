"""``diaphane serve``: an asyncio web server and a render thread that never
block each other.

The event loop (aiohttp) serves the packaged viewer and a WebSocket at ``/ws``;
control messages update one shared view state (changes coalesce: the latest
camera wins).  The render thread runs the driver — of any mode: one process,
or every rank of an MPI run — on the scenes the state asks for
(:class:`~.frames.ViewerSource`: coarse while moving, refined when still, time
steps at the playback rate), and hands each frame's pieces to every client's
queue.  A queue holds at most two frames: a slow client drops frames, never
stalls the renderer or the other clients.

Security: binds 127.0.0.1 unless told otherwise; a random token, given in the
printed URL as ``?token=...``, is required for the WebSocket and the data
endpoint (unless disabled); only the packaged static files are served, by name.
"""

from __future__ import annotations

import asyncio
import json
import os
import secrets
import threading
import time
from dataclasses import replace

from ..drivers.base import Frame
from ..errors import DiaphaneError, SceneError
from ..model.methods import method_names
from . import protocol
from .frames import ViewerSource, encode_piece
from .state import ViewState, domain_info, initial_state

WEB = os.path.join(os.path.dirname(os.path.abspath(__file__)), "web")
CONTENT_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css", ".svg": "image/svg+xml",
                 ".png": "image/png", ".ico": "image/x-icon"}
FRAMES_PER_CLIENT = 2


class Client:
    def __init__(self, ws) -> None:
        self.ws = ws
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=FRAMES_PER_CLIENT)
        self.dropped = 0
        self.sent = 0

    def offer(self, frame: list[bytes]) -> None:
        """Queue a frame; when the queue is full the oldest frame goes."""
        if self.queue.full():
            try:
                self.queue.get_nowait()
                self.dropped += 1
            except asyncio.QueueEmpty:
                pass
        self.queue.put_nowait(frame)


class Server:
    """The viewer's web server around a driver (any mode) of the display rank.

    ``driver`` renders; ``state`` is the first :class:`~.state.ViewState`;
    ``info`` is what a connecting viewer is told of the data
    (:func:`~.state.domain_info`).
    """

    def __init__(self, driver, state: ViewState, info: dict, *, host: str = "127.0.0.1", port: int = 8765,
                 token: str | None = None, idle: float = 0.15) -> None:
        self.driver = driver
        self.n_steps = driver.n_steps
        self.state = state
        self.info = info
        self.host, self.port = host, port
        self.token = token
        self.idle = idle
        self.lock = threading.Lock()
        self.version = 0
        self.last_change = 0.0
        self.clients: set[Client] = set()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.stop = threading.Event()
        self.stats = {"frames": 0, "stalls": 0}
        self._static = {n: os.path.join(WEB, n) for n in os.listdir(WEB) if os.path.splitext(n)[1] in CONTENT_TYPES}

    # -- control -------------------------------------------------------------------
    def apply(self, msg: dict) -> None:
        """Apply one validated control message to the state (raises on a bad value)."""
        with self.lock:
            new, interacting = self.state.apply(msg, self.n_steps)
            if new is self.state:
                return
            self.state = new
            self.version += 1
            if interacting:
                self.last_change = time.monotonic()

    def advance(self, t: int) -> None:
        """Playback moves to time step ``t``."""
        with self.lock:
            self.state = replace(self.state, scene=self.state.scene.replace(time_step=t))
            self.version += 1

    def set_playing(self, playing: bool) -> None:
        with self.lock:
            self.state = replace(self.state, playing=playing)
            self.version += 1

    def ready(self, t: int) -> bool:
        """Whether the driver can render step ``t`` without waiting for its data."""
        ready = getattr(self.driver, "ready", None)
        return True if ready is None else ready(t)

    # -- rendering -----------------------------------------------------------------
    def render_loop(self) -> None:
        """The render thread: the driver renders what the viewer's state asks for
        until the server stops (a render that fails is reported, and the next
        change renders again)."""
        source = ViewerSource(self, self.idle)
        while not self.stop.is_set():
            try:
                self.driver.follow(source, self._publish, encode=encode_piece)
                return
            except DiaphaneError as exc:
                self.status(f"render failed: {exc}", error=True)

    def _publish(self, fr: Frame) -> None:
        tag = fr.tag
        st = fr.stage_seconds
        pieces = fr.pieces or []
        frame = [protocol.pack_frame(codec=tag.codec, frame=fr.id, seq=tag.seq, full=fr.scene.size, rect=p.rect,
                                     pieces=len(pieces), piece=i, level=tag.level, data_level=fr.scene.level,
                                     render_ms=st.get("render", 0.0) * 1e3, composite_ms=st.get("composite", 0.0) * 1e3,
                                     encode_ms=st.get("encode", 0.0) * 1e3, time_step=fr.scene.time_step,
                                     payload=p.data)
                 for i, p in enumerate(pieces)]
        self.stats["frames"] += 1
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._broadcast, frame)

    def _broadcast(self, frame: list[bytes]) -> None:
        for c in list(self.clients):
            c.offer(frame)

    def status(self, message: str, error: bool = False) -> None:
        text = json.dumps({"type": "error" if error else "status", "message": message})
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._broadcast_text, text)

    def _broadcast_text(self, text: str) -> None:
        for c in list(self.clients):
            asyncio.ensure_future(_send_text(c, text))

    # -- web -------------------------------------------------------------------------
    def _authorised(self, request) -> bool:
        return self.token is None or secrets.compare_digest(request.query.get("token", ""), self.token)

    async def handle_static(self, request):
        from aiohttp import web
        name = request.match_info.get("name") or "index.html"
        path = self._static.get(name)
        if path is None:
            raise web.HTTPNotFound(text="not found")
        with open(path, "rb") as fh:
            body = fh.read()
        return web.Response(body=body, content_type=CONTENT_TYPES[os.path.splitext(name)[1]],
                            headers={"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"})

    async def handle_info(self, request):
        from aiohttp import web
        if not self._authorised(request):
            raise web.HTTPForbidden(text="a valid token is required")
        return web.json_response(self.hello())

    def hello(self) -> dict:
        with self.lock:
            st = self.state.to_dict()
        return dict(self.info, type="info", state=st, methods=method_names(), n_steps=self.n_steps)

    async def handle_ws(self, request):
        from aiohttp import WSMsgType, web
        if not self._authorised(request):
            raise web.HTTPForbidden(text="a valid token is required")
        ws = web.WebSocketResponse(max_msg_size=protocol.MAX_MESSAGE * 2, heartbeat=20)
        await ws.prepare(request)
        client = Client(ws)
        self.clients.add(client)
        sender = asyncio.ensure_future(self._sender(client))
        try:
            await ws.send_str(json.dumps(self.hello()))
            with self.lock:
                self.version += 1  # a new client gets a frame
            async for m in ws:
                if m.type == WSMsgType.TEXT:
                    await self._on_text(ws, m.data)
                elif m.type == WSMsgType.BINARY:
                    await ws.send_str(json.dumps({"type": "error", "message": "binary messages are not accepted"}))
                elif m.type == WSMsgType.ERROR:
                    break
        finally:
            self.clients.discard(client)
            sender.cancel()
        return ws

    async def _on_text(self, ws, data: str) -> None:
        try:
            msg = protocol.parse(data)
            if msg["type"] == "ping":
                await ws.send_str(json.dumps({"type": "pong", "seq": msg.get("seq"), "t": msg.get("t"),
                                              "server_time": time.time(), "stats": self.stats}))
                return
            self.apply(msg)
        except (protocol.ProtocolError, SceneError, DiaphaneError) as exc:
            await ws.send_str(json.dumps({"type": "error", "message": str(exc)}))

    async def _sender(self, client: Client) -> None:
        try:
            while True:
                frame = await client.queue.get()
                for piece in frame:
                    await client.ws.send_bytes(piece)
                client.sent += 1
        except (asyncio.CancelledError, ConnectionError, RuntimeError):
            return

    def make_app(self):
        from aiohttp import web
        app = web.Application(client_max_size=protocol.MAX_MESSAGE)
        app.router.add_get("/ws", self.handle_ws)
        app.router.add_get("/api/info", self.handle_info)
        app.router.add_get("/", self.handle_static)
        app.router.add_get("/{name}", self.handle_static)
        return app

    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        q = f"?token={self.token}" if self.token else ""
        return f"http://{host}:{self.port}/{q}"

    async def run(self, ready: threading.Event | None = None, announce=print) -> None:
        from aiohttp import web
        self.loop = asyncio.get_running_loop()
        runner = web.AppRunner(self.make_app(), access_log=None)
        await runner.setup()
        site = web.TCPSite(runner, self.host, self.port)
        await site.start()
        if self.port == 0:
            self.port = site._server.sockets[0].getsockname()[1]  # type: ignore[union-attr]
        thread = threading.Thread(target=self.render_loop, name="render", daemon=True)
        thread.start()
        announce(f"diaphane viewer: {self.url()}")
        if ready is not None:
            ready.set()
        try:
            while not self.stop.is_set():
                await asyncio.sleep(0.2)
        finally:
            self.stop.set()
            thread.join(timeout=10)
            await runner.cleanup()


async def _send_text(client: Client, text: str) -> None:
    try:
        await client.ws.send_str(text)
    except (ConnectionError, RuntimeError):
        pass


def make_token() -> str:
    return secrets.token_urlsafe(18)


__all__ = ["Server", "initial_state", "domain_info", "make_token"]
