"""What every driver shares: the frame it delivers, where its scenes come from,
and the loop the commands call.

A driver holds what persists across frames for its mode (decomposition,
bricks, balancer, prefetcher, scratch buffers) and turns scenes into images.
All ranks of a run hold one driver of the same mode and call it together:

* :meth:`Driver.frame` / :meth:`Driver.frames`: every rank passes the same
  scenes (checked where the mode needs every rank to know them);
* :meth:`Driver.follow`: only the display rank has a scene source (a live
  viewer); the other ranks pass ``None`` and receive each scene from it.

The display rank (rank 0) receives each finished :class:`Frame`, in order.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, Sequence

from ..errors import ParallelError, SceneError
from ..model.image import Image
from ..model.scene import Scene
from ..model.volume import Domain, Volume

#: a source's answer meaning "there is no more"
STOP = object()

#: ``encode(image, scene, tag) -> bytes``: compresses a finished piece of a frame
#: on the rank that owns it (the image's ``rect`` says where the piece sits;
#: ``tag`` is what the source attached to the scene, e.g. the codec to use)
Encoder = Callable[[Image, Scene, Any], bytes]


@dataclass
class Piece:
    """An encoded piece of a frame, drawn at ``rect`` of the full image."""

    rect: tuple[int, int, int, int]
    data: bytes
    encode_seconds: float = 0.0


@dataclass
class Frame:
    """A finished frame, as the display rank receives it."""

    id: int
    scene: Scene
    image: Image | None = None
    pieces: list[Piece] | None = None
    #: one telemetry record per rank that worked on the frame
    records: list[dict] = field(default_factory=list)
    #: what the source attached to the scene (e.g. the viewer's control sequence number)
    tag: Any = None

    @property
    def stage_seconds(self) -> dict[str, float]:
        """The slowest rank's seconds per stage (the frame waits for it)."""
        out: dict[str, float] = {}
        for r in self.records:
            for k in ("render", "composite", "gather", "encode"):
                out[k] = max(out.get(k, 0.0), float(r.get(k, 0.0)))
        return out


class Source:
    """Where the display rank's scenes come from.

    ``next()`` returns a scene, ``None`` when there is nothing new yet (the
    driver goes on with what it has and asks again soon; ``next`` should not
    block), or :data:`STOP`.  ``tag(scene)`` is
    attached to the frame (the viewer's control sequence number).
    ``ahead(k)`` predicts the time step of the k-th scene after the last one
    handed out (for prefetching; None when it cannot tell).
    """

    def next(self) -> Scene | None | object:  # pragma: no cover - interface
        raise NotImplementedError

    def tag(self, scene: Scene) -> Any:
        return None

    def ahead(self, k: int) -> int | None:
        return None


class ListSource(Source):
    """A known sequence of scenes (every rank may hold the same list)."""

    def __init__(self, scenes: Iterable[Scene]) -> None:
        self.scenes = list(scenes)
        for s in self.scenes:
            if not isinstance(s, Scene):
                raise SceneError(f"a driver renders diaphane.Scene values, got {type(s).__name__}")
        self.i = 0

    def next(self):
        if self.i >= len(self.scenes):
            return STOP
        s = self.scenes[self.i]
        self.i += 1
        return s

    def ahead(self, k: int) -> int | None:
        j = self.i - 1 + k
        return self.scenes[j].time_step if 0 <= j < len(self.scenes) else None


