"""Several channels and label volumes (DESIGN §6).

Oracles: a channel with zero opacity leaves the other alone; constant channels
seen along an axis compose to 1 − Π(1 − αc) per sample in closed form; an
orthographic view of a two-label volume shows each label in its colour.  The
channels of a split volume composite to the image of the whole.
"""

from __future__ import annotations

import numpy as np
import pytest

import diaphane
from diaphane.errors import SceneError
from diaphane.parallel.comm import run_threads
from diaphane.parallel.sortlast import SortLastRenderer

from conftest import save_comparison, smooth_field

W, H = 40, 32


def ramp_tf(lo, hi, color=(1.0, 0.5, 0.2), alpha=0.3):
    return diaphane.TransferFunction([(lo, *color), (hi, *color[::-1])], [(lo, 0.0), (hi, alpha)], (lo, hi))


def zero_tf(lo, hi):
    return diaphane.TransferFunction([(lo, 0.3, 0.3, 0.3), (hi, 1, 1, 1)], [(lo, 0.0), (hi, 0.0)], (lo, hi))


def two_channels():
    a = smooth_field((15, 13, 11), seed=2)
    b = smooth_field((15, 13, 11), seed=9)
    va = diaphane.Volume(a, (0.9, 1.0, 1.2), (-3, 1, 2))
    vb = diaphane.Volume(b, (0.9, 1.0, 1.2), (-3, 1, 2))
    return va, vb, diaphane.MultiChannel([va, vb])


def test_a_channel_with_zero_opacity_renders_as_the_other_alone(artifacts):
    va, vb, mc = two_channels()
    cam = diaphane.Camera.fit(va)
    tfa = ramp_tf(*va.value_range)
    alone = diaphane.render(va, cam, tfa, W, H, early_termination=None)
    both = diaphane.render(mc, cam, [tfa, zero_tf(*vb.value_range)], W, H, early_termination=None)
    assert alone.rgba[..., 3].max() > 0.3
    err = float(np.abs(both.rgba - alone.rgba).max())
    if err > 1e-6:
        folder = save_comparison(artifacts, "zero-channel", both.rgba, alone.rgba)
        raise AssertionError(f"max difference {err:.3g} ({folder})")
    # and the other way round, with the array holding both channels (views, no copy)
    stack = np.stack([va.array, vb.array])
    mc2 = diaphane.MultiChannel.from_array(stack, 0, va.spacing, va.origin)
    assert np.shares_memory(mc2.channels[1].array, stack)
    other = diaphane.render(mc2, cam, [zero_tf(*va.value_range), ramp_tf(*vb.value_range)], W, H,
                            early_termination=None)
    ref = diaphane.render(vb, cam, ramp_tf(*vb.value_range), W, H, early_termination=None)
    assert np.abs(other.rgba - ref.rgba).max() <= 1e-6


def test_a_shaded_channel_is_shaded_as_the_volume_alone():
    va, vb, mc = two_channels()
    cam = diaphane.Camera.fit(va, azimuth=60)
    tfa = ramp_tf(*va.value_range)
    alone = diaphane.render(va, cam, tfa, W, H, early_termination=None, shading=True)
    both = diaphane.render(mc, cam, [tfa, zero_tf(*vb.value_range)], W, H, early_termination=None, shading=True)
    flat = diaphane.render(va, cam, tfa, W, H, early_termination=None)
    assert np.abs(alone.rgba - flat.rgba).max() > 0.05
    assert np.abs(both.rgba - alone.rgba).max() <= 1e-6


