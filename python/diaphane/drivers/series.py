"""A whole time series through the groups driver: every step once, frames written
in time order on rank 0, and the metrics of the classic study (start-up
latency, overall time, inter-frame delay); and ``--groups auto``."""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from .._files import write_atomic
from ..errors import SceneError
from ..model.camera import Camera
from ..model.image import Image
from ..model.scene import Scene
from ..model.transfer import TransferFunction
from ..model.volume import Volume
from .groups import GroupsDriver


@dataclass
class SeriesResult:
    """What rank 0 returns: the frames' write times and every rank's records."""

    written: list[float] = field(default_factory=list)
    start: float = 0.0
    records: list[dict] = field(default_factory=list)
    groups: int = 1
    budget_peak: dict[int, int] = field(default_factory=dict)
    images: dict[int, bytes] = field(default_factory=dict)

    @property
    def startup_latency(self) -> float:
        return self.written[0] - self.start if self.written else math.nan

    @property
    def overall(self) -> float:
        return self.written[-1] - self.start if self.written else math.nan

    @property
    def delays(self) -> list[float]:
        return list(np.diff(self.written)) if len(self.written) > 1 else []

    def summary(self) -> dict:
        d = self.delays
        return {"groups": self.groups, "frames": len(self.written), "startup_latency": self.startup_latency,
                "overall": self.overall, "mean_delay": float(np.mean(d)) if d else math.nan,
                "worst_delay": float(np.max(d)) if d else math.nan}


def frame_encoder(fmt: str) -> Callable[[Image, Scene, Any], bytes]:
    """The encoder the ranks owning a frame's pieces run (over the scene's background).

    ``png``: a piece of whole rows is a PNG band, deflated where it was rendered
    (:mod:`~diaphane.transport.pngstrips`: rank 0 joins the bands without
    compressing again); a tile is raw RGB.  ``rgb`` (for a video encoder): each
    piece's rows through LZ4 when it is installed, else raw.
    """
    from ..transport import codecs as cd
    from ..transport.pngstrips import encode_band
    if fmt not in ("png", "rgb"):
        raise SceneError(f"frame format must be png or rgb, got {fmt!r}")
    lossless = "lz4" if _has("lz4") else "raw"

    def encode(img: Image, scene: Scene, tag: Any) -> bytes:
        rgb = img.to_uint8(scene.background)
        if fmt == "png" and img.rect[0] == 0 and img.rect[2] == scene.width:
            return encode_band(rgb)
        return bytes([cd.CODECS[lossless].id]) + cd.encode(lossless, rgb)

    return encode


def _has(module: str) -> bool:
    from .._optional import installed
    return installed(module)


def join_frame(pieces, fmt: str, scene: Scene) -> bytes:
    """One frame's bytes on rank 0 from its encoded pieces: a PNG (``png``) or the
    RGB rows (``rgb``) of the whole frame."""
    from .. import _native
    from ..transport import codecs as cd
    from ..transport.pngstrips import MAGIC, assemble
    w, h = scene.size
    # rows no piece covers: the background exactly as the ranks' 8-bit conversion gives it
    bg = tuple(int(v) for v in _native.to_rgb8(np.zeros((1, 1, 4), np.float32), _background_rgb(scene.background))[0, 0])
    bands = [(p.rect[1], p.data) for p in pieces if p.data[:4] == MAGIC]
    if fmt == "png" and bands and len(bands) == len(pieces):
        return assemble(w, h, bands, bg)
    if bands:
        raise SceneError("a frame's pieces mix PNG bands and tiles")
    frame = np.empty((h, w, 3), np.uint8)
    frame[:] = bg
    for p in pieces:
        x0, y0, x1, y1 = p.rect
        frame[y0:y1, x0:x1] = cd.decode(cd.BY_ID[p.data[0]].name, p.data[1:], x1 - x0, y1 - y0)
    return _native.encode_png(frame, True) if fmt == "png" else frame.tobytes()


