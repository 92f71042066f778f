"""``diaphane animate``: every time step of a series to a PNG sequence or a
video, rendered by processor groups while the next steps are read ahead."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from .._optional import require
from ..errors import SceneError
from .options import build_scene, driver_options, is_series, load_input, run_ranks, telemetry_writer
from .progress import Progress

#: outputs written as a video (anything else is a folder of PNG frames)
VIDEO_SUFFIXES = (".mp4", ".mkv", ".mov", ".webm")


def _steps(args: argparse.Namespace, n_steps: int, start: int) -> list[int]:
    steps = list(range(n_steps))
    if args.steps:
        a, _, b = args.steps.partition(":")
        try:
            steps = steps[int(a or 0):int(b) if b else None]
        except ValueError:
            raise SceneError(f"--steps must look like A:B, got {args.steps!r}") from None
    else:
        steps = steps[start:]
    if not steps:
        raise SceneError(f"--steps {args.steps!r} selects no step of the {n_steps} there are")
    return steps


def _animate_rank(comm, args: argparse.Namespace) -> int:
    from ..drivers import series as ts
    from ..model.paths import camera_path
    series = load_input(args)
    if not is_series(series):
        raise SceneError("animate needs a time series: a 4D file, several files, a glob pattern, or "
                         "--demo time-varying")
    from ..drivers.base import whole_stats
    from ..drivers.groups import series_domain
    vr, hist = comm.bcast(whole_stats(series) if comm.rank == 0 else None, 0)
    domain = series_domain(series, vr, hist)
    scene = build_scene(args, domain)
    steps = _steps(args, series.n_steps, scene.time_step)
    if args.camera_path:
        cams = camera_path(args.camera_path, domain, scene.camera, len(steps))
    elif args.orbit:
        cams = [scene.camera.orbit(args.orbit * i / len(steps), 0.0) for i in range(len(steps))]
    else:
        cams = [scene.camera] * len(steps)
    scenes = [scene.replace(camera=c, time_step=t) for c, t in zip(cams, steps)]
    out = args.output
    video = out.lower().endswith(VIDEO_SUFFIXES)
    write, close = None, None
    bar = Progress("animating", not args.quiet and comm.rank == 0)
    if comm.rank == 0:
        write, close = _video_writer(out, scene.width, scene.height, args.fps) if video else (
            ts.frames_writer(out), None)
        count = [0]
        t_begin = time.perf_counter()

        def write_and_report(t, data, inner=write):
            inner(t, data)
            count[0] += 1
            el = time.perf_counter() - t_begin
            bar.steps(count[0], len(steps), count[0] / el if el > 0 else 0.0)
        write = write_and_report
    groups = args.groups or "1"
    probe = None
    inner = args.parallel or "sort-last"
    if groups == "auto":
        probe = ts.choose_groups(comm, series, scene.camera, scene.transfer_function, scene.width, scene.height,
                                 parallel=inner, method=scene.method, step=scene.step, shading=scene.shading,
                                 early_termination=scene.early_termination, crop=scene.crop,
                                 crop_space=scene.crop_space)
        groups = probe["choice"]
        if comm.rank == 0 and not args.quiet:
            best = next(c for c in probe["candidates"] if c["groups"] == groups)
            print(f"--groups auto: L = {groups} (probe: one step read in {probe['probe_read_step'] * 1e3:.0f} ms, "
                  f"rendered in {probe['probe_render_one_rank'] * 1e3:.0f} ms by one rank and "
                  f"{probe['probe_render_all_ranks'] * 1e3:.0f} ms by {comm.size}; predicted overall "
                  f"{best['predicted_overall']:.2f} s, start-up {best['predicted_startup']:.2f} s, "
                  f"inter-frame {best['predicted_delay'] * 1e3:.0f} ms)")
    args.groups = str(groups)
    opts = driver_options(args, comm, "groups", telemetry_writer(args, comm))
    opts.pop("groups"), opts.pop("inner")
    tel = opts.pop("telemetry")
    try:
        result = ts.render_scenes(comm, series, scenes, groups=int(groups), parallel=inner, write=write,
                                  frame_format="rgb" if video else "png", telemetry=tel, value_range=vr, **opts)
    finally:
        if tel is not None:
            tel.close()
    if comm.rank == 0:
        if close is not None:
            close()
        if bar.enabled:
            sys.stderr.write("\n")
        if not args.quiet:
            sm = result.summary()
            if probe is not None:
                best = next(c for c in probe["candidates"] if c["groups"] == int(groups))
                print(f"predicted overall {best['predicted_overall']:.2f} s, start-up {best['predicted_startup']:.2f} s; "
                      f"measured overall {sm['overall']:.2f} s, start-up {sm['startup_latency']:.2f} s")
            print(f"{out}: {sm['frames']} frames with {comm.size} ranks in {sm['groups']} group(s): overall "
                  f"{sm['overall']:.2f} s, start-up latency {sm['startup_latency']:.2f} s, inter-frame delay "
                  f"mean {sm['mean_delay'] * 1e3:.0f} ms, worst {sm['worst_delay'] * 1e3:.0f} ms")
        if args.json:
            with open(args.json, "w") as fh:
                json.dump({"summary": result.summary(), "probe": probe, "records": result.records,
                           "budget_peak": result.budget_peak}, fh, indent=2)
    return 0


def _video_writer(path: str, width: int, height: int, fps: float):
    imageio_ffmpeg = require("imageio_ffmpeg", f"{path}: writing video (a folder gives PNG frames)")
    import numpy as np
    gen = imageio_ffmpeg.write_frames(path, (width, height), fps=fps, macro_block_size=1)
    gen.send(None)

    def write(t: int, data: bytes) -> None:
        gen.send(np.frombuffer(data, np.uint8).reshape(height, width, 3))

    return write, gen.close


def cmd_animate(args: argparse.Namespace) -> int:
    out = args.output
    if not out.lower().endswith(VIDEO_SUFFIXES):
        if os.path.splitext(out.rstrip("/"))[1] and not os.path.isdir(out):
            raise SceneError(f"{out}: a video is .mp4, .mkv, .mov or .webm; PNG frames go to a folder (a path "
                             f"without an extension)")
        if os.path.exists(out) and not os.path.isdir(out):
            raise SceneError(f"{out}: exists and is not a folder; give a folder for the PNG frames or a video file")
        if os.path.isdir(out) and any(n.startswith("frame_") for n in os.listdir(out)) and not args.overwrite:
            raise SceneError(f"{out}: already holds frame_*.png files; pass --overwrite to replace them")
    elif os.path.exists(out) and not args.overwrite:
        raise SceneError(f"{out}: exists; pass --overwrite to replace it")
    run_ranks(args, _animate_rank)
    return 0
