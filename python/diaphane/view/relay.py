"""``diaphane relay``: a display daemon that viewers and a rendering job both
connect to, meant for a login or gateway node the user can reach (compute
nodes of a cluster cannot accept connections from a laptop).

Viewers attach as they would to ``diaphane serve`` (the same page, the same
token-protected WebSocket: :class:`~.hub.Hub`).  A job started elsewhere
(``diaphane serve VOL --relay HOST:PORT``, one process or every rank of an MPI
run) connects *out* to ``/job`` and proves it holds the job secret; the relay
proves it too (HMAC-SHA256 over fresh nonces both ways: the secret never
travels).  Then:

* the job's frames arrive as pieces (each rank's compressed piece, see
  :mod:`diaphane.drivers`); the relay forwards only whole frames — all the
  pieces of one frame id or none — to every viewer's queue, which holds only
  the newest whole frame (stale frames are dropped per viewer, so a slow
  viewer never slows the job or the other viewers); a piece a browser cannot
  draw (lz4, zstd, a two-phase codec) loses its second phase here, once;
* viewers' control messages are validated and forwarded with their sequence
  numbers; the relay keeps the latest control state (the latest message of
  each kind; settings merged) and replays it to a job that attaches or
  re-attaches, so a restarted job shows what the viewers had chosen;
* the relay survives a job that ends or crashes: the viewers are told "job
  disconnected", keep their page, and see frames again when a job re-attaches;
* every half second the job is told the viewers' link throughput (the slowest
  viewer that is not stalled), which ``--target-fps`` adapts to;
* ``--link-mbps M`` throttles each viewer's stream with a token bucket (slow
  links in tests and benchmarks).

Loopback by default; the viewer token and the job secret are both required.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import os
import secrets
import stat
from collections import OrderedDict

from .._optional import require
from ..errors import SceneError
from ..transport.codecs import CODECS
from . import protocol
from .hub import Hub, browser_frame, make_token, start_site, viewer_url

SECRET_ENV = "DIAPHANE_RELAY_SECRET"
JOB_PROTOCOL = 1
#: the largest message a job may send (a frame piece: a 4096² raw RGB strip and its header)
JOB_MESSAGE_BYTES = 64 << 20
LINK_REPORT_SECONDS = 0.5
HANDSHAKE_SECONDS = 10.0


# -- the job secret -------------------------------------------------------------------

def read_secret(path: str | None, create: bool = False) -> str:
    """The job secret: from ``path`` (created with mode 0600 when missing and
    ``create``; refused when other users may read it) or, without a path, from
    the ``DIAPHANE_RELAY_SECRET`` environment variable."""
    if path is None:
        env = os.environ.get(SECRET_ENV, "").strip()
        if not env:
            raise SceneError(f"a job secret is needed: --secret-file FILE or the {SECRET_ENV} environment variable")
        return env
    if not os.path.exists(path):
        if not create:
            raise SceneError(f"{path}: no such secret file (diaphane relay --secret-file {path} creates it)")
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(secrets.token_urlsafe(32) + "\n")
    mode = stat.S_IMODE(os.stat(path).st_mode)
    if mode & 0o077:
        raise SceneError(f"{path}: other users may read this secret file (mode {mode:04o}); chmod 600 {path}")
    with open(path) as fh:
        text = fh.read().strip()
    if not text:
        raise SceneError(f"{path}: the secret file is empty")
    return text


def proof(secret: str, role: str, nonce: str) -> str:
    """What ``role`` (``job`` or ``relay``) answers to the other side's ``nonce``."""
    return hmac.new(secret.encode(), f"diaphane-{role}:{nonce}".encode(), hashlib.sha256).hexdigest()


def _job_message(raw: str) -> dict:
    """A text message from the job, checked for shape (the job is authenticated, but
    what it sends still reaches every viewer)."""
    try:
        msg = json.loads(raw)
    except ValueError:
        raise protocol.ProtocolError("job message is not JSON") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise protocol.ProtocolError("job message must be an object with a type")
    kind = msg["type"]
    if kind in ("status", "error"):
        if not isinstance(msg.get("message"), str) or len(msg["message"]) > 2000:
            raise protocol.ProtocolError(f"job {kind} message needs a message of at most 2000 characters")
    elif kind in ("attach", "state"):
        body = msg.get("info" if kind == "attach" else "state")
        if not isinstance(body, dict):
            raise protocol.ProtocolError(f"job {kind} message needs an object")
    else:
        raise protocol.ProtocolError(f"unknown job message type {kind!r}")
    return msg