class Driver:
    """Base of the drivers (one per mode of :data:`diaphane.drivers.MODES`)."""

    mode = "?"

    def __init__(self, comm, domain: Domain, *, telemetry: Any = None, root: int = 0) -> None:
        self.comm = comm
        self.root = root
        self.domain = domain
        self.n_steps = domain.n_steps
        #: this rank's telemetry records, one per frame it worked on
        self.records: list[dict] = []
        self.telemetry = telemetry
        self._ids = itertools.count()
        self.closed = False

    # -- what the commands call --------------------------------------------------------
    def frame(self, scene: Scene, **kw: Any) -> Image | None:
        """Render one frame on every rank together; the image on the display rank."""
        out = self.frames([scene], **kw)
        return out[0] if out else None

    def frames(self, scenes: Sequence[Scene], *, encode: Encoder | None = None,
               on_frame: Callable[[Frame], Any] | None = None) -> list:
        """Render ``scenes`` (the same list on every rank) in order.  Returns, on the
        display rank, the images (or with ``encode``, the frames' pieces), and on
        the others an empty list; ``on_frame`` receives each :class:`Frame` as it
        is finished, on the display rank."""
        out: list = []

        def keep(fr: Frame) -> None:
            out.append(fr.pieces if encode is not None else fr.image)
            if on_frame is not None:
                on_frame(fr)

        self.run(ListSource(scenes), keep, encode=encode, follow=False)
        return out if self.comm.rank == self.root else []

    def follow(self, source: Source | None, deliver: Callable[[Frame], Any] | None, *,
               encode: Encoder | None = None) -> None:
        """Render what the display rank's ``source`` hands out until it says
        :data:`STOP` (other ranks pass None and follow)."""
        if self.comm.rank == self.root and source is None:
            raise ParallelError("the display rank needs a scene source")
        self.run(source, deliver or (lambda fr: None), encode=encode, follow=True)

    def run(self, source: Source | None, deliver: Callable[[Frame], Any], *, encode: Encoder | None,
            follow: bool) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def histogram(self, bins: int):
        """Voxel counts in ``bins`` equal bins over the domain's value range (for
        the viewer's editor), on the display rank; None where the mode cannot
        tell without reading data it does not hold."""
        return None

    def close(self) -> None:
        self.closed = True

    def __enter__(self) -> "Driver":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- helpers for the modes ------------------------------------------------------------
    def next_id(self) -> int:
        """Frame ids: unique and increasing for the whole life of the driver."""
        return next(self._ids)

    def resolve(self, scene: Scene) -> Scene:
        """The scene with the data's defaults, the same on every rank."""
        if scene.time_step >= self.n_steps:
            raise SceneError(f"time step {scene.time_step} out of range (0..{self.n_steps - 1})")
        return scene.resolved(self.domain)

    def emit(self, frame: Frame, deliver: Callable[[Frame], Any]) -> None:
        """Hand a finished frame to the display side, writing its telemetry first."""
        if self.telemetry is not None:
            self.telemetry.write_frame(frame, self.mode)
        deliver(frame)

    def agree(self, scene: Scene | None, extra: dict | None = None) -> None:
        """Every rank must render the same scene (and ``extra`` settings of the
        mode); name the first rank that does not, and what differs."""
        mine = {"dims": list(self.domain.dims), "spacing": list(self.domain.spacing),
                "origin": list(self.domain.origin),
                **({"stop": True} if scene is None else scene.key()), **(extra or {})}
        everyone = self.comm.allgather(mine)
        ref = everyone[0]
        for r, other in enumerate(everyone):
            for key in ref:
                if other.get(key) != ref[key]:
                    raise ParallelError(f"rank {r} disagrees with rank 0 on {key}: {other.get(key)!r} "
                                        f"instead of {ref[key]!r}")


def whole_stats(source: Any, value_range: Sequence[float] | None = None) -> tuple[tuple, Any]:
    """``(value_range, histogram)`` of a volume, a one-step source or a series
    (sampled, like its value range) for one rank that can see all of it: what
    the data-aware default transfer function needs (:mod:`diaphane.model.defaults`)."""
    from ..model.defaults import HIST_BINS
    if isinstance(source, Volume):
        return source.value_range, source.histogram(HIST_BINS)
    if not hasattr(source, "dims"):  # a mesh or a series of meshes: its range, no voxel histogram
        vr = source.value_range() if callable(source.value_range) else source.value_range
        return tuple(value_range) if value_range is not None else tuple(vr), None
    if int(getattr(source, "n_steps", 1)) > 1:
        vr = tuple(value_range) if value_range is not None else source.value_range()
        return vr, source.histogram(HIST_BINS, vr)
    vol = source.volume(0)
    return vol.value_range, vol.histogram(HIST_BINS)


def pull(source: Source, wait: float = 0.0) -> Scene | None | object:
    """``source.next()``, retried every few milliseconds for up to ``wait`` seconds
    while it has nothing new."""
    deadline = time.monotonic() + wait
    while True:
        s = source.next()
        left = deadline - time.monotonic()
        if s is not None or left <= 0:
            return s
        time.sleep(min(0.005, left))


def ahead_of(source: Source | None, k: int = 2) -> list[int]:
    """The time steps of the next ``k`` scenes, as far as the source can tell."""
    if source is None:
        return []
    return [t for t in (source.ahead(j) for j in range(1, k + 1)) if t is not None]


def scenes_of(source: Source) -> Iterator[Scene]:
    """Every scene of a source that never answers None (a list)."""
    while True:
        s = source.next()
        if s is STOP:
            return
        if s is None:
            raise ParallelError("this driver cannot wait for scenes here")
        yield s