def _background_rgb(background) -> tuple[float, float, float]:
    from ..model.image import _background
    return _background(background)


def series_scenes(steps: Sequence[int], camera: Camera | Callable[[int], Camera] | None,
                  tf: TransferFunction | None, width: int, height: int, **settings: Any) -> list[Scene]:
    """One scene per step (``camera`` may be a function of the step)."""
    cam_of = camera if callable(camera) else (lambda t, c=camera: c)
    return [Scene(cam_of(t), tf, width, height, time_step=int(t), **settings) for t in steps]


def render_series(comm, series, camera: Camera | Callable[[int], Camera], tf: TransferFunction, width: int,
                  height: int, *, groups: int = 1, parallel: str = "sort-last", steps: Sequence[int] | None = None,
                  budget: int = 1 << 30, reorder: int | None = None, write: Callable[[int, bytes], Any] | None = None,
                  frame_format: str = "png", background=(0.0, 0.0, 0.0),
                  read_delay: Callable[[int], float] | None = None, keep_images: bool = False,
                  prefetch: bool = True, threads: int | None = None, telemetry: Any = None,
                  **render_options: Any) -> SeriesResult | None:
    """Render the steps of ``series`` with ``groups`` processor groups.

    ``camera`` is a camera or a function of the step.  Rank 0 calls ``write(t,
    data)`` for every frame in time order (``data``: PNG bytes, or raw RGB8
    bytes with ``frame_format="rgb"``) and returns a :class:`SeriesResult`;
    other ranks return None.  ``budget`` bounds the bytes of prefetched data per
    rank; ``read_delay(t)`` adds seconds to each read (a stand-in for a slow
    file system, for tests); ``prefetch=False`` reads each step when it is
    needed; ``reorder`` bounds the frames in flight (default 2 per group).
    """
    steps = list(range(series.n_steps) if steps is None else steps)
    scenes = series_scenes(steps, camera, tf, width, height, background=background, **render_options)
    return render_scenes(comm, series, scenes, groups=groups, parallel=parallel, write=write,
                         frame_format=frame_format, keep_images=keep_images, window=reorder, budget=budget,
                         prefetch=prefetch, read_delay=read_delay, threads=threads, telemetry=telemetry)


def render_scenes(comm, series, scenes: Sequence[Scene], *, groups: int = 1, parallel: str = "sort-last",
                  write: Callable[[int, bytes], Any] | None = None, frame_format: str = "png",
                  keep_images: bool = False, telemetry: Any = None, **options: Any) -> SeriesResult | None:
    """Render ``scenes`` (each naming its time step) of ``series`` with ``groups``
    processor groups; rank 0 calls ``write(t, data)`` for every frame in order
    (the group leaders encode their frames in ``frame_format``).  ``options``
    go to the groups driver and its inner driver."""
    driver = GroupsDriver(comm, series, groups=groups, inner=parallel, telemetry=telemetry, **options)
    result = SeriesResult(groups=int(groups)) if comm.rank == 0 else None

    def on_frame(fr) -> None:
        data = join_frame(fr.pieces, frame_format, fr.scene)
        t = fr.scene.time_step
        if write is not None:
            write(t, data)
        if keep_images:
            result.images[t] = data
        result.written.append(time.perf_counter())

    comm.barrier()
    if result is not None:
        result.start = time.perf_counter()
    try:
        driver.frames(list(scenes), encode=frame_encoder(frame_format), on_frame=on_frame)
    finally:
        driver.close()
    mine = [_step_record(r, comm.rank, driver.group_index) for r in driver.records_all]
    peak = driver.inner.data.peak if getattr(driver.inner, "data", None) is not None else 0
    everyone = comm.allgather((mine, peak))
    if result is None:
        return None
    for r, (recs, pk) in enumerate(everyone):
        result.records += recs
        result.budget_peak[r] = pk
    return result


