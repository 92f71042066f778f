"""Time-varying volumes rendered by groups of processors, with I/O hidden.

N ranks split into L groups (``comm.split``); frame i goes to group i mod L,
which renders it with sort-last (bricks) or sort-first (strips) inside the
group.  L = 1 is pure intra-volume parallelism, L = N pure inter-volume
parallelism.

Rank 0 runs a feed thread beside its own group's work: it hands out the
scenes in frame order — each group leader asks for its next frame when it is
ready to render it, so a camera or transfer-function change reaches the first
frame whose rendering starts after it, while the pipeline keeps running —
and it receives the finished frames from the group leaders and delivers them
in order.  At most L frames are in flight, so a slow viewer or writer holds
the pipeline back instead of piling frames up.  Each answer carries the time
steps the group will render next, which every rank of the group reads ahead
within its memory budget (:class:`~.steps.StepData`).  With ``encode``, the
ranks owning the pieces of a frame compress them (in parallel) before they
travel: every rank of a group that owns a piece of the frame (a sort-last
band, a sort-first strip) compresses it, and the leader forwards the pieces.
"""

from __future__ import annotations

import pickle
import queue
import threading
import time
from typing import Any, Callable

import numpy as np

from ..errors import ParallelError, SceneError
from ..model.scene import Scene
from ..model.volume import Domain, Volume
from .base import STOP, Driver, Frame, Piece, Source, whole_stats

TAG_REQUEST, TAG_ANSWER, TAG_HEAD, TAG_BODY = 21, 22, 23, 24
REQUEST_BYTES = 64
ANSWER_BYTES = 1 << 20
INNER = ("sort-last", "sort-first")


def series_domain(source: Any, value_range: tuple[float, float], histogram: Any = None) -> Domain:
    """The domain of a series with its value range and histogram (a mesh series
    knows its own box)."""
    if not hasattr(source, "dims"):
        return source.domain
    return Domain(source.dims, source.spacing, source.origin, tuple(value_range), getattr(source, "path", None),
                  int(source.n_steps), getattr(source, "direction", None), histogram,
                  getattr(source, "modality", None))


class _Feed:
    """Rank 0: the scenes in frame order, at most ``window`` frames ahead of delivery."""

    def __init__(self, driver: "GroupsDriver", source: Source, window: int) -> None:
        self.driver, self.source, self.window = driver, source, window
        self.pulled: dict[int, tuple] = {}
        self.count = 0          # frames pulled from the source so far
        self.delivered = 0
        self.stopped = False
        self.lock = threading.Lock()

    def take(self, i: int) -> tuple | None | object:
        """Frame ``i`` of the run: ``(index, id, scene, tag, upcoming steps)``, None
        (not yet: the source has nothing new, or too many frames are in flight) or STOP.
        Never waits."""
        L = self.driver.groups
        with self.lock:
            while self.count <= i:
                if self.stopped:
                    return STOP
                if self.count >= self.delivered + self.window:
                    return None
                s = self.source.next()
                if s is STOP:
                    self.stopped = True
                    return STOP
                if s is None:
                    return None
                scene = self.driver.resolve(s)
                # the steps this frame's group renders next (frames k + L, k + 2L)
                ahead = [t for t in (self.source.ahead(j * L) for j in (1, 2)) if t is not None]
                self.pulled[self.count] = (self.count, self.driver.next_id(), scene, self.source.tag(s), ahead)
                self.count += 1
            return self.pulled.pop(i)


class _FeedSource(Source):
    """A group leader's scenes: its frames of the run (i ≡ g mod L), from rank 0's feed."""

    def __init__(self, driver: "GroupsDriver") -> None:
        self.d = driver
        self.next_index = driver.group_index
        self.current: tuple | None = None
        self.buf = np.empty(ANSWER_BYTES, np.uint8)

    def next(self):
        d = self.d
        if d.comm.rank == 0:
            got = d.feed.take(self.next_index)
        else:
            d.comm.isend(np.array([self.next_index], np.int64).view(np.uint8), 0, TAG_REQUEST).wait()
            n = d.comm.irecv(self.buf, 0, TAG_ANSWER).wait()
            got = pickle.loads(self.buf[:n].tobytes())
            got = STOP if got == "stop" else got
        if got is None:
            time.sleep(0.01)  # nothing new: ask again soon, not at once
            return None
        if got is STOP:
            return STOP
        self.current = got
        self.next_index += d.groups
        return got[2]

    def tag(self, scene: Scene) -> Any:
        return self.current[:2] + (self.current[3],)

    def ahead(self, k: int) -> int | None:
        ahead = self.current[4] if self.current is not None else []
        return ahead[k - 1] if 0 < k <= len(ahead) else None