def test_constant_channels_compose_in_closed_form():
    n = 9
    ones = np.ones((n, n, n), np.float32)
    c1, c2 = (0.9, 0.1, 0.1), (0.1, 0.2, 0.9)
    a1, a2 = 0.2, 0.1
    tf1 = diaphane.TransferFunction([(0, *c1), (2, *c1)], [(0, a1), (2, a1)], (0, 2))
    tf2 = diaphane.TransferFunction([(0, *c2), (2, *c2)], [(0, a2), (2, a2)], (0, 2))
    mc = diaphane.MultiChannel([diaphane.Volume(ones), diaphane.Volume(ones)])
    cam = diaphane.Camera((4, 4, 30), (4, 4, 4), (0, 1, 0), projection="orthographic", view_height=4.0)
    step = 0.5
    img = diaphane.render(mc, cam, [tf1, tf2], 8, 8, step=step, early_termination=None)
    per = lambda a: 1 - (1 - a) ** step                  # opacity per lattice step
    alpha = 1 - (1 - per(a1)) * (1 - per(a2))
    color = (np.multiply(c1, per(a1)) + np.multiply(c2, per(a2))) / (per(a1) + per(a2))
    samples = img.stats["samples"] // img.stats["rays"]
    assert img.stats["samples"] == samples * img.stats["rays"]
    total = 1 - (1 - alpha) ** samples
    px = img.rgba[4, 4]
    assert px[3] == pytest.approx(total, rel=1e-5)
    np.testing.assert_allclose(px[:3], color * total, rtol=1e-5)


def two_labels(n=12):
    seg = np.zeros((n, n, n), np.uint8)
    seg[2:10, 2:10, 1:6] = 1       # x in 1..5
    seg[2:10, 2:10, 6:11] = 2      # x in 6..10
    return seg


def test_two_labels_show_in_their_colours():
    seg = two_labels()
    labels = diaphane.Labels(seg, colors={1: (1, 0, 0, 1), 2: (0, 0, 1, 1)})
    cam = diaphane.Camera((5.5, 5.5, 40), (5.5, 5.5, 5.5), (0, 1, 0), projection="orthographic", view_height=12)
    img = diaphane.render(labels, cam, None, 24, 24, early_termination=None)
    rgba = img.rgba
    # pixel x = 2 * world x (24 pixels over 12 units); rows y likewise, flipped
    left, right, empty = rgba[12, 6], rgba[12, 17], rgba[1, 1]
    np.testing.assert_allclose(left, (1, 0, 0, 1), atol=1e-6)
    np.testing.assert_allclose(right, (0, 0, 1, 1), atol=1e-6)
    assert empty[3] == 0                                    # label 0 is transparent
    # label 0 shows when it is given a colour
    img0 = diaphane.render(diaphane.Labels(seg, colors={0: (0, 1, 0, 0.2), 1: (1, 0, 0, 1)}), cam, None, 24, 24)
    assert img0.rgba[1, 1, 1] > 0 and img0.rgba[1, 1, 0] == 0


def test_labels_with_a_scalar_volume_and_boundary_shading():
    seg = two_labels()
    scalar = diaphane.Volume(smooth_field((12, 12, 12), seed=4))
    labels = diaphane.Labels(seg, colors={2: (0, 0, 1, 0.6)})
    mc = diaphane.MultiChannel([scalar, labels])
    cam = diaphane.Camera.fit(scalar)
    tf = ramp_tf(*scalar.value_range, alpha=0.1)
    both = diaphane.render(mc, cam, [tf, None], W, H)
    only = diaphane.render(scalar, cam, tf, W, H)
    assert np.abs(both.rgba - only.rgba).max() > 0.1        # the label shows through
    flat = diaphane.render(labels, cam, None, W, H)
    shaded = diaphane.render(labels, cam, None, W, H, shading=True)
    assert np.abs(flat.rgba[..., :3] - shaded.rgba[..., :3]).max() > 0.05
    np.testing.assert_array_equal(flat.rgba[..., 3], shaded.rgba[..., 3])    # shading changes colour only
    with pytest.raises(SceneError, match="one transfer function per channel"):
        diaphane.render(mc, cam, tf, W, H)
    with pytest.raises(SceneError, match="composite"):
        diaphane.render(mc, cam, [tf, None], W, H, method="mip")


