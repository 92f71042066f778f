"""Measure the cost model's constants on this machine (``diaphane bench
--calibrate``): the real kernels, timed on their own (medians of repeated runs,
one thread), and MPI's latency and bandwidth between two ranks here when
``mpiexec`` is available.

The kernels are timed in CPU seconds of this process by default (``clock="cpu"``):
what the work costs a core, whatever else the machine runs, which is what a
simulated cluster node gets (medians of repeated runs).  ``clock="wall"`` times
them as the real runs beside them are timed, for comparing with those runs on a
shared machine: means of back-to-back runs, so that the share of the cores the
machine's other work leaves them counts (a median of runs of a few
milliseconds is the unloaded time, which the real frames do not see).  The
fixed costs per frame, round and message (:mod:`.fixed`) are wall-clock
timings of the real code under ``mpiexec``: medians, or means with ``wall``.
"""

from __future__ import annotations

import json
import os
import platform as _platform
import shutil
import statistics
import subprocess
import sys
import time
from typing import Callable

import numpy as np

from .model import Costs


CLOCKS = {"cpu": time.process_time, "wall": time.perf_counter}


def _median(fn: Callable[[], object], reps: int, clock: Callable[[], float] = time.process_time,
            mean: bool = False) -> float:
    """The median time of ``fn`` over ``reps`` runs after a warm-up; with ``mean``,
    the mean of back-to-back runs (on a shared machine: with the preemptions its
    load causes, which a median of short runs leaves out)."""
    fn()
    if mean:
        t0 = clock()
        for _ in range(reps):
            fn()
        return (clock() - t0) / reps
    times = []
    for _ in range(reps):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return statistics.median(times)


def _partial(w: int, h: int, fill: float, seed: int = 0):
    from ..model.image import Partial
    rng = np.random.default_rng(seed)
    a = (rng.random((h, w, 1)) < fill).astype(np.float32) * rng.uniform(0.2, 0.9, (h, w, 1)).astype(np.float32)
    rgba = np.ascontiguousarray(np.concatenate([rng.random((h, w, 3)).astype(np.float32) * a, a], axis=2))
    return Partial("composite", "color", (0, 0, w, h), (w, h), (0, 0, w, h), rgba=rgba)


#: the constants :func:`probe_kernels` measures: the kernels that stream image memory
PIXEL_KERNELS = ("blend_large_pixel", "blend_pixel", "clear_pixel", "encode_pixel", "decode_pixel",
                 "encode_sparse_pixel", "decode_sparse_pixel", "place_pixel", "place_sparse_pixel",
                 "bbox_pixel", "bbox_covered_pixel")


def _pixel_kernels(size: int, time_of: Callable[[Callable[[], object], int], float], reps: int = 7) -> dict:
    """Seconds per pixel of the kernels that stream image memory (blend, clear,
    encode, decode, bounding box) on ``size``² images, each timed by ``time_of(fn, reps)``."""
    from ..composite.blend import blend_into, empty_partial
    from ..composite.execute import _bbox
    from ..transport.wire import Scratch, decode, encode, max_message_bytes, place
    out: dict[str, float] = {}
    w = h = int(size)
    npix = w * h
    dense, sparse = _partial(w, h, 1.0, 1), _partial(w, h, 0.3, 2)
    dst = empty_partial("composite", (w, h))
    out["blend_large_pixel"] = time_of(lambda: blend_into(dst, dense, src_in_front=False), reps) / npix
    near = _partial(512, 512, 1.0, 4)  # the kernel streams memory: a smaller image blends faster per pixel
    into = empty_partial("composite", (512, 512))
    out["blend_pixel"] = time_of(lambda: blend_into(into, near, src_in_front=False), reps) / (512 * 512)
    # a new region is only paid for when the blend that fills it first touches its pages
    fresh = time_of(lambda: blend_into(empty_partial("composite", (w, h)), dense, src_in_front=False), reps)
    out["clear_pixel"] = max(fresh / npix - out["blend_large_pixel"],
                             time_of(lambda: empty_partial("composite", (w, h)), reps) / npix)
    scratch = Scratch()
    buf = np.empty(max_message_bytes((0, 0, w, h), "color"), np.uint8)
    rect = (0, 0, w, h)
    out["encode_pixel"] = time_of(lambda: encode(dense, rect, (0, 1), buf), reps) / npix
    msg = encode(dense, rect, (0, 1), buf).copy()
    out["decode_pixel"] = max(time_of(lambda: decode(msg, "composite", (w, h), scratch, ("d",)), reps) / npix, 1e-12)
    out["encode_sparse_pixel"] = time_of(lambda: encode(sparse, rect, (0, 1), buf), reps) / npix
    smsg = encode(sparse, rect, (0, 1), buf).copy()
    out["decode_sparse_pixel"] = time_of(lambda: decode(smsg, "composite", (w, h), scratch, ("s",)), reps) / npix
    # the gather's pieces written into a frame whose pages are already touched
    # (their first touch is clear_pixel's)
    frame = empty_partial("composite", (w, h))
    out["place_pixel"] = time_of(lambda: place(msg, frame, scratch, ("p",)), reps) / npix
    out["place_sparse_pixel"] = time_of(lambda: place(smsg, frame, scratch, ("ps",)), reps) / npix
    # an empty image costs the scan; a dense one adds the indices of every pixel found
    blank = empty_partial("composite", (w, h))
    out["bbox_pixel"] = time_of(lambda: _bbox(blank), reps) / npix
    out["bbox_covered_pixel"] = max(time_of(lambda: _bbox(dense), reps) / npix - out["bbox_pixel"], 1e-12)
    return out


