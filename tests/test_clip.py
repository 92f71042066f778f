"""Clip planes (DESIGN §6): a sample is kept when it lies on the non-negative
side of every plane.  Checked against the independent reference renderer, against
a closed form (a plane through a sphere of known radius: the covered pixels are a
half disk), parallel == serial in sort-last and sort-first at N = 3, and in the
scene file, the API and the command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import diaphane
from diaphane.drivers import open_driver
from diaphane.errors import SceneError
from diaphane.transport import run_threads

sys.path.insert(0, str(Path(__file__).resolve().parent))
import reference as ref  # noqa: E402

R = 5.0                     # the sphere's radius in world units
N = 16                      # voxels per side
SPACING = (1.0, 1.0, 1.0)
ORIGIN = (-7.5, -7.5, -7.5)  # the sphere's centre is the world origin


def sphere_array() -> np.ndarray:
    """Signed distance to the sphere's surface, positive inside, indexed [z, y, x]."""
    c = np.arange(N) + ORIGIN[0]
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    return (R - np.sqrt(x * x + y * y + z * z)).astype(np.float32)


def opaque_inside():
    """Transparent outside the sphere, nearly opaque just inside it."""
    return diaphane.TransferFunction([(-8.0, 0.9, 0.5, 0.2), (5.0, 0.2, 0.6, 0.9)],
                                     [(-8.0, 0.0), (0.0, 0.0), (0.05, 0.95), (5.0, 0.95)], (-8.0, 5.0))


def test_a_plane_through_a_sphere_leaves_a_half_disk():
    vol = diaphane.Volume(sphere_array(), SPACING, ORIGIN)
    W = H = 48
    view = 16.0
    cam = diaphane.Camera((0, 0, 30), (0, 0, 0), (0, 1, 0), projection="orthographic", view_height=view)
    plane = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))           # keeps x >= 0
    img = diaphane.render(vol, cam, opaque_inside(), W, H, step=0.25, early_termination=None, clip_planes=[plane])
    full = diaphane.render(vol, cam, opaque_inside(), W, H, step=0.25, early_termination=None)
    # pixel centres in world units: right = view dir x up = -z x y = +x; row 0 is the top (+y)
    px = (np.arange(W) + 0.5) / W * view - view / 2
    py = view / 2 - (np.arange(H) + 0.5) / H * view
    x, y = np.meshgrid(px, py)
    r = np.hypot(x, y)
    margin = 0.6  # pixels whose centre is within a voxel step of an edge may go either way
    certain = (np.abs(r - R) > margin) & (np.abs(x) > margin)
    covered = img.rgba[..., 3] > 0.5
    expected = (r < R) & (x >= 0)
    assert np.count_nonzero(expected & certain) > 200
    assert np.array_equal(covered[certain], expected[certain]), "the kept half of the disk differs"
    # the cut half is empty, the other half is the unclipped image
    assert img.rgba[x < -margin].max() == 0.0
    np.testing.assert_array_equal(img.rgba[x > margin], full.rgba[x > margin])


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_oblique_planes_match_the_reference(projection):
    arr = sphere_array()
    vol = diaphane.Volume(arr, SPACING, ORIGIN)
    planes = [((0.3, -0.7, 0.2), (0.6, 0.3, -0.45)), ((-0.4, 0.1, 1.1), (-0.2, 0.15, -1.0))]
    pos, focal, up = (17.0, -20.0, 9.5), (0.3, -0.2, 0.15), (0.1, 0.2, 1.0)
    if projection == "perspective":
        cam = diaphane.Camera(pos, focal, up, fov=30.0)
        rcam = ref.RefCamera(pos, focal, up, fov=30.0)
    else:
        cam = diaphane.Camera(pos, focal, up, projection="orthographic", view_height=14.0)
        rcam = ref.RefCamera(pos, focal, up, projection="orthographic", view_height=14.0)
    tf = opaque_inside()
    img = diaphane.render(vol, cam, tf, 31, 23, early_termination=None, clip_planes=planes)
    expected = ref.render(arr, SPACING, ORIGIN, rcam, ref.RefTransferFunction(tf.colors, tf.opacities, tf.domain),
                          31, 23, clip_planes=planes)
    unclipped = ref.render(arr, SPACING, ORIGIN, rcam, ref.RefTransferFunction(tf.colors, tf.opacities, tf.domain),
                           31, 23)
    assert np.abs(expected.rgba - unclipped.rgba).max() > 0.5, "the planes must cut something visible"
    assert np.abs(img.rgba - expected.rgba).max() <= 2e-5


