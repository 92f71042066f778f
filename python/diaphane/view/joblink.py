"""The job's end of a relay (``diaphane serve VOL --relay HOST:PORT``): instead of
serving viewers itself, the display rank connects *out* to a relay
(:mod:`.relay`) and is the outlet of its :class:`~.server.Server`: frames go
to the relay, the viewers' control messages come back from it.

The link runs its own event loop on a thread, so the render loop (the driver,
on every rank) runs on the main thread as it always does.  It authenticates
before anything else (a wrong secret ends the job at once with one line),
re-validates every control message it is given, sends at most two frames
behind (older ones are dropped, so a slow relay link never stalls the
renderer), and when the relay goes away it tries to re-attach for ``retry``
seconds; the relay then replays the viewers' control state.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import secrets
import sys
import threading
import time

from .._optional import require
from ..errors import DiaphaneError, SceneError
from . import protocol
from .relay import JOB_MESSAGE_BYTES, JOB_PROTOCOL, proof

FRAMES_BEHIND = 2
#: the relay closes a job it replaced with this code: that job must not come back
REPLACED = 4000


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (the relay's) as a pair; a clear error otherwise."""
    host, sep, port = str(text).rpartition(":")
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not sep or not host or not 0 < p < 65536:
        raise SceneError(f"--relay must look like HOST:PORT (e.g. login1:8800), got {text!r}")
    return host.strip("[]"), p