def probe_kernels(size: int = 1024, reps: int = 5) -> dict:
    """:data:`PIXEL_KERNELS` timed in this process's CPU seconds (medians of
    ``reps``), for a rank to run beside the real frames of a benchmark, at the
    same time as the other ranks: on a virtual machine the memory bandwidth one
    core gets moves with its neighbours within minutes and differs between the
    cores of one job by up to 2× (2026-12-25: a 1024² blend at 3.5 ns per pixel
    on one rank's core and 6.8 on the other's, in the same seconds), so costs
    measured in another process at another time miss what the frames saw.
    CPU time: the sharing of cores between ranks is the simulator's to model,
    not the probe's; the process's, not the thread's, since the native kernels
    run on their thread pool (the bounding box's scan: 0.01 ns per pixel in the
    calling thread's time, 0.5-1 in the process's)."""
    return _pixel_kernels(int(size), lambda fn, n: _median(fn, n, time.process_time), reps)


def measure_kernels(reps: int = 7, size: int = 1024, volume_size: int = 128, clock: str = "cpu") -> dict:
    """Seconds per unit of every compute constant (see :mod:`.model`)."""
    from ..errors import SceneError
    if clock not in CLOCKS:
        raise SceneError(f"clock must be one of {', '.join(CLOCKS)}, got {clock!r}")
    tick = CLOCKS[clock]

    def _median_of(fn, n):  # wall clock: the mean, so that the load's preemptions count
        return _median(fn, n, tick, mean=clock == "wall")

    from .. import datasets
    from ..composite.blend import blend_into, empty_partial
    from ..model.camera import Camera
    from ..model.scene import Scene
    from ..model.transfer import TransferFunction
    from ..render.api import render_scene_partial
    from ..transport.wire import Scratch, decode, encode, max_message_bytes
    out: dict[str, float] = {}
    vol = datasets.marschner_lobb(volume_size)
    scene = Scene(Camera.fit(vol, 30, 20), TransferFunction.default_for_range(vol.value_range), 256, 256,
                  early_termination=None)
    samples = render_scene_partial(vol, scene, threads=1).stats["samples"]
    out["render_sample"] = _median_of(lambda: render_scene_partial(vol, scene, threads=1), max(3, reps // 2)) / samples
    out.update(_pixel_kernels(int(size), _median_of, reps))
    scratch = Scratch()
    one = _partial(1, 1, 1.0, 3)
    small = np.empty(max_message_bytes((0, 0, 1, 1), "color"), np.uint8)
    tiny = empty_partial("composite", (1, 1))

    def message():
        m = encode(one, (0, 0, 1, 1), (0, 1), small)
        pc, _ = decode(m, "composite", (1, 1), scratch, ("m",))
        blend_into(tiny, pc, src_in_front=True)

    out["message"] = _median_of(lambda: [message() for _ in range(200)], reps) / 200 / 2
    return out


PINGPONG = r"""
import sys, time, numpy as np
from mpi4py import MPI
c = MPI.COMM_WORLD; r = c.Get_rank()
out = {}
for n, reps in ((8, 2000), (4 << 20, 40)):
    b = np.zeros(n, np.uint8)
    c.Barrier(); t0 = time.perf_counter()
    for _ in range(reps):
        if r == 0:
            c.Send(b, 1); c.Recv(b, 1)
        else:
            c.Recv(b, 0); c.Send(b, 0)
    out[n] = (time.perf_counter() - t0) / reps / 2
if r == 0:
    lat = out[8]
    print(lat, (4 << 20) / max(out[4 << 20] - lat, 1e-9))
"""


def _mpiexec() -> str:
    """The ``mpiexec`` beside this Python, else on the path ("" for none)."""
    mpiexec = os.path.join(os.path.dirname(sys.executable), "mpiexec")
    return mpiexec if os.path.exists(mpiexec) else shutil.which("mpiexec") or ""


def measure_network(timeout: float = 120.0) -> tuple[float, float] | None:
    """(latency seconds, bandwidth bytes/s) between two MPI ranks here, or None
    when there is no ``mpiexec`` beside this Python (or mpi4py)."""
    mpiexec = _mpiexec()
    if not mpiexec:
        return None
    try:
        res = subprocess.run([mpiexec, "-n", "2", sys.executable, "-c", PINGPONG], capture_output=True, text=True,
                             timeout=timeout)
    except (OSError, subprocess.TimeoutExpired):
        return None
    try:
        lat, bw = (float(v) for v in res.stdout.split()[-2:])
    except ValueError:
        return None
    return lat, bw


def measure_fixed(timeout: float = 300.0, reps: int = 200, stat: str = "median", ranks: int = 2) -> dict | None:
    """:mod:`.fixed`'s timings (``stat``: median or mean) of the real
    ``execute``/``gather`` on tiny images under ``mpiexec -n ranks``, or None
    when there is no ``mpiexec`` here."""
    mpiexec = _mpiexec()
    if not mpiexec:
        return None
    try:
        cmd = [mpiexec, "-n", str(ranks), sys.executable, "-m", "diaphane.simulate.fixed", str(reps), stat]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                             env=dict(os.environ, RAYON_NUM_THREADS="1"))
        got = json.loads(res.stdout.strip().splitlines()[-1])
    except (OSError, subprocess.TimeoutExpired, ValueError, IndexError):
        return None
    return got if isinstance(got, dict) else None


def calibrate(reps: int = 7, clock: str = "cpu") -> tuple[Costs, dict]:
    """The constants measured here, and what was measured."""
    from .fixed import constants, effective_bandwidth, oversubscribed_wait
    k = measure_kernels(reps, clock=clock)
    net = measure_network()
    measured = dict(k)
    fields = dict(k)  # every kernel constant of the model
    if net is not None:
        fields["net_latency"], fields["net_bandwidth"] = net
        measured["mpi_latency"], measured["mpi_bandwidth"] = net
        tiny = measure_fixed(stat="mean" if clock == "wall" else "median")
        if tiny is not None:  # the real code's fixed costs under MPI replace the in-process message cost
            measured.update({f"tiny_{key}": v for key, v in tiny.items()})
            fields.update(constants(tiny, net[0], fields["message"]))
            four = measure_fixed(stat="mean" if clock == "wall" else "median", ranks=4)
            if four is not None and (os.cpu_count() or 1) < 4:  # 4 ranks share fewer cores
                measured.update({f"tiny4_{key}": v for key, v in four.items()})
                fields["oversubscribed_wait"] = oversubscribed_wait(tiny, four)
            bw = effective_bandwidth(tiny, Costs(**fields), os.cpu_count() or 1)
            if bw is not None:  # the rate the real code's exchanges get, not the ping-pong's
                fields["net_bandwidth"] = measured["exchange_bandwidth"] = bw
    when = time.strftime("%Y-%m-%d")
    src = (f"measured on {_platform.node()} ({os.cpu_count()} cores, {_platform.processor() or _platform.machine()}), "
           f"{clock} clock, {when}")
    return Costs(**fields, source=src), measured


def describe(costs: Costs, measured: dict) -> str:
    rows = [f"{'constant':<22} {'value':>12}"]
    for key, value in costs.to_dict().items():
        if key == "source":
            continue
        unit = "B/s" if key == "net_bandwidth" else "s"
        rows.append(f"{key:<22} {value:>12.4g} {unit}")
    rows.append(f"({costs.source})")
    return "\n".join(rows) + ("\n" + json.dumps({"raw": measured}) if os.environ.get("DIAPHANE_DEBUG") else "")
