"""``diaphane render``: one frame to a PNG, in any mode."""

from __future__ import annotations

import argparse
import math
import time
import warnings

from ..errors import SceneError
from ..model.channels import ChannelTransfer
from .options import build_scene, channel_transfer, check_output, load_input, open_for, run_ranks
from .progress import Progress


def cmd_render(args: argparse.Namespace) -> int:
    out = check_output(args.output, args)
    if args.save_scene:
        args.save_scene = check_output(args.save_scene, args, ".json", "the scene")
        if args.save_scene == out:
            raise SceneError(f"{args.save_scene}: the scene and the image cannot be the same file")
    args.balance_default = "static"  # one frame: nothing to learn from
    run_ranks(args, _render_rank, out)
    return 0


def _render_rank(comm, args: argparse.Namespace, out: str) -> int:
    t0 = time.perf_counter()
    source = load_input(args)
    driver = open_for(args, comm, source)
    bar = Progress("rendering", not args.quiet and driver.mode == "single")
    if driver.mode == "single":
        driver.progress = bar
    try:
        scene = build_scene(args, driver.domain)
        if getattr(args, "channel_tf", None):
            scene = scene.replace(transfer_function=channel_transfer(args, source))
        elif getattr(args, "labels", None):  # the volume's transfer function, the labels' palette
            scene = scene.replace(transfer_function=ChannelTransfer([scene.transfer_function, None]))
        if args.renderer == "auto" and not args.quiet and comm.rank == 0:
            _say_renderer(scene.renderer)
        try:
            img = driver.frame(scene)
        finally:
            bar.close()
    finally:
        driver.close()
        if driver.telemetry is not None:
            driver.telemetry.close()
    if img is None:
        return 0
    img.save(out, background=scene.background)
    if not args.quiet and not (img.rgba[..., 3] > 0).any():
        warnings.warn(_empty_image(out, scene, driver))
    if args.save_scene:
        scene.save(args.save_scene)
    if not args.quiet:
        print(_summary(out, img, scene, driver, time.perf_counter() - t0, args))
    return 0


def _empty_image(out: str, scene, driver) -> str:
    """Why a written image may show nothing, for the warning."""
    why = []
    vr = getattr(driver.domain, "value_range", None)
    vr = vr() if callable(vr) else vr
    tf = scene.transfer_function
    if vr is not None and all(map(math.isfinite, vr)):
        lo, hi = vr
        if lo == hi:
            why.append(f"the volume is constant ({lo:g})")
        dom = getattr(tf, "domain", None)
        if dom is not None and lo != hi and (dom[1] < lo or dom[0] > hi):
            why.append(f"the transfer function's domain {dom[0]:g}..{dom[1]:g} misses the data's {lo:g}..{hi:g}")
    if scene.crop is not None or scene.clip_planes:
        why.append("the crop or the clip planes may remove everything")
    hint = "; ".join(why) if why else "no sample had opacity under the transfer function, or the view misses the volume"
    return f"{out}: the image is empty ({hint})"


def _say_renderer(name: str) -> None:
    from ..render import gpu_info
    g = gpu_info() if name.startswith("gpu") else None
    print(f"renderer: {'gpu: ' + g['name'] + ' (' + g['backend'] + ', ' + g['device_type'] + ')' if g else 'cpu'}")


def _summary(out: str, img, scene, driver, elapsed: float, args) -> str:
    what = f"{out}: {img.width}x{img.height} {scene.method} of {driver.domain.name or 'the volume'}"
    st = img.stats
    if driver.mode == "sort-last":
        rec = st["sort_last"]
        return (f"{what} on {driver.comm.size} ranks ({st['strategy']}) in {elapsed * 1e3:.0f} ms "
                f"(rank 0: render {rec['render'] * 1e3:.0f} ms, composite {rec['composite'] * 1e3:.0f} ms, "
                f"gather {rec['gather'] * 1e3:.0f} ms)")
    if driver.mode == "sort-first":
        return f"{what} on {driver.comm.size} ranks (sort-first, {args.scheme}, {args.mode}) in {elapsed * 1e3:.0f} ms"
    rate = st["samples"] / st["seconds"] / 1e6 if st.get("seconds") else float("nan")
    gpu = ""
    if "gpu" in st:
        g = st["gpu"]
        gpu = (f"GPU: upload {g['upload_seconds'] * 1e3:.1f} ms, dispatch {g['dispatch_seconds'] * 1e3:.1f} ms "
               f"({g['timed_with']}), readback {g['readback_seconds'] * 1e3:.1f} ms; "
               f"{g['bricks']} brick(s) as {g['format']} on device {g['device']}\n")
    if st.get("cycles"):
        gpu += f"visibility cycles: {st['cycles']} ({st['cycle_cells']} cells), drawn in per-pixel depth order\n"
    return (f"{gpu}{what} in {elapsed * 1e3:.0f} ms (render {st['seconds'] * 1e3:.0f} ms, "
            f"{st['samples'] / 1e6:.1f} M samples, {rate:.0f} M samples/s)")