class Controls:
    """The latest control state: the newest message of each kind (``settings``
    merged field by field), in the order they last changed."""

    def __init__(self) -> None:
        self.latest: OrderedDict[str, dict] = OrderedDict()

    def record(self, msg: dict) -> None:
        kind = msg["type"]
        if kind == "settings" and kind in self.latest:
            msg = dict(self.latest[kind], **msg)
        self.latest[kind] = msg
        self.latest.move_to_end(kind)

    def replay(self) -> list[dict]:
        return list(self.latest.values())


class Relay:
    """The display daemon (one process): viewers through a :class:`Hub`, one job at ``/job``."""

    def __init__(self, secret: str, *, host: str = "127.0.0.1", port: int = 8800, token: str | None = None,
                 link_mbps: float | None = None) -> None:
        self.secret = secret
        self.host, self.port = host, port
        self.token = token or make_token()
        self.hub = Hub(self, token=self.token, depth=1, link_mbps=link_mbps)
        self.controls = Controls()
        self.job = None            # the attached job's WebSocket
        self.job_info: dict | None = None
        self.job_state: dict | None = None
        self.latest: list[bytes] | None = None   # the newest whole frame (for a viewer that joins)
        self.building: tuple[int, dict] | None = None
        self.counts = {"frames": 0, "incomplete": 0, "bad_pieces": 0, "jobs": 0, "refused": 0}
        self.log = lambda m: None

    # -- what the hub asks -----------------------------------------------------------
    @property
    def stats(self) -> dict:
        """What a viewer's ping is answered with: the relay's counts and the viewers' links."""
        return dict(self.counts, link=self.hub.link())

    def hello(self) -> dict:
        if self.job_info is None:
            return {"type": "waiting", "message": "no job attached yet: start one with diaphane serve ... --relay"}
        info = dict(self.job_info, type="info", job=self.job is not None)
        if self.job_state is not None:
            info["state"] = self.job_state
        return info

    def control(self, msg: dict, viewer=None) -> None:
        if msg["type"] in ("export", "snapshot"):  # replies for one viewer: not routed back through a relay yet
            raise SceneError(f"{msg['type']}: saving files is not available through a relay yet")
        self.controls.record(msg)
        if self.job is not None:
            asyncio.ensure_future(_send(self.job, json.dumps(msg)))

    def viewer_joined(self, viewer) -> None:
        if self.latest is not None and self.job is not None:
            viewer.offer(self.latest)

    # -- the job ----------------------------------------------------------------------------
    async def handle_job(self, request):
        web = require("aiohttp.web")
        ws = web.WebSocketResponse(max_msg_size=JOB_MESSAGE_BYTES, heartbeat=10)
        await ws.prepare(request)
        peer = request.remote
        if not await self._handshake(ws):
            self.counts["refused"] += 1
            self.log(f"refused a job from {peer}: wrong secret")
            return ws
        attached = False
        try:
            async for m in ws:
                if m.type == web.WSMsgType.BINARY:
                    if attached:
                        await self._piece(m.data)
                elif m.type == web.WSMsgType.TEXT:
                    try:
                        msg = _job_message(m.data)
                    except protocol.ProtocolError as exc:
                        self.log(f"job message refused: {exc}")
                        continue
                    if msg["type"] == "attach":
                        await self._attach(ws, msg["info"])
                        attached = True
                    elif msg["type"] == "state":
                        self.job_state = msg["state"]
                    else:
                        self.hub.text(json.dumps({"type": msg["type"], "message": msg["message"]}))
                elif m.type == web.WSMsgType.ERROR:
                    break
        finally:
            if self.job is ws:
                self.job = None
                self.building = None
                self.log("job disconnected")
                self.hub.text(json.dumps({"type": "status", "job": False,
                                          "message": "job disconnected: waiting for it to re-attach"}))
        return ws

    async def _handshake(self, ws) -> bool:
        try:
            hello = json.loads((await ws.receive(timeout=HANDSHAKE_SECONDS)).data)
            if not isinstance(hello, dict) or hello.get("type") != "hello-job" or \
                    not isinstance(hello.get("nonce"), str) or hello.get("version") != JOB_PROTOCOL:
                await ws.send_str(json.dumps({"type": "refused", "message": "not a diaphane job (or another "
                                                                            "version)"}))
                await ws.close(code=4002)
                return False
            nonce = secrets.token_hex(16)
            await ws.send_str(json.dumps({"type": "challenge", "nonce": nonce,
                                          "proof": proof(self.secret, "relay", hello["nonce"])}))
            auth = json.loads((await ws.receive(timeout=HANDSHAKE_SECONDS)).data)
        except (asyncio.TimeoutError, TypeError, ValueError):
            await ws.close(code=4002)
            return False
        given = auth.get("proof") if isinstance(auth, dict) else None
        if not isinstance(given, str) or not hmac.compare_digest(given, proof(self.secret, "job", nonce)):
            await ws.send_str(json.dumps({"type": "refused", "message": "wrong job secret"}))
            await ws.close(code=4003)
            return False
        await ws.send_str(json.dumps({"type": "accepted"}))
        return True

    async def _attach(self, ws, info: dict) -> None:
        if self.job is not None and self.job is not ws:
            old = self.job
            self.job = None
            await _send(old, json.dumps({"type": "error", "message": "replaced by a newer job"}))
            await old.close(code=4000)
        self.job, self.job_info, self.job_state = ws, info, info.get("state")
        self.latest, self.building = None, None
        self.counts["jobs"] += 1
        await ws.send_str(json.dumps({"type": "attached", "replay": self.controls.replay(),
                                      "viewers": len(self.hub.viewers)}))
        self.log(f"job attached ({info.get('name', 'volume')})")
        self.hub.text(json.dumps(self.hello()))
        self.hub.text(json.dumps({"type": "status", "job": True, "message": "job attached"}))

    async def _piece(self, data: bytes) -> None:
        try:
            h = protocol.check_piece(data)
        except protocol.ProtocolError as exc:
            self.counts["bad_pieces"] += 1
            self.log(f"frame piece refused: {exc}")
            return
        fid = h["frame"]
        if self.building is None or self.building[0] != fid:
            if self.building is not None:
                self.counts["incomplete"] += 1  # a newer frame began before this one was whole: drop it
            self.building = (fid, {})
        got = self.building[1]
        got[h["piece"]] = data
        if len(got) < h["pieces"]:
            return
        self.building = None
        frame = [got[i] for i in range(h["pieces"])]
        if any(not CODECS[protocol.unpack_frame(p)["codec"]].browser for p in frame):
            frame = await asyncio.get_running_loop().run_in_executor(None, browser_frame, frame)
        self.latest = frame
        self.counts["frames"] += 1
        self.hub.offer(frame)

    async def _report_links(self) -> None:
        while True:
            await asyncio.sleep(LINK_REPORT_SECONDS)
            if self.job is not None:
                await _send(self.job, json.dumps(dict(self.hub.link(), type="link")))

    # -- running ------------------------------------------------------------------------------
    def make_app(self):
        web = require("aiohttp.web")
        app = web.Application(client_max_size=protocol.MAX_MESSAGE)
        app.router.add_get("/job", self.handle_job)
        self.hub.add_routes(app)
        return app

    def url(self) -> str:
        return viewer_url(self.host, self.port, self.token)

    async def run(self, ready=None, announce=print, until: asyncio.Event | None = None) -> None:
        self.hub.loop = asyncio.get_running_loop()
        runner, self.port = await start_site(self.make_app(), self.host, self.port)
        reporter = asyncio.ensure_future(self._report_links())
        announce(f"diaphane viewer: {self.url()}  (relay: jobs attach with --relay {self.host}:{self.port})")
        if ready is not None:
            ready.set()
        try:
            while until is None or not until.is_set():
                await asyncio.sleep(0.2)
        finally:
            reporter.cancel()
            await runner.cleanup()


async def _send(ws, text: str) -> None:
    try:
        await ws.send_str(text)
    except (ConnectionError, RuntimeError):
        pass


__all__ = ["Controls", "Relay", "SECRET_ENV", "proof", "read_secret"]