class RelayLink:
    """Connects this job to the relay at ``address`` with ``secret``."""

    def __init__(self, address: str, secret: str, *, retry: float = 30.0) -> None:
        self.host, self.port = parse_address(address)
        self.address = f"{self.host}:{self.port}"
        self.secret, self.retry = secret, float(retry)
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="relay-link", daemon=True)
        self.session = None
        self.ws = None
        self.server = None
        self.queue: asyncio.Queue | None = None
        self.attached = threading.Event()
        self.report: dict = {"bytes_per_s": None, "viewers": 0, "live": 0}
        self.error: str | None = None
        self.closed = False
        self.sent = {"frames": 0, "dropped": 0, "reattached": 0}

    # -- from the render side (any thread) ----------------------------------------------
    def connect(self, timeout: float = 15.0) -> str | None:
        """Reach the relay and authenticate; None when it worked, else the error to report."""
        self.thread.start()
        try:
            self._call(self._open(), timeout)
        except SceneError as exc:
            return str(exc)
        except concurrent.futures.TimeoutError:
            return f"the relay at {self.address} did not answer within {timeout:g} s"
        return None

    def attach(self, server, timeout: float = 15.0) -> None:
        """Tell the relay about the data and take the viewers' control state it replays;
        from then on frames flow and control messages are applied to ``server``."""
        self.server = server
        self._call(self._attach(), timeout)
        asyncio.run_coroutine_threadsafe(self._run(), self.loop)

    def offer_threadsafe(self, frame: list[bytes]) -> None:
        self.loop.call_soon_threadsafe(self._offer, frame)

    def text_threadsafe(self, text: str) -> None:
        self.loop.call_soon_threadsafe(lambda: asyncio.ensure_future(self._send_text(text)))

    def link(self) -> dict:
        return self.report

    def close(self) -> None:
        self.closed = True
        if self.thread.is_alive():
            try:
                self._call(self._shutdown(), 5.0)
            except (concurrent.futures.TimeoutError, DiaphaneError):
                pass
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5)

    def _call(self, coro, timeout: float):
        fut = asyncio.run_coroutine_threadsafe(coro, self.loop)
        try:
            return fut.result(timeout)
        except concurrent.futures.TimeoutError:
            fut.cancel()
            raise

    # -- on the link's loop ------------------------------------------------------------------
    async def _receive_json(self, ws) -> dict:
        aiohttp = require("aiohttp")
        try:
            m = await ws.receive(timeout=10)
        except asyncio.TimeoutError:
            raise SceneError(f"the relay at {self.address} did not answer the handshake") from None
        if m.type != aiohttp.WSMsgType.TEXT:
            raise SceneError(f"the relay at {self.address} closed the connection during the handshake")
        try:
            msg = json.loads(m.data)
        except ValueError:
            msg = None
        if not isinstance(msg, dict):
            raise SceneError(f"the relay at {self.address} sent a malformed message")
        if msg.get("type") == "refused":
            raise SceneError(f"the relay at {self.address} refused this job: {msg.get('message')}")
        return msg

    async def _open(self) -> None:
        aiohttp = require("aiohttp", "connecting to a relay")
        if self.session is None:
            self.session = aiohttp.ClientSession()
            self.queue = asyncio.Queue(maxsize=FRAMES_BEHIND)
        try:
            ws = await self.session.ws_connect(f"http://{self.host}:{self.port}/job", heartbeat=10,
                                               max_msg_size=JOB_MESSAGE_BYTES)
        except (aiohttp.ClientError, OSError) as exc:
            raise SceneError(f"cannot reach the relay at {self.address}: {exc}") from None
        nonce = secrets.token_hex(16)
        await ws.send_str(json.dumps({"type": "hello-job", "version": JOB_PROTOCOL, "nonce": nonce}))
        msg = await self._receive_json(ws)
        if msg.get("type") != "challenge" or not isinstance(msg.get("proof"), str) or \
                not secrets.compare_digest(msg["proof"], proof(self.secret, "relay", nonce)):
            await ws.close()
            raise SceneError(f"wrong job secret: the relay at {self.address} holds another one "
                             f"(check --secret-file or DIAPHANE_RELAY_SECRET)")
        await ws.send_str(json.dumps({"type": "auth", "proof": proof(self.secret, "job", str(msg.get("nonce")))}))
        msg = await self._receive_json(ws)
        if msg.get("type") != "accepted":
            raise SceneError(f"the relay at {self.address} answered {msg.get('type')!r} instead of accepting")
        self.ws = ws

    async def _attach(self) -> None:
        await self.ws.send_str(json.dumps({"type": "attach", "info": self.server.hello()}))
        msg = await self._receive_json(self.ws)
        if msg.get("type") != "attached":
            raise SceneError(f"the relay at {self.address} did not attach this job")
        for m in msg.get("replay", []):
            self._apply(m)
        await self._send_state()
        self.attached.set()

    async def _run(self) -> None:
        while not self.closed:
            sender = asyncio.ensure_future(self._send_frames(self.ws))
            try:
                await self._receive(self.ws)
            finally:
                sender.cancel()
            self.attached.clear()
            if self.closed:
                return
            if self.ws.close_code == REPLACED:
                return self._fail(f"a newer job attached to the relay at {self.address}; this one stops")
            if not await self._reattach():
                return

    async def _reattach(self) -> bool:
        deadline = time.monotonic() + self.retry
        print(f"diaphane: lost the relay at {self.address}; trying to re-attach for {self.retry:g} s",
              file=sys.stderr, flush=True)
        while not self.closed:
            await asyncio.sleep(1.0)
            try:
                await self._open()
                await self._attach()
                self.sent["reattached"] += 1
                print(f"diaphane: re-attached to the relay at {self.address}", file=sys.stderr, flush=True)
                return True
            except SceneError as exc:
                if "refused" in str(exc) or "secret" in str(exc) or time.monotonic() > deadline:
                    self._fail(f"lost the relay at {self.address}: {exc}")
                    return False
        return False

    def _fail(self, message: str) -> None:
        self.error = message
        if self.server is not None:
            self.server.stop.set()

    async def _receive(self, ws) -> None:
        aiohttp = require("aiohttp")
        async for m in ws:
            if m.type != aiohttp.WSMsgType.TEXT:
                if m.type == aiohttp.WSMsgType.ERROR:
                    break
                continue
            try:
                msg = json.loads(m.data)
            except ValueError:
                continue
            if not isinstance(msg, dict):
                continue
            if msg.get("type") == "link":
                self.report = msg
            elif msg.get("type") == "error":
                print(f"diaphane: relay: {msg.get('message')}", file=sys.stderr, flush=True)
            else:
                self._apply(msg)
                await self._send_state()

    def _apply(self, msg: dict) -> None:
        """A viewer's control message, validated again here (the relay validated it too)."""
        try:
            self.server.apply(protocol.parse(json.dumps(msg)))
        except (protocol.ProtocolError, DiaphaneError, ValueError) as exc:
            asyncio.ensure_future(self._send_text(json.dumps({"type": "error", "message": str(exc)})))

    async def _send_state(self) -> None:
        with self.server.lock:
            st = self.server.state.to_dict()
        await self._send_text(json.dumps({"type": "state", "state": st}))

    def _offer(self, frame: list[bytes]) -> None:
        if not self.attached.is_set() or self.queue is None:
            self.sent["dropped"] += 1
            return
        if self.queue.full():
            self.queue.get_nowait()
            self.sent["dropped"] += 1
        self.queue.put_nowait(frame)

    async def _send_frames(self, ws) -> None:
        try:
            while True:
                frame = await self.queue.get()
                for piece in frame:
                    await ws.send_bytes(piece)
                self.sent["frames"] += 1
        except (asyncio.CancelledError, ConnectionError, RuntimeError):
            return

    async def _send_text(self, text: str) -> None:
        try:
            if self.ws is not None:
                await self.ws.send_str(text)
        except (ConnectionError, RuntimeError):
            pass

    async def _shutdown(self) -> None:
        if self.ws is not None:
            await self.ws.close()
        if self.session is not None:
            await self.session.close()


__all__ = ["RelayLink", "parse_address"]