@pytest.mark.parametrize("shading", [False, True])
def test_channels_and_labels_in_parallel_equal_serial(artifacts, shading):
    seg = two_labels(13)
    scalar = diaphane.Volume(smooth_field((13, 13, 13), seed=6), (1.0, 0.9, 1.1), (0, 0, 0))
    labels = diaphane.Labels(seg, colors={1: (1, 0.2, 0, 0.5), 2: (0, 0.3, 1, 0.4)}, spacing=(1.0, 0.9, 1.1))
    vol = diaphane.MultiChannel([scalar, labels])
    tf = diaphane.ChannelTransfer([ramp_tf(*scalar.value_range, alpha=0.15), None])
    c = np.array(vol.center)
    cams = [diaphane.Camera(tuple(c + 30 * np.array(v) / np.linalg.norm(v)), tuple(c), (0, 0, 1), fov=35)
            for v in ((0.3, -1, 0.4), (-1, 0.3, -0.2))]

    def body(comm):
        r = SortLastRenderer(comm, vol)
        return [r.render(cam, tf, W, H, early_termination=None, shading=shading) for cam in cams]

    images = run_threads(3, body)[0]
    for i, (cam, img) in enumerate(zip(cams, images)):
        ref = diaphane.render(vol, cam, tf, W, H, early_termination=None, shading=shading)
        assert ref.rgba[..., 3].max() > 0.2
        err = float(np.abs(img.rgba - ref.rgba).max())
        if err > 1e-5:
            folder = save_comparison(artifacts, f"channels-N3-{shading}-{i}", img.rgba, ref.rgba)
            raise AssertionError(f"camera {i}: parallel differs by {err:.3g} ({folder})")


def test_cli_picks_an_ome_zarr_level_and_channel(tmp_path, capsys):
    pytest.importorskip("ome_zarr")
    from diaphane.cli import main
    from test_formats import write_ome
    a = (np.stack([smooth_field((10, 9, 8), seed=1), smooth_field((10, 9, 8), seed=2)]) * 1000).astype(np.uint16)
    path = write_ome(tmp_path / "two.ome.zarr", [a, np.ascontiguousarray(a[:, ::2, ::2, ::2])], "0.5",
                     axes="czyx")
    assert main(["info", path, "--channel", "1", "--level", "1", "--json"]) == 0
    import json
    info = json.loads(capsys.readouterr().out)
    assert info["dims"] == [5, 5, 4] and info["format"] == "ome-zarr"      # level 1 of (10, 9, 8)
    assert main(["info", path]) == 2
    assert "choose one with channel=" in capsys.readouterr().err


def test_cli_draws_a_label_volume_over_the_volume(tmp_path, capsys):
    from diaphane.cli import main
    np.save(tmp_path / "v.npy", smooth_field((12, 12, 12), seed=3))
    np.save(tmp_path / "seg.npy", two_labels())
    out = tmp_path / "o.png"
    assert main(["render", str(tmp_path / "v.npy"), "--labels", str(tmp_path / "seg.npy"), "-o", str(out),
                 "--size", "24x24", "-q"]) == 0
    with_labels = out.read_bytes()
    assert main(["render", str(tmp_path / "v.npy"), "-o", str(out), "--size", "24x24", "-q"]) == 0
    assert out.read_bytes() != with_labels
    np.save(tmp_path / "small.npy", np.zeros((4, 4, 4), np.uint8))
    assert main(["render", str(tmp_path / "v.npy"), "--labels", str(tmp_path / "small.npy"), "-o", str(out)]) == 2
    assert "must share its grid" in capsys.readouterr().err


def test_a_channel_transfer_needs_several_channels():
    vol = diaphane.Volume(smooth_field((8, 8, 8), seed=1))
    with pytest.raises(SceneError, match="needs a diaphane.MultiChannel"):
        diaphane.render(vol, None, [ramp_tf(*vol.value_range)], 16, 16)


def test_label_input_checks():
    with pytest.raises(diaphane.DataError, match="integers"):
        diaphane.Labels(np.zeros((4, 4, 4), np.float32))
    with pytest.raises(SceneError, match="label 1"):
        diaphane.Labels(np.zeros((4, 4, 4), np.uint8), colors={1: (2, 0, 0, 1)})
    with pytest.warns(UserWarning, match="uint16"):
        lab = diaphane.Labels(np.full((4, 4, 4), 300, np.int32))
    assert lab.dtype == np.uint16 and list(lab.colors) == [300]


