"""``diaphane bench --transport [--quick] [--input FILE]``: the transport benchmarks.

1. **Codecs** on a real frame sequence: a turning view of a volume (``--input``,
   e.g. the InVesalius head CT; the built-in CT phantom otherwise) and a time
   series (the built-in time-varying field, one step per frame): bytes per
   frame, ratio to raw RGB, compress and decompress milliseconds, per codec and
   image size.  Codecs run frame by frame in turn, so load drift hits all alike.
2. **Through the relay**: a relay throttled to 1000, 100 and 10 Mbit/s, a job
   (``serve --relay``) with and without ``--target-fps``, and a client that
   drags the view (camera messages at 30 Hz, as a mouse does): frames per
   second received while moving and control-to-frame latency (from sending a
   camera message to receiving the first whole frame that reflects it).
3. **The compositing wire** at N = 4 ranks: composite seconds (the slowest
   rank, after a barrier) and bytes sent with float32 pixels and with every
   wire codec, interleaved frame by frame.

Every number is measured in this run; the tables say which machine.
"""

from __future__ import annotations

import asyncio
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

SIZES = ((256, 256), (512, 512))
RATES = (1000.0, 100.0, 10.0)


def _median_ms(xs) -> float:
    return statistics.median(xs) * 1e3 if xs else float("nan")


# -- 1. codecs --------------------------------------------------------------------------

def turning_frames(volume, size, n: int, tf=None) -> list[np.ndarray]:
    """``n`` frames (8-bit RGB over the viewer's background) of a full turn around ``volume``."""
    from .model.camera import Camera
    from .model.scene import Scene
    from .model.transfer import TransferFunction
    from .render import render_scene
    from .view.state import VIEWER_BACKGROUND
    tf = tf or TransferFunction.preset("bone", volume.value_range, "high", 0.4)
    cam = Camera.fit(volume, azimuth=30, elevation=15, aspect=size[0] / size[1])
    return [render_scene(volume, Scene(cam.orbit(360.0 * i / n, 0), tf, *size, background=VIEWER_BACKGROUND))
            .to_uint8(VIEWER_BACKGROUND) for i in range(n)]


def series_frames(series, size, n: int) -> list[np.ndarray]:
    """One frame per time step (a fixed view) of ``series``."""
    from .model.camera import Camera
    from .model.scene import Scene
    from .model.transfer import TransferFunction
    from .model.volume import Volume
    from .render import render_scene
    from .view.state import VIEWER_BACKGROUND
    tf = TransferFunction.preset("viridis", series.value_range(), "ramp", 0.3)
    out = []
    for t in range(min(n, series.n_steps)):
        vol = Volume(series.read_brick(None, t), series.spacing, series.origin)
        cam = Camera.fit(vol, azimuth=30, elevation=15, aspect=size[0] / size[1])
        out.append(render_scene(vol, Scene(cam, tf, *size, background=VIEWER_BACKGROUND))
                   .to_uint8(VIEWER_BACKGROUND))
    return out


def codec_rows(name: str, frames: list[np.ndarray], quality: int = 85) -> list[dict]:
    from .transport.codecs import CODECS, decode, encode
    h, w, _ = frames[0].shape
    acc = {c: {"bytes": [], "enc": [], "dec": []} for c in CODECS}
    for rgb in frames:
        for c in CODECS:
            t0 = time.perf_counter()
            data = encode(c, rgb, quality=quality)
            t1 = time.perf_counter()
            decode(c, data, w, h)
            t2 = time.perf_counter()
            acc[c]["bytes"].append(len(data))
            acc[c]["enc"].append(t1 - t0)
            acc[c]["dec"].append(t2 - t1)
    raw = w * h * 3
    return [{"sequence": name, "codec": c, "width": w, "height": h, "frames": len(frames),
             "lossless": CODECS[c].lossless, "bytes_per_frame": float(np.mean(a["bytes"])),
             "ratio": raw / float(np.mean(a["bytes"])), "compress_ms": _median_ms(a["enc"]),
             "decompress_ms": _median_ms(a["dec"])} for c, a in acc.items()]


# -- 2. through the relay ---------------------------------------------------------------------

class _Proc:
    def __init__(self, cmd, expect: str, env=None) -> None:
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env=env, start_new_session=True)
        self.line = self.p.stdout.readline()
        if not self.line.startswith(expect):
            err = self.p.stderr.read()[-1500:]
            self.stop()
            raise RuntimeError(f"{cmd[3]} did not start: {self.line!r} {err}")

    def stop(self) -> None:
        self.p.terminate()
        try:
            self.p.wait(10)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait(10)
        self.p.stdout.close()
        self.p.stderr.close()