def split_scenes(vol):
    """Views and planes that cut through the bricks of a 3-way split, including an
    orthographic view along an axis whose rays lie in brick faces."""
    tf = diaphane.TransferFunction.preset("viridis", vol.value_range, "bands", 0.5)
    c = vol.center
    axis_cam = diaphane.Camera((c[0], c[1] - 5, c[2]), c, (0, 0, 1), projection="orthographic", view_height=2.4)
    planes_a = [(c, (1.0, 0.2, -0.3))]
    planes_b = [((c[0] + 0.11, c[1], c[2]), (-1.0, 0.0, 0.0)), ((c[0], c[1], c[2] - 0.3), (0.1, 0.3, 1.0))]
    return [diaphane.Scene(diaphane.Camera.fit(vol, 30, 20), tf, 48, 40, early_termination=None, clip_planes=planes_a),
            diaphane.Scene(diaphane.Camera.fit(vol, -60, 35), tf, 48, 40, early_termination=None,
                           clip_planes=planes_b, shading=True),
            diaphane.Scene(axis_cam, tf, 48, 40, early_termination=None, clip_planes=planes_b)]


@pytest.mark.parametrize("mode", ["sort-last", "sort-first"])
def test_parallel_equals_serial_with_clip_planes(mode):
    vol = diaphane.datasets.marschner_lobb(40)
    scenes = split_scenes(vol)

    def body(comm):
        with open_driver(comm, vol, mode) as d:
            return d.frames(scenes)
    images = run_threads(3, body)[0]
    for s, img in zip(scenes, images):
        serial = diaphane.render(vol, scene=s)
        unclipped = diaphane.render(vol, scene=s.replace(clip_planes=()))
        assert np.abs(serial.rgba - unclipped.rgba).max() > 0.1, "the planes must change the image"
        assert np.abs(img.rgba - serial.rgba).max() <= 1e-5, mode


def test_a_plane_that_keeps_everything_changes_no_bit():
    vol = diaphane.datasets.marschner_lobb(24)
    (lo, hi) = vol.bounds
    s = diaphane.Scene(diaphane.Camera.fit(vol, 30, 20), None, 40, 32, early_termination=None)
    keep_all = s.replace(clip_planes=[((lo[0] - 1, 0, 0), (1, 0, 0)), ((0, 0, hi[2] + 1), (0, 0, -1))])
    np.testing.assert_array_equal(diaphane.render(vol, scene=s).rgba, diaphane.render(vol, scene=keep_all).rgba)
    cut_all = s.replace(clip_planes=[((hi[0] + 1, 0, 0), (1, 0, 0))])
    assert diaphane.render(vol, scene=cut_all).rgba.max() == 0.0


@pytest.mark.parametrize("shading", [False, True])
def test_a_crop_is_six_axis_planes(shading):
    # DESIGN §6: the crop box is the special case of six axis planes, the
    # same per-sample rule, so the images are the same bit for bit
    vol = diaphane.datasets.marschner_lobb(24)
    (lo, hi) = vol.bounds
    box_lo = tuple(l + 0.31 * (h - l) for l, h in zip(lo, hi))
    box_hi = tuple(l + 0.83 * (h - l) for l, h in zip(lo, hi))
    planes = [(box_lo, tuple(float(a == i) for a in range(3))) for i in range(3)]
    planes += [(box_hi, tuple(-float(a == i) for a in range(3))) for i in range(3)]
    for az, el in ((30, 20), (-115, -40)):
        s = diaphane.Scene(diaphane.Camera.fit(vol, az, el), None, 40, 32, early_termination=None, shading=shading)
        cropped = diaphane.render(vol, scene=s.replace(crop=(box_lo, box_hi)))
        clipped = diaphane.render(vol, scene=s.replace(clip_planes=planes))
        whole = diaphane.render(vol, scene=s)
        assert np.abs(cropped.rgba - whole.rgba).max() > 0.1, "the box must cut something visible"
        np.testing.assert_array_equal(cropped.rgba, clipped.rgba)


def test_scene_files_and_bad_planes(tmp_path):
    vol = diaphane.datasets.marschner_lobb(16)
    s = diaphane.Scene(diaphane.Camera.fit(vol), diaphane.TransferFunction.default(vol.value_range), 32, 24,
                       clip_planes=[((0, 0.1, 0), (0, 1, 0))])
    path = s.save(tmp_path / "s.json")
    assert json.load(open(path))["settings"]["clip_planes"] == [[[0.0, 0.1, 0.0], [0.0, 1.0, 0.0]]]
    again = diaphane.Scene.load(path)
    assert again.clip_planes == s.clip_planes and again.key() == s.key()
    for planes, words in [([((0, 0, 0), (0, 0, 0))], "normal is zero"),
                          ([((0, 0, 0), (1, 0, 0))] * 7, "at most 6"),
                          ([((0, 0), (1, 0, 0))], "point must be three"),
                          ([((0, 0, 0), (1, float("nan"), 0))], "finite"),
                          ([(1, 2)], "point must be three")]:
        with pytest.raises(SceneError, match=words):
            diaphane.render(vol, width=8, height=8, clip_planes=planes)
    bad = json.load(open(path))
    bad["settings"]["clip_planes"] = [[[0, 0, 0]]]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(SceneError, match="bad.json.*clip_planes"):
        diaphane.Scene.load(tmp_path / "bad.json")