class GroupsDriver(Driver):
    """L processor groups over a time series, each running ``inner`` (sort-last or
    sort-first) on its ranks; ``inner_options`` go to that driver.  ``window``
    bounds the frames in flight (default L when following a live source, 2L for
    a known sequence)."""

    mode = "groups"

    def __init__(self, comm, source: Any, *, groups: int = 1, inner: str = "sort-last", telemetry: Any = None,
                 window: int | None = None, value_range: tuple[float, float] | None = None,
                 **inner_options: Any) -> None:
        n = comm.size
        L = int(groups)
        if not 1 <= L <= n:
            raise SceneError(f"groups must be between 1 and the number of ranks ({n}), got {groups}")
        if inner not in INNER:
            raise SceneError(f"the drivers inside groups are {' or '.join(INNER)}, not {inner!r}")
        if isinstance(source, Volume) or getattr(source, "n_steps", 1) < 1:
            raise SceneError("processor groups render a time series; give a series (several files, a glob, 4D)")
        vr = value_range
        if vr is None:
            vr = comm.bcast(source.value_range() if comm.rank == 0 else None, 0)
        vr = tuple(vr)
        hist = comm.bcast(whole_stats(source, vr)[1] if comm.rank == 0 else None, 0)
        super().__init__(comm, series_domain(source, vr, hist), telemetry=telemetry)
        self.groups, self.inner_mode, self.window = L, inner, window
        self.group_index = comm.rank % L
        # group g: the ranks r with r % L == g, ordered by rank, so its leader is rank g
        self.group = comm.split(self.group_index, comm.rank)
        from . import MODES
        self.inner = MODES[inner].driver(self.group, source, value_range=vr, histogram=hist, **inner_options)
        self.feed: _Feed | None = None

    @property
    def leader(self) -> bool:
        return self.group.rank == 0

    def run(self, source: Source | None, deliver, *, encode=None, follow: bool) -> None:
        comm = self.comm
        local: queue.Queue = queue.Queue()
        service = None
        if comm.rank == 0:
            window = self.window or (self.groups if follow else 2 * self.groups)
            self.feed = _Feed(self, source, window)
            service = _Service(self, local, deliver)
            service.start()
        try:
            sender = _Sender(self, local, encode) if self.leader else None
            # the inner driver's tags are (index, id, the source's tag): its ranks encode with the latter
            inner_encode = None if encode is None else (lambda img, scene, tag: encode(img, scene, tag[2]))
            try:
                self.inner.follow(_FeedSource(self) if self.leader else None,
                                  sender.put if sender is not None else None, encode=inner_encode)
            finally:
                if sender is not None:
                    sender.finish()
        except BaseException:
            if service is not None:
                service.halt.set()
            raise
        if service is not None:
            service.finish()

    def _world_rank(self, rec: dict) -> int:
        # rank r of group g is world rank g + r·L
        return self.group_index + int(rec.get("rank", 0)) * self.groups

    @property
    def records_all(self) -> list[dict]:
        return self.inner.records

    def close(self) -> None:
        if not self.closed:
            self.inner.close()
        super().close()