async def drag(port: int, token: str, seconds: float, hz: float = 30.0, warmup: float = 0.7) -> dict:
    """Turn the view for ``seconds`` (camera messages at ``hz``), as a viewer does; what arrived."""
    from ._optional import require
    from .model.camera import Camera
    from .view import protocol
    aiohttp = require("aiohttp", "the relay benchmark")
    async with aiohttp.ClientSession() as session:
        ws = await session.ws_connect(f"http://127.0.0.1:{port}/ws?token={token}", max_msg_size=0)
        info = {}
        while info.get("type") != "info":
            info = json.loads((await ws.receive(timeout=30)).data)
        cam = Camera.from_dict(info["state"]["camera"])
        sent: dict[int, float] = {}
        got: list[tuple] = []

        async def reader():
            pieces: dict[int, int] = {}
            size = 0
            async for m in ws:
                if m.type != aiohttp.WSMsgType.BINARY:
                    continue
                f = protocol.unpack_frame(m.data)
                pieces[f["frame"]] = pieces.get(f["frame"], 0) + 1
                size += len(m.data)
                if pieces[f["frame"]] == f["pieces"]:
                    del pieces[f["frame"]]
                    got.append((time.perf_counter(), f["seq"], f["level"], f["codec"], f["full_w"], size))
                    size = 0

        task = asyncio.ensure_future(reader())
        t0 = time.perf_counter()
        seq = 1000
        while time.perf_counter() - t0 < seconds:
            cam = cam.orbit(2.0, 0.0)
            seq += 1
            sent[seq] = time.perf_counter()
            await ws.send_str(protocol.camera_message(cam, seq))
            await asyncio.sleep(1.0 / hz)
        t_end = time.perf_counter()
        await asyncio.sleep(0.5)
        task.cancel()
        await ws.close()
    moving = [g for g in got if g[2] == 0 and g[1] in sent and t0 + warmup <= g[0] <= t_end]
    lat = [g[0] - sent[g[1]] for g in moving]
    span = t_end - (t0 + warmup)
    codecs = sorted({(g[3], g[4]) for g in moving})
    return {"fps": len(moving) / span if span > 0 else 0.0, "latency_ms": _median_ms(lat),
            "latency_p90_ms": float(np.percentile(lat, 90)) * 1e3 if lat else float("nan"),
            "bytes_per_frame": float(np.mean([g[5] for g in moving])) if moving else 0.0,
            "frames": len(moving), "moving_as": [f"{c} {w}px" for c, w in codecs]}


def relay_rows(input_args: list[str], size, seconds: float, target: float, reps: int = 1) -> list[dict]:
    """Frame rate and latency through a throttled relay, with and without ``--target-fps``."""
    py = [sys.executable, "-m", "diaphane"]
    env = dict(os.environ, RAYON_NUM_THREADS=os.environ.get("RAYON_NUM_THREADS", "2"))
    rows = []
    with tempfile.TemporaryDirectory() as d:
        secret = os.path.join(d, "secret")
        for mbps in RATES:
            relay = _Proc(py + ["relay", "--port", "0", "--secret-file", secret, "--link-mbps", str(mbps), "-q"],
                          "diaphane viewer:", env)
            url = relay.line.split()[2]
            port, token = int(url.split(":")[2].split("/")[0]), url.split("token=")[1]
            try:
                for _ in range(reps):
                    for tgt in (None, target):
                        job = _Proc(py + ["serve", *input_args, "--size", f"{size[0]}x{size[1]}", "--relay",
                                          f"127.0.0.1:{port}", "--secret-file", secret]
                                    + (["--target-fps", str(tgt)] if tgt else []), "diaphane: serving", env)
                        try:
                            r = asyncio.run(drag(port, token, seconds))
                        finally:
                            job.stop()
                        rows.append(dict(r, link_mbps=mbps, target_fps=tgt, width=size[0], height=size[1]))
            finally:
                relay.stop()
    return rows


# -- 3. the compositing wire ----------------------------------------------------------------

def _composite_body(comm, volume, size, reps: int, strategy: str) -> list[dict] | None:
    from .drivers import open_driver
    from .model.camera import Camera
    from .model.scene import Scene
    from .model.transfer import TransferFunction
    from .transport.wire import WIRE_CODECS
    tf = TransferFunction.preset("bone", volume.value_range, "high", 0.4)
    cam = Camera.fit(volume, azimuth=30, elevation=15)
    drivers = {c: open_driver(comm, volume, "sort-last", strategy=strategy, sync=True, wire_codec=c)
               for c in WIRE_CODECS}
    scenes = [Scene(cam.orbit(40.0 * i, 0), tf, *size) for i in range(reps + 1)]
    stats: dict[str, list] = {c: [] for c in drivers}
    for i, sc in enumerate(scenes):
        for c, d in drivers.items():  # interleaved: every codec on every frame
            d.frame(sc)
            rec = d.records[-1]
            if i > 0:  # the first frame builds bricks and macrocells
                stats[c].append((rec["composite"], rec["composite_bytes_sent"]))
    for d in drivers.values():
        d.close()
    everyone = comm.allgather(stats)
    if comm.rank != 0:
        return None
    rows = []
    base = None
    for c in drivers:
        per_frame = list(zip(*[r[c] for r in everyone]))  # frame -> every rank's (seconds, bytes)
        secs = [max(s for s, _ in f) for f in per_frame]
        sent = [sum(b for _, b in f) for f in per_frame]
        row = {"wire_codec": c, "ranks": comm.size, "strategy": strategy, "width": size[0], "height": size[1],
               "frames": len(secs), "composite_ms": _median_ms(secs), "bytes_per_frame": float(np.mean(sent)),
               "lossless": WIRE_CODECS[c].lossless}
        base = base or row
        row["bytes_ratio"] = base["bytes_per_frame"] / row["bytes_per_frame"] if row["bytes_per_frame"] else 0.0
        row["time_ratio"] = row["composite_ms"] / base["composite_ms"] if base["composite_ms"] else 0.0
        rows.append(row)
    return rows


