"""The GPU backend (wgpu) against the CPU renderer, on whatever adapter there is
(Mesa's lavapipe in CI: a Vulkan device that runs on the CPU).

Mixed CPU/GPU sort-last runs: the GPU decides which brick owns a lattice point in
float32, the CPU in float64, so a point within float32 rounding of a brick face
(about 1e-6 voxel) may be taken by both bricks or by neither: a handful of pixels
may differ by up to one sample's contribution.  Those runs allow 0.1% of the
pixels over the tolerance, all within 2e-2.

Tolerances, and why: the GPU computes rays and lattice points in float32 (the
CPU in float64) and filters through the texture unit, so values differ by a few
float32 ulps: max |difference| <= 2e-4 on premultiplied RGBA for 16- and 32-bit
texels, mean <= 2e-5.  llvmpipe filters r8unorm with 8-bit weights and returns an
8-bit result (within two levels of the uint8 data; up to
1/512 of the value step between texels), so r8unorm gets max <= 1e-2, mean <= 1e-3
(projections colour every pixel by its value, so they show it most).
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

import diaphane
from diaphane.parallel.comm import run_threads
from diaphane.parallel.sortlast import render_sort_last
from diaphane.errors import GpuUnavailable
from diaphane.render import gpu_info, gpu_unavailable_reason

from conftest import interrupted_run, smooth_field
import test_preintegration

if gpu_info() is None:
    pytest.skip(f"no GPU adapter: {gpu_unavailable_reason()}", allow_module_level=True)

W, H = 61, 47
FORMATS = {np.uint8: ["r8unorm", "r32float"], np.uint16: ["r16unorm", "r32float"],
           np.int16: ["r16snorm", "r32float"], np.float32: ["r32float"]}


def tolerance(fmt):
    return (1e-2, 1e-3) if fmt == "r8unorm" else (2e-4, 2e-5)


def volume(dtype, dims=(40, 36, 30)):
    return diaphane.Volume(smooth_field(dims, seed=4, dtype=dtype), spacing=(1.0, 1.2, 0.9), origin=(1, -2, 3))


def tf_for(vol):
    lo, hi = vol.value_range
    w = hi - lo
    return diaphane.TransferFunction(colors=[(lo, 0.1, 0.2, 0.9), (lo + 0.5 * w, 0.9, 0.8, 0.2), (hi, 0.9, 0.1, 0.1)],
                                     opacities=[(lo, 0.0), (lo + 0.3 * w, 0.05), (lo + 0.7 * w, 0.35), (hi, 0.2)],
                                     domain=(lo, hi))


def compare(a, b, fmt, what, bad_pixels=0):
    """Within the tolerance everywhere but ``bad_pixels`` pixels (mixed runs), which
    stay within 2e-2."""
    d = np.abs(a - b)
    mx, mean = tolerance(fmt)
    per_pixel = d.reshape(-1, d.shape[-1]).max(axis=1) if d.ndim == 3 else d.reshape(-1)
    bad = int(np.count_nonzero(per_pixel > mx))
    assert bad <= bad_pixels and d.max() <= (2e-2 if bad_pixels else mx) and d.mean() <= mean, (
        f"{what}: max {d.max():.3g} mean {d.mean():.3g}, {bad} pixels over {mx:g} ({fmt})")


@pytest.mark.parametrize("dtype", list(FORMATS))
@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_every_method_format_and_projection_matches_the_cpu(dtype, projection):
    vol = volume(dtype)
    tf = tf_for(vol)
    cam = diaphane.Camera.fit(vol, 35, 25, projection=projection)
    for fmt in FORMATS[dtype]:
        for method in diaphane.method_names():
            for shading in ((False, True) if method == "composite" else (False,)):
                kw = dict(method=method, shading=shading, early_termination=None)
                a = diaphane.render(vol, cam, tf, W, H, **kw)
                b = diaphane.render(vol, cam, tf, W, H, renderer="gpu", gpu_format=fmt, **kw)
                assert b.stats["renderer"] == "gpu" and b.stats["gpu"]["format"] == fmt
                compare(a.rgba, b.rgba, fmt, f"{method} shading={shading} {projection}")
                if a.scalar is not None:
                    assert np.array_equal(np.isnan(a.scalar), np.isnan(b.scalar))
                    m = ~np.isnan(a.scalar)
                    # llvmpipe filters r8unorm in 8 bits: within two levels of the uint8 data
                    atol = 2.0 if fmt == "r8unorm" else 2e-4 * abs(vol.value_range[1])
                    assert np.allclose(a.scalar[m], b.scalar[m], rtol=2e-4, atol=atol), (fmt, method)


def test_eye_inside_rectangles_crop_and_early_termination():
    vol = volume(np.float32)
    tf = tf_for(vol)
    c = np.array(vol.center)
    inside = diaphane.Camera(tuple(c + [1.5, -2, 0.5]), tuple(c + [-5, 3, -1]), (0, 0, 1), fov=80)
    for cam in (inside, diaphane.Camera.fit(vol, -40, 10)):
        for kw in (dict(early_termination=None), dict(early_termination=0.9, shading=True),
                   dict(rect=(7, 5, 50, 40), early_termination=None),
                   dict(crop=((5, 4, 3), (30, 25, 20)), crop_space="voxel", early_termination=None)):
            a = diaphane.render(vol, cam, tf, W, H, **kw)
            b = diaphane.render(vol, cam, tf, W, H, renderer="gpu", **kw)
            assert a.rgba.shape == b.rgba.shape
            compare(a.rgba, b.rgba, "r32float", str(kw))


def test_bricks_within_a_quarter_of_the_volume():
    """GPU memory budget = a quarter of the volume's texture bytes: the volume is
    rendered in bricks uploaded and evicted as needed, the image is still right
    and the tracked allocations never exceed the budget."""
    vol = volume(np.float32, dims=(96, 90, 84))
    tf = tf_for(vol)
    budget = vol.array.nbytes // 4
    for cam in (diaphane.Camera.fit(vol, 30, 20), diaphane.Camera.fit(vol, 200, -30, projection="orthographic")):
        for method in ("composite", "mip"):
            a = diaphane.render(vol, cam, tf, 64, 48, method=method, early_termination=None)
            b = diaphane.render(vol, cam, tf, 64, 48, method=method, early_termination=None, renderer="gpu",
                                gpu_budget=budget)
            g = b.stats["gpu"]
            assert g["bricks"] > 4 and g["evictions"] > 0, g
            assert g["peak_bytes"] <= budget, g
            compare(a.rgba, b.rgba, "r32float", f"bricked {method}")
    with pytest.raises(diaphane.DiaphaneError, match="budget"):
        diaphane.render(vol, cam, tf, 512, 512, renderer="gpu", gpu_budget=200_000)


def test_gpu_timing_is_honest_and_auto_says_which():
    vol = volume(np.uint16)
    b = diaphane.render(vol, width=32, height=32, renderer="auto")
    assert b.stats["renderer"] == "gpu"
    g = b.stats["gpu"]
    assert g["timed_with"] in ("timestamp queries", "completed fence") and g["gpu_seconds"] > 0
    assert g["samples"] > 0 and b.stats["samples"] == g["samples"]
    with pytest.raises(diaphane.SceneError, match="renderer"):
        diaphane.render(vol, width=8, height=8, renderer="tpu")
    with pytest.raises(diaphane.DiaphaneError, match="cannot use the r16unorm"):
        diaphane.render(volume(np.uint8), width=8, height=8, renderer="gpu", gpu_format="r16unorm")


def test_a_sort_last_run_mixing_a_cpu_rank_and_a_gpu_rank():
    vol = volume(np.float32)
    tf = tf_for(vol)
    cam = diaphane.Camera.fit(vol, 25, 30)
    ref = diaphane.render(vol, cam, tf, W, H, early_termination=None)
    for strategy in ("serial", "radix-k"):
        imgs = run_threads(2, lambda c: render_sort_last(c, vol, cam, tf, W, H, strategy=strategy,
                                                         early_termination=None, renderer={0: "gpu", 1: "cpu"}))
        compare(imgs[0].rgba, ref.rgba, "r32float", f"mixed sort-last {strategy}", bad_pixels=W * H // 1000)
        assert imgs[0].stats["sort_last"]["renderer"] == "gpu"


def test_a_sort_first_run_mixing_cpu_and_gpu_workers():
    from diaphane.drivers import sortfirst as sf
    vol = volume(np.uint16)
    tf = tf_for(vol)
    jobs = [diaphane.Scene(c, tf, W, H, early_termination=None) for c in sf.orbit(diaphane.Camera.fit(vol), 3)]
    out = run_threads(3, sf.render_sort_first, vol, jobs, renderer={1: "gpu", 2: "cpu"}, mode="tiles",
                      tile=(16, 16))
    for img, j in zip(out[0], jobs):
        ref = diaphane.render(vol, j.camera, tf, W, H, early_termination=None)
        compare(img.rgba, ref.rgba, "r16unorm", "mixed sort-first")
    assert out[1]["tasks"] > 0 and out[2]["tasks"] > 0


def test_no_adapter_gives_a_clear_message(tmp_path):
    env = dict(os.environ, VK_ICD_FILENAMES=str(tmp_path / "none.json"), VK_DRIVER_FILES=str(tmp_path / "none.json"),
               WGPU_BACKEND="vulkan")
    code = ("from diaphane.render import gpu_info, gpu_unavailable_reason; print(gpu_info() is None); "
            "print(gpu_unavailable_reason())")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 0, p.stderr
    first, reason = p.stdout.splitlines()[:2]
    assert first == "True" and "adapter" in reason
    p = subprocess.run([sys.executable, "-m", "diaphane", "render", "--demo", "ml", "--demo-size", "16", "-o",
                        str(tmp_path / "x.png"), "--renderer", "gpu"], capture_output=True, text=True, env=env,
                       timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "adapter" in p.stderr, p.stderr


def test_sort_last_weights_follow_the_measured_speed_of_each_rank():
    """After a few frames, rebalance() gives each rank a brick in proportion to
    its speed: here the software GPU is the slower rank, so it gets less."""
    from diaphane.parallel.sortlast import SortLastRenderer
    vol = volume(np.float32, dims=(64, 60, 56))
    tf = tf_for(vol)
    cam = diaphane.Camera.fit(vol, 25, 30)
    ref = diaphane.render(vol, cam, tf, 96, 80, early_termination=None)

    def body(comm):
        r = SortLastRenderer(comm, vol, renderer="gpu" if comm.rank == 0 else "cpu")
        for _ in range(3):
            r.render(cam, tf, 96, 80, early_termination=None)
        speeds = comm.allgather(r.records[-1]["brick_voxels"] / r.records[-1]["render"])
        weights = r.rebalance()
        img = r.render(cam, tf, 96, 80, early_termination=None)
        return speeds, weights, img, r.records[-1]["brick_voxels"]

    out = run_threads(2, body)
    speeds, weights, img, _ = out[0]
    slow, fast = (0, 1) if speeds[0] < speeds[1] else (1, 0)
    assert weights[slow] < weights[fast]
    assert out[slow][3] < out[fast][3], "the faster rank holds the larger brick"
    compare(img.rgba, ref.rgba, "r32float", "after rebalancing", bad_pixels=96 * 80 // 1000)


# -- the frame loop: buffers kept, bounding rectangle read back, three timings -------------

def test_frame_buffers_are_reused_and_only_the_bounding_rectangle_is_read():
    vol = volume(np.float32)
    tf = tf_for(vol)
    far = diaphane.Camera.fit(vol, 30, 20).zoom(0.3)  # the volume covers a small part of the image
    seen = []
    for cam in (far, far.orbit(20, 5), far.orbit(40, 10)):
        a = diaphane.render(vol, cam, tf, 96, 80, early_termination=None)
        b = diaphane.render(vol, cam, tf, 96, 80, early_termination=None, renderer="gpu")
        compare(a.rgba, b.rgba, "r32float", "zoomed out")
        assert b.bbox == a.bbox and b.bbox[2] - b.bbox[0] < 96
        g = b.stats["gpu"]
        assert g["upload_seconds"] >= 0 and g["dispatch_seconds"] > 0 and g["readback_seconds"] > 0, g
        seen.append(g["frame_allocations"])
    # the first frame of a size allocates; frames of the same size after it do not
    assert seen[1] == seen[0] and seen[2] == seen[0], seen
    b = diaphane.render(vol, far, tf, 200, 160, early_termination=None, renderer="gpu")
    assert b.stats["gpu"]["frame_allocations"] > seen[0]
    assert b.stats["gpu"]["uploads"] == 0, "the volume stays on the device from frame to frame"


def test_an_empty_view_and_a_view_along_the_memory_order():
    """Nothing in view: nothing read back, an empty image.  A camera whose image
    y runs along x in memory (the ray caster then lays its invocations along the
    image's y): the same image as the CPU's."""
    vol = volume(np.uint16)
    tf = tf_for(vol)
    c = np.array(vol.center)
    away = diaphane.Camera(tuple(c + [0, 0, 80]), tuple(c + [0, 0, 200]), (0, 1, 0))
    b = diaphane.render(vol, away, tf, 40, 30, renderer="gpu")
    assert b.bbox is None and not b.rgba.any() and b.stats["samples"] == 0
    along_x = diaphane.Camera(tuple(c + [0, -8, 70]), tuple(c), (1, 0, 0), fov=40)
    for method in ("composite", "mip"):
        a = diaphane.render(vol, along_x, tf, W, H, method=method, early_termination=None)
        b = diaphane.render(vol, along_x, tf, W, H, method=method, early_termination=None, renderer="gpu")
        compare(a.rgba, b.rgba, "r16unorm", f"view along x, {method}")


def test_ctrl_c_stops_a_bricked_gpu_render_between_passes():
    """Four bricks, one resident at a time (a budget of 12 MiB: the frame's
    buffers and one brick), a render of several seconds: Ctrl-C ends it at the
    next pass."""
    code = ("import diaphane, time, sys\n"
            "vol = diaphane.datasets.marschner_lobb(128)\n"
            "budget = 12 << 20\n"
            "diaphane.render(vol, width=16, height=16, renderer='gpu', gpu_budget=budget)\n"
            "print('ready', flush=True)\n"
            "t = time.time()\n"
            "try:\n"
            "    img = diaphane.render(vol, width=512, height=512, step=0.05, early_termination=None,\n"
            "                          renderer='gpu', gpu_budget=budget)\n"
            "    print('finished', time.time() - t, img.stats['gpu']['passes'])\n"
            "except KeyboardInterrupt:\n"
            "    print('interrupted', time.time() - t)\n")
    out = interrupted_run(code, 1.0)
    assert out.startswith("interrupted"), out


# -- several GPUs per node ---------------------------------------------------------------

def test_gpu_device_by_number_or_by_local_rank(tmp_path):
    from diaphane.render.gpu_device import adapters, local_rank, resolve_gpu_device
    n = len(adapters())
    assert n >= 1 and resolve_gpu_device(None) is None and resolve_gpu_device("0") == 0
    assert run_threads(3, local_rank) == [0, 1, 2], "ranks on one host count 0, 1, 2"
    assert run_threads(3, lambda c: resolve_gpu_device("auto", c)) == [r % n for r in range(3)]
    with pytest.raises(GpuUnavailable, match=f"--gpu-device {n}: there are {n}"):
        resolve_gpu_device(n)
    with pytest.raises(diaphane.SceneError, match="auto or an adapter number"):
        resolve_gpu_device("first")
    vol = volume(np.float32)
    b = diaphane.render(vol, width=24, height=20, renderer="gpu", gpu_device="auto")
    assert b.stats["gpu"]["device"] == 0
    out = tmp_path / "x.png"
    p = subprocess.run([sys.executable, "-m", "diaphane", "render", "--demo", "ml", "--demo-size", "16", "-o", str(out),
                        "--renderer", "gpu", "--gpu-device", "auto", "--ranks", "2"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0 and out.exists(), p.stderr
    p = subprocess.run([sys.executable, "-m", "diaphane", "render", "--demo", "ml", "--demo-size", "16", "-o", str(out),
                        "--renderer", "gpu", "--gpu-device", str(n)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr and f"--gpu-device {n}" in p.stderr, p.stderr


# -- gpu-slices: view-aligned texture slicing --------------------------------------------

def test_slices_orthographic_sample_the_ray_casters_lattice():
    """Orthographic planes at depths j·dt from the plane through the eye are the
    ray lattice itself: slicing gives the ray caster's image (early termination
    off), every method."""
    vol = volume(np.float32)
    tf = tf_for(vol)
    cam = diaphane.Camera.fit(vol, 35, 25, projection="orthographic")
    for method in diaphane.method_names():
        for shading in ((False, True) if method == "composite" else (False,)):
            a = diaphane.render(vol, cam, tf, W, H, method=method, shading=shading, early_termination=None)
            b = diaphane.render(vol, cam, tf, W, H, method=method, shading=shading, renderer="gpu-slices")
            assert b.stats["renderer"] == "gpu-slices"
            compare(a.rgba, b.rgba, "r32float", f"slices {method} shading={shading}")


def _psnr(a, b):
    a8 = np.clip(np.rint(a[..., :3] * 255), 0, 255)
    b8 = np.clip(np.rint(b[..., :3] * 255), 0, 255)
    mse = np.mean((a8 - b8) ** 2)
    return np.inf if mse == 0 else 10 * np.log10(255 ** 2 / mse)


def test_slices_perspective_near_ray_casting_and_seam_free_in_bricks():
    """Perspective planes are not the rays' lattice: slicing is judged against a
    fine reference (step 0.05) next to ray casting at the same step, and must come
    within 3 dB of it.  Bricks (a budget of half the volume) draw the
    planes of one global set: the image is the unbricked one to float rounding
    (texture coordinates are relative to each brick; measured 5e-7), no seam; a
    sort-last run over two ranks composites to it likewise."""
    vol = volume(np.float32, dims=(64, 60, 56))
    tf = tf_for(vol)
    cam = diaphane.Camera.fit(vol, 30, 20)
    ref = diaphane.render(vol, cam, tf, 80, 64, step=0.05, early_termination=None)
    ray = diaphane.render(vol, cam, tf, 80, 64, early_termination=None, renderer="gpu")
    sl = diaphane.render(vol, cam, tf, 80, 64, renderer="gpu-slices")
    assert _psnr(sl.rgba, ref.rgba) >= _psnr(ray.rgba, ref.rgba) - 3.0
    budget = vol.array.nbytes // 2
    bricked = diaphane.render(vol, cam, tf, 80, 64, renderer="gpu-slices", gpu_budget=budget)
    assert bricked.stats["gpu"]["bricks"] > 4 and bricked.stats["gpu"]["peak_bytes"] <= budget
    assert np.abs(bricked.rgba - sl.rgba).max() <= 1e-5
    imgs = run_threads(2, lambda c: render_sort_last(c, vol, cam, tf, 80, 64, renderer="gpu-slices"))
    assert np.abs(imgs[0].rgba - sl.rgba).max() <= 1e-5


def test_jitter_offsets_are_the_cpus():
    """jitter=True shifts each ray's lattice by the same per-pixel hash on the GPU
    as on the CPU (DESIGN §6): the jittered images agree within the GPU
    tolerance, in a sub-rectangle and with bricks too, while jitter visibly
    changes the image; gpu-slices refuses it with a reason."""
    vol = volume(np.float32)
    tf = tf_for(vol)
    for cam in (diaphane.Camera.fit(vol, 30, 20), diaphane.Camera.fit(vol, 200, -30, projection="orthographic")):
        for kw in (dict(early_termination=None), dict(early_termination=None, shading=True),
                   dict(rect=(7, 5, 50, 40), early_termination=None)):
            a = diaphane.render(vol, cam, tf, W, H, step=1.5, jitter=True, **kw)
            b = diaphane.render(vol, cam, tf, W, H, step=1.5, jitter=True, renderer="gpu", **kw)
            compare(a.rgba, b.rgba, "r32float", f"jitter {kw}")
            plain = diaphane.render(vol, cam, tf, W, H, step=1.5, renderer="gpu", **kw)
            assert np.abs(plain.rgba - b.rgba).max() > 20 * tolerance("r32float")[0], "jitter changed nothing"
    vol = volume(np.float32, dims=(96, 90, 84))
    tf = tf_for(vol)
    bricked = diaphane.render(vol, cam, tf, W, H, step=1.5, jitter=True, renderer="gpu", early_termination=None,
                              gpu_budget=vol.array.nbytes // 4)
    assert bricked.stats["gpu"]["bricks"] > 1
    whole = diaphane.render(vol, cam, tf, W, H, step=1.5, jitter=True, early_termination=None)
    compare(whole.rgba, bricked.rgba, "r32float", "jitter, bricks")
    with pytest.raises(diaphane.SceneError, match="gpu-slices"):
        diaphane.render(vol, cam, tf, W, H, jitter=True, renderer="gpu-slices")


def test_clip_planes_match_the_cpu():
    """Clip planes (DESIGN §6) on the GPU: the ray caster trims each ray's lattice
    range per plane as the CPU does (an estimate from the slope corrected on the
    lattice points themselves), the slicer discards fragments whose point a plane
    cuts away, so both give the CPU's clipped image: whole, in a sub-rectangle,
    shaded, jittered, oriented, in bricks and in a sort-last run mixing a CPU and
    a GPU rank.  The GPU decides a point in float32, the CPU in float64, so a
    lattice point within float32 rounding of a plane (about 1e-6 voxel) may be
    kept by one and cut by the other: as for brick faces, 0.1% of the pixels may
    differ, within 2e-2."""
    vol = volume(np.float32)
    tf = tf_for(vol)
    c = np.array(vol.center)
    planes = [(tuple(c), (1.0, 0.3, -0.2)), (tuple(c + [0, 5, 0]), (0.0, -1.0, 0.1))]
    bad = W * H // 1000
    for cam in (diaphane.Camera.fit(vol, 35, 25), diaphane.Camera.fit(vol, 200, -30, projection="orthographic")):
        for kw in (dict(early_termination=None), dict(early_termination=0.9, shading=True),
                   dict(method="maximum"), dict(method="average", rect=(7, 5, 50, 40)),
                   dict(early_termination=None, jitter=True, step=1.5)):
            a = diaphane.render(vol, cam, tf, W, H, clip_planes=planes, **kw)
            b = diaphane.render(vol, cam, tf, W, H, clip_planes=planes, renderer="gpu", **kw)
            compare(a.rgba, b.rgba, "r32float", f"clip planes {kw}", bad_pixels=bad)
            whole = diaphane.render(vol, cam, tf, W, H, renderer="gpu", **kw)
            assert np.abs(whole.rgba - b.rgba).max() > 0.1, "the planes cut nothing away"
    # one plane parallel to the rays of an orthographic view, one cutting everything
    ortho = diaphane.Camera.fit(vol, 0, 0, projection="orthographic")
    side = [(tuple(c), tuple(ortho.basis()[1]))]  # normal along the image's right: parallel to every ray
    for pl in (side, [(tuple(c + [100, 0, 0]), (1.0, 0.0, 0.0))]):
        a = diaphane.render(vol, ortho, tf, W, H, clip_planes=pl, early_termination=None)
        b = diaphane.render(vol, ortho, tf, W, H, clip_planes=pl, early_termination=None, renderer="gpu")
        compare(a.rgba, b.rgba, "r32float", f"clip plane {pl}", bad_pixels=bad)
    assert b.rgba.max() == 0.0
    # the slicer samples the ray caster's lattice in orthographic views
    cam = diaphane.Camera.fit(vol, 35, 25, projection="orthographic")
    a = diaphane.render(vol, cam, tf, W, H, clip_planes=planes, early_termination=None)
    s = diaphane.render(vol, cam, tf, W, H, clip_planes=planes, renderer="gpu-slices")
    compare(a.rgba, s.rgba, "r32float", "clip planes, slices", bad_pixels=bad)
    # a rotated volume: the planes are carried into its index frame like the rays
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    turned = diaphane.Volume(vol.array, spacing=vol.spacing, origin=vol.origin, direction=rot)
    cam = diaphane.Camera.fit(turned, 60, 15)
    pl = [(tuple(np.array(turned.center)), (0.2, 1.0, 0.4))]
    a = diaphane.render(turned, cam, tf, W, H, clip_planes=pl, early_termination=None)
    b = diaphane.render(turned, cam, tf, W, H, clip_planes=pl, early_termination=None, renderer="gpu")
    compare(a.rgba, b.rgba, "r32float", "clip planes, rotated volume", bad_pixels=bad)
    # bricks and a mixed sort-last run
    big = volume(np.float32, dims=(96, 90, 84))
    tf = tf_for(big)
    c = np.array(big.center)
    planes = [(tuple(c), (1.0, 0.3, -0.2))]
    cam = diaphane.Camera.fit(big, 30, 20)
    a = diaphane.render(big, cam, tf, W, H, clip_planes=planes, early_termination=None)
    b = diaphane.render(big, cam, tf, W, H, clip_planes=planes, early_termination=None, renderer="gpu",
                        gpu_budget=big.array.nbytes // 4)
    assert b.stats["gpu"]["bricks"] > 4
    compare(a.rgba, b.rgba, "r32float", "clip planes, bricks", bad_pixels=bad)
    imgs = run_threads(2, lambda comm: render_sort_last(comm, big, cam, tf, W, H, clip_planes=planes,
                                                        early_termination=None, renderer={0: "gpu", 1: "cpu"}))
    compare(imgs[0].rgba, a.rgba, "r32float", "clip planes, mixed sort-last", bad_pixels=bad)
    with pytest.raises(diaphane.SceneError, match="normal is zero"):
        diaphane.render(big, cam, tf, W, H, clip_planes=[((0, 0, 0), (0, 0, 0))], renderer="gpu")


@pytest.mark.filterwarnings("ignore:.*NaN voxels")
def test_nan_voxels_are_transparent_as_on_the_cpu():
    """A NaN voxel makes its cells transparent (DESIGN §2) on the GPU too: the
    shader tests NaN by its bits, since compilers may fold `v != v` away
    (lavapipe did, and NaN samples were composited as the domain's low end).
    The transfer function is opaque at the low end so that a NaN taken for a
    value shows; every method, and the slicer on the ray caster's lattice."""
    a = np.linspace(0, 1, 24 * 20 * 16, dtype=np.float32).reshape(16, 20, 24)
    a[6:9, 8:12, 10:14] = np.nan
    a[0, 0, :] = np.nan
    vol = diaphane.Volume(a, spacing=(1.0, 1.1, 0.9))
    tf = diaphane.TransferFunction(colors=[(0, 1, 0, 0), (1, 0, 0, 1)], opacities=[(0, 0.6), (0.5, 0.0), (1, 0.0)])
    for cam in (diaphane.Camera.fit(vol, 30, 20), diaphane.Camera.fit(vol, -50, 10, projection="orthographic")):
        for method in diaphane.method_names():
            c = diaphane.render(vol, cam, tf, W, H, method=method, early_termination=None)
            g = diaphane.render(vol, cam, tf, W, H, method=method, early_termination=None, renderer="gpu")
            compare(c.rgba, g.rgba, "r32float", f"NaN voxels, {method}")
            if c.scalar is not None:
                assert np.array_equal(np.isnan(c.scalar), np.isnan(g.scalar)), method
    c = diaphane.render(vol, cam, tf, W, H, early_termination=None)
    s = diaphane.render(vol, cam, tf, W, H, renderer="gpu-slices")
    compare(c.rgba, s.rgba, "r32float", "NaN voxels, slices")


def test_pre_integration_matches_the_cpu():
    """preintegrated=True on the GPU ray caster (DESIGN §6, the CPU's walk):
    segments [p_k, p_k+1] from the same baked table (uploaded after the 1D
    table, with its non-zero counts for the transparency test), the back sample
    read from ⌈step⌉ + 1 ghost planes, the domain's faces cutting the first
    and last segments, a jump resuming one point early.  The CPU's image within
    the GPU tolerance: views, shading, steps, jitter, skipping off, a
    sub-rectangle, bricks within a budget and a mixed sort-last run;
    gpu-slices refuses it."""
    vol = volume(np.float32)
    tf = tf_for(vol)
    for cam in (diaphane.Camera.fit(vol, 35, 25), diaphane.Camera.fit(vol, 200, -30, projection="orthographic")):
        for kw in (dict(), dict(shading=True), dict(step=1.5), dict(step=0.5, jitter=True),
                   dict(skipping=False), dict(rect=(7, 5, 50, 40), early_termination=0.9)):
            kw = {"early_termination": None, **kw}
            a = diaphane.render(vol, cam, tf, W, H, preintegrated=True, **kw)
            b = diaphane.render(vol, cam, tf, W, H, preintegrated=True, renderer="gpu", **kw)
            compare(a.rgba, b.rgba, "r32float", f"preintegrated {kw}")
            plain = diaphane.render(vol, cam, tf, W, H, renderer="gpu", **kw)
            assert np.abs(plain.rgba - b.rgba).max() > 20 * tolerance("r32float")[0], "pre-integration changed nothing"
    # thin plates: segments cut into pieces where the field bends
    plates, ptf = test_preintegration.thin_plates()
    for cam in (diaphane.Camera.fit(plates, 30, 25), diaphane.Camera.fit(plates, 75, -40)):
        for kw in (dict(), dict(shading=True)):
            a = diaphane.render(plates, cam, ptf, W, H, preintegrated=True, early_termination=None, **kw)
            b = diaphane.render(plates, cam, ptf, W, H, preintegrated=True, early_termination=None, renderer="gpu",
                                **kw)
            compare(a.rgba, b.rgba, "r32float", f"preintegrated thin plates {kw}")
    big = volume(np.float32, dims=(96, 90, 84))
    tf = tf_for(big)
    cam = diaphane.Camera.fit(big, 30, 20)
    a = diaphane.render(big, cam, tf, W, H, preintegrated=True, early_termination=None)
    # the 256² pre-integrated table takes 1 MiB of the budget
    b = diaphane.render(big, cam, tf, W, H, preintegrated=True, early_termination=None, renderer="gpu",
                        gpu_budget=big.array.nbytes // 2 + (1 << 20))
    assert b.stats["gpu"]["bricks"] > 2 and b.stats["gpu"]["peak_bytes"] <= big.array.nbytes // 2 + (1 << 20)
    compare(a.rgba, b.rgba, "r32float", "preintegrated, bricks")
    imgs = run_threads(2, lambda comm: render_sort_last(comm, big, cam, tf, W, H, preintegrated=True,
                                                        early_termination=None, renderer={0: "gpu", 1: "cpu"}))
    compare(imgs[0].rgba, a.rgba, "r32float", "preintegrated, mixed sort-last", bad_pixels=W * H // 1000)
    with pytest.raises(diaphane.SceneError, match="gpu-slices"):
        diaphane.render(big, cam, tf, W, H, preintegrated=True, renderer="gpu-slices")
    with pytest.raises(diaphane.DiaphaneError, match="composite"):
        diaphane.render(big, cam, tf, W, H, preintegrated=True, method="mip", renderer="gpu")
