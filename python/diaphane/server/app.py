"""``diaphane serve``: an asyncio web server and a render thread that never
block each other.

The event loop (aiohttp) serves the packaged viewer and a WebSocket at ``/ws``;
control messages update one shared view state (changes coalesce: the latest
camera wins) and wake the render thread.  The render thread renders the latest
state — at reduced resolution as JPEG while the view moves, then at full
resolution, losslessly, once it has been still for ``idle`` seconds
(progressive refinement) — and hands the frame to every client's queue.  A
queue holds at most two frames: a slow client drops frames, never stalls the
renderer or the other clients.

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

from .._optional import require
from ..camera import Camera
from ..errors import DiaphaneError, SceneError
from ..render import method_names
from ..transfer import TransferFunction
from . import protocol
from .engine import Rendered, ViewState, validate_state

WEB = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "web")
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
    def __init__(self, engine, state: ViewState, info: dict, *, host: str = "127.0.0.1", port: int = 8765,
                 token: str | None = None, idle: float = 0.15) -> None:
        self.engine = engine
        self.state = state
        self.info = info
        self.host, self.port = host, port
        self.token = token
        self.idle = idle
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.version = 0
        self.last_change = 0.0
        self.clients: set[Client] = set()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.stop = threading.Event()
        self.frame_id = 0
        self.stats = {"frames": 0, "stalls": 0}
        self._static = {n: os.path.join(WEB, n) for n in os.listdir(WEB) if os.path.splitext(n)[1] in CONTENT_TYPES}

    # -- control -------------------------------------------------------------------
    def apply(self, msg: dict) -> None:
        """Apply one validated control message to the state (raises on a bad value)."""
        with self.lock:
            st = self.state
            kind = msg["type"]
            seq = msg.get("seq", st.seq)
            interacting = False
            if kind == "camera":
                proj = msg.get("projection", st.camera.projection)
                kw = dict(position=tuple(msg["position"]), focal_point=tuple(msg["focal_point"]),
                          view_up=tuple(msg["view_up"]), projection=proj)
                if proj == "orthographic":
                    kw["view_height"] = msg.get("view_height", st.camera.view_height or 1.0)
                else:
                    kw["fov"] = msg.get("fov", st.camera.fov)
                new = replace(st, camera=Camera(**kw), seq=seq)
                interacting = msg.get("interacting", True)
            elif kind == "tf":
                new = replace(st, colormap=msg["colormap"], opacities=msg["opacities"], domain=tuple(msg["domain"]),
                              seq=seq)
                interacting = True
            elif kind == "settings":
                fields = {k: v for k, v in msg.items() if k not in ("type", "seq")}
                if "size" in fields:
                    fields["size"] = tuple(int(v) for v in fields["size"])
                if "background" in fields:
                    fields["background"] = tuple(fields["background"])
                new = replace(st, seq=seq, **fields)
            elif kind == "time":
                new = replace(st, time=msg["step"], seq=seq)
            elif kind == "play":
                new = replace(st, playing=msg["playing"], fps=msg.get("fps", st.fps), seq=seq)
            else:
                return
            validate_state(new, self.engine.n_steps)
            self.state = new
            self.version += 1
            if interacting:
                self.last_change = time.monotonic()
        self.wake.set()

    # -- rendering -----------------------------------------------------------------
    def render_loop(self) -> None:
        done_version, refined = -1, True
        last_advance = time.monotonic()
        while not self.stop.is_set():
            self.wake.wait(0.05)
            self.wake.clear()
            with self.lock:
                st, version = self.state, self.version
                moving = time.monotonic() - self.last_change < self.idle
            now = time.monotonic()
            if st.playing and self.engine.n_steps > 1 and now - last_advance >= 1.0 / st.fps:
                nxt = (st.time + 1) % self.engine.n_steps
                if self.engine.ready(nxt):
                    with self.lock:
                        self.state = replace(self.state, time=nxt)
                        self.version += 1
                        st, version = self.state, self.version
                    last_advance = now
                else:
                    self.stats["stalls"] += 1
                    self._status(f"playback waits for time step {nxt} (cannot keep up at {st.fps:g} frames/s)")
                    last_advance = now
            if version == done_version and (refined or moving or not st.refine):
                continue
            interactive = moving and st.refine
            w, h = st.size
            if interactive:
                s = st.interaction_scale
                w, h = max(16, int(round(w * s))), max(16, int(round(h * s)))
            codec = st.codec if st.codec != "auto" else ("jpeg" if interactive else "png")
            try:
                out = self.engine.render(st, w, h, codec)
            except DiaphaneError as exc:
                self._status(f"render failed: {exc}", error=True)
                done_version, refined = version, True
                continue
            self.frame_id += 1
            self.stats["frames"] += 1
            done_version, refined = version, not interactive
            self._publish(out, st, interactive)

    def _publish(self, out: Rendered, st: ViewState, interactive: bool) -> None:
        frame = [protocol.pack_frame(codec=p.codec, frame=self.frame_id, seq=st.seq, full=out.size, rect=p.rect,
                                     pieces=len(out.pieces), piece=i, level=0 if interactive else 1,
                                     render_ms=out.render_ms, composite_ms=out.composite_ms,
                                     encode_ms=out.encode_ms, time_step=out.time_step, payload=p.data)
                 for i, p in enumerate(out.pieces)]
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._broadcast, frame)

    def _broadcast(self, frame: list[bytes]) -> None:
        for c in list(self.clients):
            c.offer(frame)

    def _status(self, message: str, error: bool = False) -> None:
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
        web = require("aiohttp.web")
        name = request.match_info.get("name") or "index.html"
        path = self._static.get(name)
        if path is None:
            raise web.HTTPNotFound(text="not found")
        with open(path, "rb") as fh:
            body = fh.read()
        return web.Response(body=body, content_type=CONTENT_TYPES[os.path.splitext(name)[1]],
                            headers={"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"})

    async def handle_info(self, request):
        web = require("aiohttp.web")
        if not self._authorised(request):
            raise web.HTTPForbidden(text="a valid token is required")
        return web.json_response(self.hello())

    def hello(self) -> dict:
        with self.lock:
            st = self.state.to_dict()
        return dict(self.info, type="info", state=st, methods=method_names(), n_steps=self.engine.n_steps)

    async def handle_ws(self, request):
        web = require("aiohttp.web")
        WSMsgType = web.WSMsgType
        if not self._authorised(request):
            raise web.HTTPForbidden(text="a valid token is required")
        ws = web.WebSocketResponse(max_msg_size=protocol.MAX_MESSAGE * 2, heartbeat=20)
        await ws.prepare(request)
        client = Client(ws)
        self.clients.add(client)
        sender = asyncio.ensure_future(self._sender(client))
        try:
            await ws.send_str(json.dumps(self.hello()))
            self.wake.set()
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
        web = require("aiohttp.web")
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
        web = require("aiohttp.web")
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
            self.wake.set()
            thread.join(timeout=5)
            await runner.cleanup()


async def _send_text(client: Client, text: str) -> None:
    try:
        await client.ws.send_str(text)
    except (ConnectionError, RuntimeError):
        pass


def initial_state(volume_like, size=(512, 512)) -> ViewState:
    lo, hi = volume_like.value_range
    if not hi > lo:
        hi = lo + 1.0
    cam = Camera.fit(volume_like, aspect=size[0] / size[1])
    op = [[lo, 0.0], [lo + 0.1 * (hi - lo), 0.0], [hi, 0.15]]
    return ViewState(camera=cam, colormap="viridis", opacities=op, domain=(lo, hi), size=tuple(size))


def apply_render_args(state: ViewState, args) -> None:
    """The command line's render options as the initial view state."""
    if getattr(args, "preset", None):
        state.colormap = args.preset
    if getattr(args, "method", None):
        from ..render import method_info
        state.method = method_info(args.method)["name"]
    if getattr(args, "shading", None):
        state.shading = True
    if getattr(args, "step", None):
        state.step = float(args.step)
    if hasattr(args, "early_termination"):
        state.early_termination = args.early_termination


def volume_info(volume_like, histogram=None) -> dict:
    from ..colormaps import COLORMAPS
    lo, hi = volume_like.value_range
    d = {"dims": list(volume_like.dims), "spacing": list(volume_like.spacing), "origin": list(volume_like.origin),
         "bounds": [list(b) for b in volume_like.bounds], "value_range": [lo, hi],
         "colormaps": {k: [list(p) for p in v] for k, v in COLORMAPS.items()},
         "name": getattr(volume_like, "name", None) or "volume"}
    if histogram is not None:
        d["histogram"] = [int(x) for x in histogram]
    return d


def make_token() -> str:
    return secrets.token_urlsafe(18)


__all__ = ["Server", "initial_state", "volume_info", "make_token", "TransferFunction"]