def _step_record(rec: dict, rank: int, group: int) -> dict:
    return {"step": rec.get("time_step"), "rank": rank, "group": group, "read": rec.get("read", 0.0),
            "read_wait": rec.get("read_wait", 0.0), "render": rec.get("render", 0.0),
            "total": rec.get("total", rec.get("render", 0.0)), "frame": rec.get("frame")}


def choose_groups(comm, series, camera, tf, width, height, parallel="sort-last", **opts) -> dict:
    """``--groups auto``: a short probe on step 0, then L from a simple model.

    Probe: rank 0 reads the whole step (R seconds) and renders it alone (T1);
    then all N ranks render it as one group (TN, the group's strategy included).
    Model: the parallel efficiency of a group of s ranks falls linearly in its
    overhead from 1 at s = 1 to E_N = T1 / (N·TN) at s = N, so a step takes
    T(s) = T1 / (s·E(s)) to render; every rank reads its part, R/s (sort-first:
    the whole step, R); with reading overlapped a group spends
    P(s) = max(R/s, T(s)) per step.  With S steps and L = N/s groups:
    start-up latency ≈ R/s + T(s), inter-frame delay ≈ P(s)/L, overall ≈
    start-up + (⌈S/L⌉ − 1)·P(s).  L minimises the overall time (ties: the
    smaller start-up latency).
    """
    from ..render import render_scene
    from . import MODES
    n = comm.size
    cam0 = camera(0) if callable(camera) else camera
    scene = Scene(cam0, tf, width, height, **opts)
    R = T1 = 0.0
    if comm.rank == 0:
        t0 = time.perf_counter()
        whole = series.read_brick(None, 0)
        R = time.perf_counter() - t0
        vol = Volume(whole, series.spacing, series.origin, getattr(series, "direction", None))
        render_scene(vol, scene.replace(width=16, height=16))  # macrocells, outside the timing
        t1 = time.perf_counter()
        render_scene(vol, scene)
        T1 = time.perf_counter() - t1
        del whole, vol
    R, T1 = comm.bcast((R, T1), 0)
    TN = T1
    if n > 1:
        vr = comm.bcast(series.value_range() if comm.rank == 0 else None, 0)
        with MODES[parallel].driver(comm, series, value_range=vr) as probe:
            probe.frame(scene.replace(width=16, height=16))
            comm.barrier()
            t2 = time.perf_counter()
            probe.frame(scene)
            TN = max(comm.allgather(time.perf_counter() - t2))
    eff_n = min(1.0, T1 / (n * TN)) if TN > 0 else 1.0
    S = series.n_steps
    cands = []
    for L in range(1, n + 1):
        if n % L:
            continue
        s = n // L
        eff = 1.0 / (1.0 + (1.0 / max(eff_n, 1e-6) - 1.0) * (s - 1) / max(1, n - 1))
        render_s = T1 / (s * eff)
        read_s = R / s if parallel == "sort-last" else R
        per = max(read_s, render_s)
        startup = read_s + render_s
        overall = startup + (math.ceil(S / L) - 1) * per
        cands.append({"groups": L, "group_size": s, "predicted_overall": overall, "predicted_startup": startup,
                      "predicted_delay": per / L, "efficiency": eff})
    best = min(cands, key=lambda c: (round(c["predicted_overall"], 6), c["predicted_startup"]))
    return {"choice": best["groups"], "probe_read_step": R, "probe_render_one_rank": T1,
            "probe_render_all_ranks": TN, "efficiency_all_ranks": eff_n, "candidates": cands}


def frames_writer(folder: str) -> Callable[[int, bytes], None]:
    """Write ``frame_00000.png``, ``frame_00001.png``, … into ``folder``."""
    os.makedirs(folder, exist_ok=True)

    def write(t: int, data: bytes) -> None:
        write_atomic(os.path.join(folder, f"frame_{t:05d}.png"), data)

    return write