def composite_rows(volume, size, reps: int, strategy: str = "binary-swap", ranks: int = 4) -> list[dict]:
    from .transport import run_threads, world
    comm = world()
    if comm.size > 1:
        return _composite_body(comm, volume, size, reps, strategy) or []
    return run_threads(ranks, _composite_body, volume, size, reps, strategy)[0]


# -- the whole run -----------------------------------------------------------------------------

def run(input_path: str | None = None, quick: bool = False, relay: bool = True) -> dict:
    from . import datasets
    from .io import open_volume
    from .io.series import ArraySeries
    n = 8 if quick else 24
    sizes = SIZES[:1] if quick else SIZES
    if input_path:
        volume = open_volume(input_path)
        vol_name, input_args = os.path.basename(input_path), [input_path]
    else:
        volume = datasets.demo("ct-phantom", 96 if quick else 160)
        vol_name, input_args = volume.name or "ct-phantom", ["--demo", "ct-phantom", "--demo-size",
                                                            str(96 if quick else 160)]
    arr = datasets.time_varying_array(48 if quick else 64, n)
    s = 2.0 / (arr.shape[1] - 1)
    series = ArraySeries(arr, (s, s, s), (-1.0, -1.0, -1.0), name="time-varying")
    codec = []
    for size in sizes:
        codec += codec_rows(f"{vol_name}, turning", turning_frames(volume, size, n))
        codec += codec_rows("time-varying, steps", series_frames(series, size, n))
    out: dict[str, Any] = {"machine": machine(), "quick": quick, "volume": vol_name, "codecs": codec}
    out["composite"] = composite_rows(volume, sizes[-1], 4 if quick else 10)
    if relay:
        out["relay"] = relay_rows(input_args, (384, 384) if quick else (512, 512), 2.5 if quick else 5.0, 15.0,
                                  1 if quick else 2)
    return out


def machine() -> dict:
    return {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
            "load": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def _table(header: list[str], align: str, rows: list[list[str]]) -> list[str]:
    return ["", "| " + " | ".join(header) + " |", "|" + "|".join("---:" if a == "r" else "---" for a in align) + "|"] + \
        ["| " + " | ".join(r) + " |" for r in rows]


def markdown(res: dict) -> str:
    """The tables, as docs/transport.md shows them."""
    lines = [f"Machine: {res['machine']['cpus']} CPUs, load {res['machine']['load']:.1f} at the start; "
             f"{'quick' if res['quick'] else 'full'} run."]
    lines += _table(["frames", "size", "codec", "lossless", "bytes/frame", "ratio", "compress ms", "decompress ms"],
                    "llllrrrr", [[r["sequence"], f"{r['width']}×{r['height']}", r["codec"],
                                  "yes" if r["lossless"] else "no", f"{r['bytes_per_frame']:.0f}", f"{r['ratio']:.1f}",
                                  f"{r['compress_ms']:.2f}", f"{r['decompress_ms']:.2f}"] for r in res["codecs"]])
    if res.get("relay"):
        lines += _table(["link Mbit/s", "--target-fps", "frames/s moving", "latency ms (median / p90)", "bytes/frame",
                         "moving frames as"], "rrrrrl",
                        [[f"{r['link_mbps']:g}", f"{r['target_fps'] or '–'}", f"{r['fps']:.1f}",
                          f"{r['latency_ms']:.0f} / {r['latency_p90_ms']:.0f}", f"{r['bytes_per_frame']:.0f}",
                          ", ".join(r["moving_as"])] for r in res["relay"]])
    if res.get("composite"):
        lines += _table(["wire codec", "N", "strategy", "size", "composite ms", "× float32 time", "bytes/frame",
                         "÷ float32 bytes"], "lrllrrrr",
                        [[r["wire_codec"], str(r["ranks"]), r["strategy"], f"{r['width']}×{r['height']}",
                          f"{r['composite_ms']:.1f}", f"{r['time_ratio']:.2f}", f"{r['bytes_per_frame']:.0f}",
                          f"{r['bytes_ratio']:.2f}"] for r in res["composite"]])
    return "\n".join(lines) + "\n"


__all__ = ["codec_rows", "composite_rows", "drag", "markdown", "relay_rows", "run", "series_frames",
           "turning_frames"]
