"""The viewers' side of a web server: the packaged page, one WebSocket per
viewer, and what goes to each viewer.  The job's own server
(:mod:`.server`, no relay) and the relay (:mod:`.relay`) both serve viewers
through a :class:`Hub`; they differ only in the *backend* behind it (what a
viewer is told on connecting, where its control messages go).

Each viewer has its own queue of whole frames (all the pieces of one frame
id): when the queue is full the oldest frame is dropped, so a slow viewer
sees fewer frames and never slows the renderer or the other viewers.  Each
viewer's sends are timed (:class:`LinkMeter`: the throughput of its link while
busy, which adaptive quality reads) and may be throttled by a token bucket
(``link_mbps``, for tests of slow links).

Security: a random token (in the printed URL as ``?token=...``) is required
for the WebSocket and the data endpoint; only the packaged static files are
served, by name; control messages are validated (:mod:`.protocol`).
"""

from __future__ import annotations

import asyncio
import json
import os
import secrets
import time
from typing import Protocol

from .._optional import require
from ..errors import DiaphaneError, SceneError
from . import protocol

WEB = os.path.join(os.path.dirname(os.path.abspath(__file__)), "web")
CONTENT_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css", ".svg": "image/svg+xml",
                 ".png": "image/png", ".ico": "image/x-icon"}
#: a viewer whose current send has not finished after this long is stalled (not counted by adaptation)
STALLED_AFTER = 1.0


class Backend(Protocol):
    """What a hub asks of whoever it serves viewers for."""

    def hello(self) -> dict: ...                       # the first message a viewer gets

    # a validated control message (raises on a bad value), from ``viewer`` (replies that
    # are for it alone, a snapshot or an exported file, go to it)
    def control(self, msg: dict, viewer: "Viewer") -> None: ...

    def viewer_joined(self, viewer: "Viewer") -> None: ...

    stats: dict


class TokenBucket:
    """Throttles one stream to ``rate`` bytes per second (a burst of ``burst`` bytes).

    A send larger than the tokens left goes into debt and waits for it to be
    paid, so each send takes about its own bytes / rate.
    """

    def __init__(self, rate: float, burst: float | None = None) -> None:
        if not rate > 0:
            raise SceneError(f"link rate must be positive, got {rate}")
        self.rate = float(rate)
        # a small burst (about one packet): a frame larger than the burst takes its
        # bytes / rate, so the link meter measures the rate on moving frames of a few
        # kilobytes too (with a burst above their size it would see them pass unthrottled
        # and adaptive quality would trust a link many times faster than it is)
        self.burst = float(burst if burst is not None else max(1500.0, self.rate * 0.002))
        self.tokens = self.burst
        self.t = time.monotonic()

    async def take(self, n: int) -> None:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        self.tokens -= n
        if self.tokens < 0:
            await asyncio.sleep(-self.tokens / self.rate)


