"""``diaphane serve``: an asyncio web server and a render thread that never
block each other.

The event loop (aiohttp) serves the packaged viewer and a WebSocket at ``/ws``
(:class:`~.hub.Hub`: the same viewer side as the relay's); control messages
update one shared view state (changes coalesce: the latest camera wins).  The
render thread runs the driver — of any mode: one process, or every rank of an
MPI run — on the scenes the state asks for (:class:`~.frames.ViewerSource`:
coarse while moving, refined when still, time steps at the playback rate), and
hands each frame's pieces to an *outlet*: the hub (viewers attached to this
process) or a relay link (:mod:`.joblink`: viewers attached to a relay
elsewhere).  A viewer's queue holds at most two whole frames: a slow client
drops frames, never stalls the renderer or the other clients.

Security: binds 127.0.0.1 unless told otherwise; a random token, given in the
printed URL as ``?token=...``, is required for the WebSocket and the data
endpoint (unless disabled); only the packaged static files are served, by name.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import json
import threading
import time
from dataclasses import replace

from .._optional import require
from ..drivers.base import Frame
from ..errors import DiaphaneError, SceneError
from ..model.methods import method_names
from . import protocol
from .controls import ECHOED, exported
from .frames import FrameTag, ViewerSource, encode_piece
from .hub import Hub, Viewer, _send_text, browser_frame, make_token, start_site, viewer_url
from .state import ViewState, domain_info, initial_state

FRAMES_PER_CLIENT = 2


class Server:
    """The viewer's web server around a driver (any mode) of the display rank.

    ``driver`` renders; ``state`` is the first :class:`~.state.ViewState`;
    ``info`` is what a connecting viewer is told of the data
    (:func:`~.state.domain_info`).
    """

    def __init__(self, driver, state: ViewState, info: dict, *, host: str = "127.0.0.1", port: int = 8765,
                 token: str | None = None, idle: float = 0.15, adaptive=None) -> None:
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
        self.stop = threading.Event()
        self.stats = {"frames": 0, "stalls": 0}
        #: adaptive quality (:class:`~.adaptive.Adaptive`), or None: the state's settings as they are
        self.adaptive = adaptive
        #: where frames and messages go: this process's hub, or a relay link
        self.out = Hub(self, token=token, depth=FRAMES_PER_CLIENT)
        #: frames asked for at a chosen size, each with whom it goes to (a viewer, or a future)
        self.snapshots: collections.deque = collections.deque()

    # -- control -------------------------------------------------------------------
    def apply(self, msg: dict) -> None:
        """Apply one validated control message to the state (raises on a bad value)."""
        if msg["type"] in ("export", "snapshot"):  # what a viewer asks for itself (see control)
            raise SceneError(f"{msg['type']}: saving files is not available through a relay yet")
        with self.lock:
            old = self.state
            new, interacting = old.apply(msg, self.n_steps, self.driver.domain)
            if new is old:
                return
            self.state = new
            self.version += 1
            if interacting:
                self.last_change = time.monotonic()
        # settings are not echoed (a slider being dragged), unless the server changed
        # one the message did not name (a projection turns pre-integration off)
        implied = False
        if msg["type"] == "settings":
            before, after = old.to_dict(), new.to_dict()
            implied = any(before.get(k) != v for k, v in after.items() if k not in msg)
        if msg["type"] in ECHOED or implied:
            self.announce_state()

    def set_scene(self, **changes) -> None:
        """Change fields of the scene from the program's side (a notebook), and
        tell every viewer."""
        with self.lock:
            self.state = replace(self.state, scene=self.state.scene.replace(**changes))
            self.version += 1
        self.announce_state()

    def announce_state(self) -> None:
        with self.lock:
            text = json.dumps({"type": "state", "state": self.state.to_dict()})
        self.out.text_threadsafe(text)

    def request_snapshot(self, width: int, height: int, to) -> None:
        """Render the current scene once at ``width`` x ``height``, at full
        quality, for ``to``: a viewer (it gets the PNG pieces) or a
        :class:`concurrent.futures.Future` (it gets the :class:`Image`)."""
        self.snapshots.append((int(width), int(height), to))

    def next_snapshot(self):
        """The scene and tag of the next snapshot asked for, or None."""
        try:
            w, h, to = self.snapshots.popleft()
        except IndexError:
            return None
        with self.lock:
            st = self.state
        codec = "raw" if isinstance(to, concurrent.futures.Future) else "png"
        return st.scene.replace(width=w, height=h), FrameTag(st.seq, 2, codec, st.jpeg_quality, to=to)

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
                to = getattr(source.last_tag, "to", None)
                if isinstance(to, concurrent.futures.Future):
                    try:
                        to.set_exception(exc)
                    except concurrent.futures.InvalidStateError:
                        pass

    def pack(self, fr: Frame) -> list[bytes]:
        """A finished frame as the protocol's pieces (each with the frame's header)."""
        tag = fr.tag
        st = fr.stage_seconds
        pieces = fr.pieces or []
        return [protocol.pack_frame(codec=tag.codec, frame=fr.id, seq=tag.seq, full=fr.scene.size, rect=p.rect,
                                    pieces=len(pieces), piece=i, level=tag.level, data_level=fr.scene.level,
                                    render_ms=st.get("render", 0.0) * 1e3, composite_ms=st.get("composite", 0.0) * 1e3,
                                    encode_ms=st.get("encode", 0.0) * 1e3, time_step=fr.scene.time_step,
                                    payload=p.data)
                for i, p in enumerate(pieces)]

    def _publish(self, fr: Frame) -> None:
        to = fr.tag.to
        if isinstance(to, concurrent.futures.Future):
            try:
                to.set_result(fr.image)
            except concurrent.futures.InvalidStateError:
                pass  # the caller stopped waiting
            return
        frame = self.pack(fr)
        if isinstance(to, Viewer):  # a snapshot: only for the viewer that asked
            if self.out.loop is not None:
                self.out.loop.call_soon_threadsafe(to.offer, browser_frame(frame))
            return
        if self.adaptive is not None:
            self.adaptive.observe(fr, sum(len(p) for p in frame))
        self.stats["frames"] += 1
        self.out.offer_threadsafe(browser_frame(frame) if isinstance(self.out, Hub) else frame)

    def status(self, message: str, error: bool = False) -> None:
        self.out.text_threadsafe(json.dumps({"type": "error" if error else "status", "message": message}))

    def link(self) -> dict:
        """The viewers' links as the outlet measures them (for adaptive quality)."""
        return self.out.link()

    # -- what the hub (or the relay) asks ------------------------------------------------
    def hello(self) -> dict:
        with self.lock:
            st = self.state.to_dict()
        return dict(self.info, type="info", state=st, methods=method_names(), n_steps=self.n_steps)

    def control(self, msg: dict, viewer: Viewer | None = None) -> None:
        if viewer is not None and msg["type"] == "export":
            with self.lock:
                scene = self.state.scene
            text = json.dumps({"type": "export", "what": msg["what"], "data": exported(scene, msg["what"])})
            asyncio.ensure_future(_send_text(viewer.ws, text))
            return
        if viewer is not None and msg["type"] == "snapshot":
            self.request_snapshot(msg["width"], msg["height"], viewer)
            return
        self.apply(msg)

    def viewer_joined(self, viewer) -> None:
        with self.lock:
            self.version += 1  # a new viewer gets a frame

    # -- web -------------------------------------------------------------------------
    def make_app(self):
        web = require("aiohttp.web")
        app = web.Application(client_max_size=protocol.MAX_MESSAGE)
        self.out.add_routes(app)
        return app

    def url(self) -> str:
        return viewer_url(self.host, self.port, self.token)

    async def run(self, ready: threading.Event | None = None, announce=print) -> None:
        self.out.loop = asyncio.get_running_loop()
        runner, self.port = await start_site(self.make_app(), self.host, self.port)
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


__all__ = ["Server", "initial_state", "domain_info", "make_token"]