def test_cli_channel_tf_on_an_ome_zarr_with_channels(tmp_path, capsys):
    pytest.importorskip("ome_zarr")
    from diaphane.cli import main
    from test_formats import write_ome
    a = np.stack([smooth_field((10, 9, 8), seed=1), smooth_field((10, 9, 8), seed=2)])
    path = write_ome(tmp_path / "two.ome.zarr", [(a * 1000).astype(np.uint16)], "0.4", axes="czyx")
    out = tmp_path / "o.png"
    assert main(["render", path, "-o", str(out), "--size", "24x24", "-q", "--channel-tf", "0:viridis",
                 "--channel-tf", "1:off", "--save-scene", str(tmp_path / "s.json")]) == 0
    assert out.exists()
    scene = diaphane.Scene.load(tmp_path / "s.json")
    assert isinstance(scene.transfer_function, diaphane.ChannelTransfer)
    assert max(o for _, o in scene.transfer_function.tfs[1].opacities) == 0
    assert main(["render", path, "-o", str(out), "--channel-tf", "7:off"]) == 2
    assert "C in 0..1" in capsys.readouterr().err


def test_a_list_of_transfer_functions_works_wherever_a_channel_transfer_does():
    """render() took one transfer function per channel as a plain list; the
    scene (and so sort-last and sort-first) refused it.  Now a list is a
    ChannelTransfer everywhere."""
    from diaphane.parallel.sortlast import render_sort_last
    a = diaphane.Volume(smooth_field((13, 12, 11), seed=6), (1.0, 0.9, 1.1), (0, 0, 0))
    b = diaphane.Volume(smooth_field((13, 12, 11), seed=7), (1.0, 0.9, 1.1), (0, 0, 0))
    vol = diaphane.MultiChannel([a, b])
    tfs = [ramp_tf(*a.value_range, alpha=0.15), ramp_tf(*b.value_range, alpha=0.1)]
    cam = diaphane.Camera.fit(vol, 30, 20)
    ref = diaphane.render(vol, cam, diaphane.ChannelTransfer(tfs), W, H, early_termination=None)
    assert np.array_equal(diaphane.render(vol, cam, tfs, W, H, early_termination=None).rgba, ref.rgba)
    assert isinstance(diaphane.Scene(cam, tfs, W, H).transfer_function, diaphane.ChannelTransfer)
    img = run_threads(2, lambda comm: render_sort_last(comm, vol, cam, tfs, W, H, early_termination=None))[0]
    assert np.abs(img.rgba - ref.rgba).max() <= 1e-5


def test_jittered_channels_use_the_volume_s_offsets():
    # the channel walk has its own ray start: with jitter on, a channel with
    # zero opacity still leaves the other exactly as that volume alone renders
    # jittered (the same per-pixel offsets, DESIGN §6), and a split volume
    # composites to the whole
    va, vb, mc = two_channels()
    cam = diaphane.Camera.fit(va, azimuth=25, elevation=15)
    tfa = ramp_tf(*va.value_range)
    kw = dict(early_termination=None, step=1.0)
    alone = diaphane.render(va, cam, tfa, W, H, jitter=True, **kw)
    both = diaphane.render(mc, cam, [tfa, zero_tf(*vb.value_range)], W, H, jitter=True, **kw)
    unjittered = diaphane.render(mc, cam, [tfa, zero_tf(*vb.value_range)], W, H, **kw)
    assert np.abs(both.rgba - unjittered.rgba).max() > 1e-3, "jitter must move the samples"
    assert np.abs(both.rgba - alone.rgba).max() <= 1e-6
    tfs = [tfa, ramp_tf(*vb.value_range, color=(0.2, 0.9, 0.4), alpha=0.2)]
    ref = diaphane.render(mc, cam, tfs, W, H, jitter=True, **kw)

    def body(comm):
        return SortLastRenderer(comm, mc).render(cam, tfs, W, H, jitter=True, **kw)

    assert np.abs(run_threads(3, body)[0].rgba - ref.rgba).max() <= 1e-5


def test_channels_refuse_pre_integration():
    va, vb, mc = two_channels()
    with pytest.raises(diaphane.DiaphaneError, match="not to several channels"):
        diaphane.render(mc, diaphane.Camera.fit(va), [ramp_tf(*va.value_range), ramp_tf(*vb.value_range)], 8, 8,
                        preintegrated=True)