class LinkMeter:
    """Throughput of one viewer's link while it is sending.

    Each whole frame's send is timed (bytes, seconds).  The plain estimate is
    the ratio of moving averages of the two.  It is biased high on small
    frames: the first bytes of every send leave at once (a socket's buffer, a
    token bucket's burst), so a 9 KB frame over a 4 Mbit/s link may look 20 %
    faster than the link, and a choice sized on that rate for a larger frame
    overshoots.  When the recent frames differ enough in size (a still
    refinement among moving frames), the seconds are fitted against the bytes
    (least squares over the last :attr:`WINDOW` sends) and the slope gives the
    marginal rate, which stays known after the large frames have left the
    window; :attr:`rate` is the lower of the two.
    """

    WINDOW = 32
    #: the fit needs the largest recent frame at least this many times the smallest
    SPREAD = 2.0

    def __init__(self, weight: float = 0.3) -> None:
        self.w = weight
        self.bytes = 0.0
        self.seconds = 0.0
        self.sending_since: float | None = None
        self.frames = 0
        self.recent: list[tuple[float, float]] = []
        self.marginal: float | None = None

    def start(self) -> None:
        self.sending_since = time.monotonic()

    def done(self, nbytes: int) -> None:
        secs = max(time.monotonic() - (self.sending_since or time.monotonic()), 1e-6)
        self.sending_since = None
        self.record(nbytes, secs)

    def record(self, nbytes: int, secs: float) -> None:
        """One whole frame of ``nbytes`` took ``secs`` to send."""
        if self.frames == 0:
            self.bytes, self.seconds = float(nbytes), secs
        else:
            self.bytes = (1 - self.w) * self.bytes + self.w * nbytes
            self.seconds = (1 - self.w) * self.seconds + self.w * secs
        self.frames += 1
        self.recent.append((float(nbytes), float(secs)))
        del self.recent[:-self.WINDOW]
        bs = [b for b, _ in self.recent]
        if min(bs) > 0 and max(bs) >= self.SPREAD * min(bs):
            mb = sum(bs) / len(bs)
            mt = sum(t for _, t in self.recent) / len(bs)
            sbb = sum((b - mb) ** 2 for b in bs)
            sbt = sum((b - mb) * (t - mt) for b, t in self.recent)
            if sbt > 0:
                self.marginal = sbb / sbt

    @property
    def rate(self) -> float | None:
        """Bytes per second while busy (None before the first frame)."""
        if not self.frames:
            return None
        ratio = self.bytes / self.seconds
        return min(ratio, self.marginal) if self.marginal is not None else ratio

    @property
    def stalled(self) -> bool:
        return self.sending_since is not None and time.monotonic() - self.sending_since > STALLED_AFTER


class Viewer:
    """One connected viewer: its WebSocket, its queue of whole frames, its link."""

    def __init__(self, ws, depth: int, bucket: TokenBucket | None = None) -> None:
        self.ws = ws
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=depth)
        self.bucket = bucket
        self.meter = LinkMeter()
        self.dropped = 0
        self.sent = 0

    def offer(self, frame: list[bytes]) -> None:
        """Queue a whole frame; when the queue is full the oldest frame goes."""
        if self.queue.full():
            try:
                self.queue.get_nowait()
                self.dropped += 1
            except asyncio.QueueEmpty:
                pass
        self.queue.put_nowait(frame)

    async def send_frames(self) -> None:
        try:
            while True:
                frame = await self.queue.get()
                self.meter.start()
                total = 0
                for piece in frame:
                    if self.bucket is not None:
                        await self.bucket.take(len(piece))
                    await self.ws.send_bytes(piece)
                    total += len(piece)
                self.meter.done(total)
                self.sent += 1
        except (asyncio.CancelledError, ConnectionError, RuntimeError):
            return


def browser_frame(frame: list[bytes]) -> list[bytes]:
    """The pieces of a frame as a browser draws them: a piece whose codec a browser
    cannot decode (lz4, zstd, the two-phase ones) loses its second phase."""
    from ..transport.codecs import CODECS, for_browser
    out = []
    for piece in frame:
        h = protocol.unpack_frame(piece)
        c = CODECS[h["codec"]]
        if c.browser:
            out.append(piece)
            continue
        name, data = for_browser(c.name, h["payload"], h["w"], h["h"])
        out.append(protocol.repack_frame(piece, name, data))
    return out