class _Sender(threading.Thread):
    """A group leader's thread: sends its group's finished frames (the pieces its
    ranks encoded) to rank 0 while the group renders the next one."""

    def __init__(self, driver: GroupsDriver, local: queue.Queue, encode) -> None:
        super().__init__(name="groups-send", daemon=True)
        self.d, self.local, self.encode = driver, local, encode
        self.q: queue.Queue = queue.Queue(maxsize=2)
        self.error: BaseException | None = None
        self.start()

    def put(self, fr: Frame) -> None:
        if self.error is not None:
            raise ParallelError(f"rank {self.d.comm.rank}: sending a frame failed: {self.error}") from self.error
        self.q.put(fr)

    def run(self) -> None:
        d, sends = self.d, []
        try:
            while True:
                fr = self.q.get()
                if fr is None:
                    break
                index, fid, tag = fr.tag
                pieces = fr.pieces
                if self.encode is not None and fr.image is not None:
                    t0 = time.perf_counter()
                    data = self.encode(fr.image, fr.scene, tag)
                    pieces = [Piece(tuple(fr.image.rect), data, time.perf_counter() - t0)]
                    fr.records[0]["encode"] = pieces[0].encode_seconds
                for rec in fr.records:
                    rec.update(frame=fid, mode=d.mode, group=d.group_index, rank=d._world_rank(rec),
                               ranks=d.comm.size, inner=d.inner_mode)
                out = Frame(fid, fr.scene, image=None if pieces is not None else fr.image, pieces=pieces,
                            records=fr.records, tag=tag)
                if d.comm.rank == 0:
                    self.local.put((index, out))
                    continue
                # the previous send completes first: at most one frame waits on the wire per leader
                for s in sends:
                    s.wait()
                body = np.frombuffer(pickle.dumps((index, out), protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
                head = np.array([body.nbytes], np.int64).view(np.uint8)
                sends = [d.comm.isend(head, 0, TAG_HEAD), d.comm.isend(body, 0, TAG_BODY)]
            for s in sends:
                s.wait()
        except BaseException as exc:  # noqa: BLE001 - raised again by put() / finish()
            self.error = exc

    def finish(self) -> None:
        self.q.put(None)
        self.join()
        if self.error is not None:
            raise ParallelError(f"rank {self.d.comm.rank}: sending a frame failed: {self.error}") from self.error


class _Service(threading.Thread):
    """Rank 0's feed and collector: answers the remote leaders' requests for
    scenes and delivers finished frames in order (its own group's come through
    a queue)."""

    def __init__(self, driver: GroupsDriver, local: queue.Queue, deliver: Callable[[Frame], Any]) -> None:
        super().__init__(name="groups-feed", daemon=True)
        self.d, self.local, self.deliver = driver, local, deliver
        self.halt = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._serve()
        except BaseException as exc:  # noqa: BLE001 - raised again by finish()
            self.error = exc

    def _serve(self) -> None:
        d, comm, feed = self.d, self.d.comm, self.d.feed
        leaders = list(range(1, d.groups))
        told_stop: set[int] = set()
        req_buf = {g: np.empty(REQUEST_BYTES, np.uint8) for g in leaders}
        reqs = {g: comm.irecv(req_buf[g], g, TAG_REQUEST) for g in leaders}
        head = np.empty(8, np.uint8)
        head_req = None
        own: dict[int, Frame] = {}
        while not self.halt.is_set():
            while True:
                try:
                    index, fr = self.local.get_nowait()
                except queue.Empty:
                    break
                own[index] = fr
            nxt = feed.delivered
            if nxt in own:
                self._deliver(own.pop(nxt))
                continue
            owner = nxt % d.groups
            if owner != 0 and head_req is None and nxt < feed.count:
                head_req = comm.irecv(head, owner, TAG_HEAD)
            if feed.stopped and nxt >= feed.count and len(told_stop) == len(leaders):
                return
            live = [g for g in leaders if g not in told_stop]
            waits = [reqs[g] for g in live] + ([head_req] if head_req is not None else [])
            got = comm.waitany(waits, timeout=0.005) if waits else None
            if got is None:
                if not waits:
                    time.sleep(0.002)
                continue
            j, _ = got
            if j < len(live):
                g = live[j]
                ans = feed.take(int(req_buf[g][:8].view(np.int64)[0]))
                if ans is STOP:
                    told_stop.add(g)
                else:
                    reqs[g] = comm.irecv(req_buf[g], g, TAG_REQUEST)
                comm.isend(np.frombuffer(pickle.dumps("stop" if ans is STOP else ans), np.uint8), g,
                           TAG_ANSWER).wait()
                continue
            body = np.empty(int(head.view(np.int64)[0]), np.uint8)
            comm.irecv(body, owner, TAG_BODY).wait()
            head_req = None
            index, fr = pickle.loads(body.tobytes())
            if index != nxt:
                raise ParallelError(f"rank 0 expected frame {nxt} of the run from rank {owner}, received {index}")
            self._deliver(fr)

    def _deliver(self, fr: Frame) -> None:
        self.d.feed.delivered += 1
        self.d.emit(fr, self.deliver)

    def finish(self) -> None:
        """Wait for the last frames to be delivered; re-raise what went wrong here."""
        while self.is_alive():
            self.join(0.1)
        if self.error is not None:
            raise ParallelError(f"rank 0 (frame feed): {self.error}") from self.error