def test_the_command_line_clips(tmp_path):
    out, cut = tmp_path / "a.png", tmp_path / "b.png"
    base = [sys.executable, "-m", "diaphane", "render", "--demo", "marschner-lobb", "--demo-size", "24",
            "--size", "40x32"]
    subprocess.run(base + ["-o", str(out)], check=True, capture_output=True)
    subprocess.run(base + ["-o", str(cut), "--clip", "0,0,0,1,0,0", "--clip", "0,0,0.2,0,0,-1",
                           "--save-scene", str(tmp_path / "s.json")], check=True, capture_output=True)
    assert out.read_bytes() != cut.read_bytes()
    assert len(diaphane.Scene.load(tmp_path / "s.json").clip_planes) == 2
    bad = subprocess.run(base + ["-o", str(cut), "--clip", "0,0,0,1,0"], capture_output=True, text=True)
    assert bad.returncode == 2 and "clip plane must be 6" in bad.stderr and bad.stderr.count("\n") == 1


def test_planes_move_into_an_oriented_volume_s_index_frame():
    """For a volume whose index axes are rotated in the world (DESIGN §6), a plane
    keeps the same points once both are carried into the index frame."""
    from types import SimpleNamespace

    from diaphane.model.clip import clip_arg
    rng = np.random.default_rng(3)
    d, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    vol = SimpleNamespace(direction=tuple(map(tuple, d)), origin=(1.0, -2.0, 0.5))
    plane = ((0.3, 0.2, -0.1), (0.5, -1.0, 2.0))
    ((q2, n2),) = clip_arg(vol, (plane,))
    o = np.array(vol.origin)
    for p in rng.normal(size=(200, 3)) * 3:
        p_index = o + d.T @ (p - o)
        world = np.dot(plane[1], p - np.array(plane[0]))
        assert np.isclose(np.dot(n2, p_index - np.array(q2)), world)
    assert clip_arg(SimpleNamespace(direction=None, origin=(0, 0, 0)), (plane,)) == [plane]
    assert clip_arg(vol, ()) is None


def test_a_rotated_volume_is_cut_by_world_planes():
    """The half disk of the first test, for a volume whose index axes are turned
    90° about z in the world (direction = Rz(90°)): the world plane x = 0 still
    keeps the world's x >= 0 half, whatever the index frame's axes are."""
    d = ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))  # columns: index x -> world +y, index y -> world -x
    centre = np.full(3, (N - 1) / 2)
    origin = tuple(-(np.array(d) @ centre))                    # the sphere's centre at the world origin
    vol = diaphane.Volume(sphere_array(), SPACING, origin, d)
    assert np.allclose(np.mean(vol.bounds, axis=0), 0.0)
    W = H = 48
    view = 16.0
    cam = diaphane.Camera((0, 0, 30), (0, 0, 0), (0, 1, 0), projection="orthographic", view_height=view)
    img = diaphane.render(vol, cam, opaque_inside(), W, H, step=0.25, early_termination=None,
                          clip_planes=[((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))])
    px = (np.arange(W) + 0.5) / W * view - view / 2
    py = view / 2 - (np.arange(H) + 0.5) / H * view
    x, y = np.meshgrid(px, py)
    r = np.hypot(x, y)
    certain = (np.abs(r - R) > 0.6) & (np.abs(x) > 0.6)
    expected = (r < R) & (x >= 0)
    assert np.count_nonzero(expected & certain) > 200
    assert np.array_equal((img.rgba[..., 3] > 0.5)[certain], expected[certain])


def test_channels_are_clipped_like_one_volume():
    """A MultiChannel walks its own march (cpu/channels.rs): the planes trim it too.
    With one channel transparent, the pair renders as the other channel alone."""
    a = sphere_array()
    va, vb = diaphane.Volume(a, SPACING, ORIGIN), diaphane.Volume(-a, SPACING, ORIGIN)
    zero = diaphane.TransferFunction([(-8.0, 1, 1, 1), (8.0, 1, 1, 1)], [(-8.0, 0.0), (8.0, 0.0)], (-8.0, 8.0))
    cam = diaphane.Camera.fit(va, 30, 20)
    planes = [((0.5, 0.0, 0.0), (1.0, 0.2, 0.0))]
    both = diaphane.render(diaphane.MultiChannel([va, vb]), cam, [opaque_inside(), zero], 40, 32,
                           early_termination=None, clip_planes=planes)
    alone = diaphane.render(va, cam, opaque_inside(), 40, 32, early_termination=None, clip_planes=planes)
    unclipped = diaphane.render(va, cam, opaque_inside(), 40, 32, early_termination=None)
    assert np.abs(alone.rgba - unclipped.rgba).max() > 0.5
    assert np.abs(both.rgba - alone.rgba).max() <= 1e-6