class Hub:
    """Serves the viewer page and the viewers' WebSockets for ``backend``.

    ``depth``: whole frames queued per viewer; ``link_mbps``: throttle each
    viewer's stream to that many Mbit/s (a token bucket per viewer).
    """

    def __init__(self, backend: Backend, *, token: str | None, depth: int = 2,
                 link_mbps: float | None = None) -> None:
        self.backend = backend
        self.token = token
        self.depth = depth
        self.link_bytes = None if link_mbps is None else float(link_mbps) * 1e6 / 8
        self.viewers: set[Viewer] = set()
        self.loop: asyncio.AbstractEventLoop | None = None
        self._static = {n: os.path.join(WEB, n) for n in os.listdir(WEB) if os.path.splitext(n)[1] in CONTENT_TYPES}

    # -- what goes out (call these on the event loop, or through the *_threadsafe forms) --
    def offer(self, frame: list[bytes]) -> None:
        for v in list(self.viewers):
            v.offer(frame)

    def text(self, text: str) -> None:
        for v in list(self.viewers):
            asyncio.ensure_future(_send_text(v.ws, text))

    def offer_threadsafe(self, frame: list[bytes]) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self.offer, frame)

    def text_threadsafe(self, text: str) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self.text, text)

    def link(self) -> dict:
        """The links of the viewers that are not stalled: the slowest one's bytes per
        second (None when nobody has received a frame yet)."""
        live = [v.meter.rate for v in list(self.viewers) if not v.meter.stalled and v.meter.rate is not None]
        return {"bytes_per_s": min(live) if live else None, "viewers": len(self.viewers), "live": len(live),
                "dropped": sum(v.dropped for v in list(self.viewers))}

    # -- web ----------------------------------------------------------------------------------
    def authorised(self, request) -> bool:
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
        if not self.authorised(request):
            raise web.HTTPForbidden(text="a valid token is required")
        return web.json_response(self.backend.hello())

    async def handle_ws(self, request):
        web = require("aiohttp.web")
        if not self.authorised(request):
            raise web.HTTPForbidden(text="a valid token is required")
        ws = web.WebSocketResponse(max_msg_size=protocol.MAX_MESSAGE * 2, heartbeat=20)
        await ws.prepare(request)
        bucket = TokenBucket(self.link_bytes) if self.link_bytes else None
        viewer = Viewer(ws, self.depth, bucket)
        self.viewers.add(viewer)
        sender = asyncio.ensure_future(viewer.send_frames())
        try:
            await ws.send_str(json.dumps(self.backend.hello()))
            self.backend.viewer_joined(viewer)
            async for m in ws:
                if m.type == web.WSMsgType.TEXT:
                    await self._on_text(viewer, m.data)
                elif m.type == web.WSMsgType.BINARY:
                    await ws.send_str(json.dumps({"type": "error", "message": "binary messages are not accepted"}))
                elif m.type == web.WSMsgType.ERROR:
                    break
        finally:
            self.viewers.discard(viewer)
            sender.cancel()
        return ws

    async def _on_text(self, viewer: Viewer, data: str) -> None:
        ws = viewer.ws
        try:
            msg = protocol.parse(data)
            if msg["type"] == "ping":
                await ws.send_str(json.dumps({"type": "pong", "seq": msg.get("seq"), "t": msg.get("t"),
                                              "server_time": time.time(), "stats": self.backend.stats}))
                return
            self.backend.control(msg, viewer)
        except (protocol.ProtocolError, SceneError, DiaphaneError) as exc:
            await ws.send_str(json.dumps({"type": "error", "message": str(exc)}))

    def add_routes(self, app) -> None:
        app.router.add_get("/ws", self.handle_ws)
        app.router.add_get("/api/info", self.handle_info)
        app.router.add_get("/", self.handle_static)
        app.router.add_get("/{name}", self.handle_static)


async def _send_text(ws, text: str) -> None:
    try:
        await ws.send_str(text)
    except (ConnectionError, RuntimeError):
        pass


def viewer_url(host: str, port: int, token: str | None) -> str:
    host = "127.0.0.1" if host in ("0.0.0.0", "") else host
    q = f"?token={token}" if token else ""
    return f"http://{host}:{port}/{q}"


def make_token() -> str:
    return secrets.token_urlsafe(18)


async def start_site(app, host: str, port: int):
    """Start ``app`` on ``host:port``; returns (runner, the port bound)."""
    web = require("aiohttp.web")
    runner = web.AppRunner(app, access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    await site.start()
    if port == 0:
        port = site._server.sockets[0].getsockname()[1]  # type: ignore[union-attr]
    return runner, port


__all__ = ["Backend", "Hub", "LinkMeter", "TokenBucket", "Viewer", "browser_frame", "make_token", "start_site",
           "viewer_url"]
