"""The data-aware default transfer function and the modality presets.

A generated CT phantom in Hounsfield units (padding at −2048 outside the
scanner's field of view, air at −1000, soft tissue, lung, bone) and an MR-like
volume with a zero background: the default gives the background no opacity and
the tissue some; every decomposition gets the same default; presets build in
HU or over percentiles and round-trip through JSON.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import diaphane
from diaphane.errors import SceneError
from diaphane.model.defaults import Analysis, guess_modality
from diaphane.model.presets import PRESETS, Preset, load_transfer
from diaphane.parallel.comm import run_threads
from diaphane.parallel.sortlast import render_sort_last


def ct_phantom(n=64, nz=24, seed=0):
    """A body in a field-of-view circle: padding -2048 outside, air -1000 with noise
    inside, a soft-tissue ellipse (40 HU) with a lung (-800) and a bone ring (700-1200)."""
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(np.arange(nz), np.linspace(-1, 1, n), np.linspace(-1, 1, n), indexing="ij")
    r = np.hypot(x, y)
    a = np.full(x.shape, -1000.0) + rng.normal(0, 15, x.shape)
    body = (x / 0.75) ** 2 + (y / 0.55) ** 2 < 1
    a[body] = 40 + rng.normal(0, 20, body.sum())
    lung = ((x - 0.3) / 0.2) ** 2 + (y / 0.25) ** 2 < 1
    a[lung] = -800 + rng.normal(0, 40, lung.sum())
    bone = (np.abs(np.hypot(x + 0.3, y) - 0.18) < 0.06)
    a[bone] = 700 + 500 * rng.random(bone.sum())
    a[r > 0.98] = -2048
    return diaphane.Volume(a.astype(np.int16), (0.7, 0.7, 1.5), name="ct-phantom")


def mr_like(n=48, seed=1):
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, n),) * 3, indexing="ij")
    r = np.sqrt(x ** 2 + y ** 2 + z ** 2)
    a = np.zeros(x.shape)
    head = r < 0.8
    a[head] = 300 + 200 * np.cos(6 * x[head]) * np.sin(5 * y[head]) + rng.normal(0, 20, head.sum())
    return diaphane.Volume(np.clip(a, 0, 1000).astype(np.uint16), name="mr-like")


def opacity_at(tf, v):
    return float(tf(np.asarray(v, float))[..., 3])


def test_ct_default_hides_padding_and_air_and_shows_tissue_and_bone():
    vol = ct_phantom()
    assert guess_modality(vol.histogram(512), *vol.value_range) == "CT"
    tf = diaphane.TransferFunction.default_for(vol)
    assert tf.domain == vol.value_range                        # the domain stays the global min/max
    for hu in (-2048, -1000, -950):
        assert opacity_at(tf, hu) == 0.0, hu
    for hu in (40, 700, 1100):
        assert opacity_at(tf, hu) > 0.0, hu
    assert max(a for _, a in tf.opacities) <= 0.3              # semi-transparent (DESIGN §2)
    # and it is what render() uses with no transfer function
    img = diaphane.render(vol, None, None, 32, 32)
    ref = diaphane.render(vol, None, tf, 32, 32)
    assert np.array_equal(img.rgba, ref.rgba)


def test_the_old_ramp_would_have_shown_the_padding():
    """A guard on the test above: the plain ramp gives the air opacity."""
    vol = ct_phantom()
    ramp = diaphane.TransferFunction.default_for_range(vol.value_range)
    assert opacity_at(ramp, -1000) > 0


def test_mr_default_hides_the_zero_background():
    vol = mr_like()
    assert guess_modality(vol.histogram(512), *vol.value_range) is None
    tf = diaphane.TransferFunction.default_for(vol)
    assert opacity_at(tf, 0) == 0.0
    assert opacity_at(tf, 400) > 0.0


def test_smooth_data_keep_a_ramp_from_the_minimum():
    vol = diaphane.datasets.marschner_lobb(32)
    a = Analysis(vol.histogram(512), vol.value_range)
    assert a.cut == vol.value_range[0]                         # no background peak to cut
    tf = diaphane.TransferFunction.default_for(vol)
    assert opacity_at(tf, np.mean(vol.value_range)) > 0


def test_modality_from_the_file_and_given():
    vol = mr_like()
    vol.modality = "CT"         # e.g. a DICOM Modality tag; changes which peaks are background
    assert Analysis(vol.histogram(512), vol.value_range, vol.modality).modality == "CT"
    assert diaphane.TransferFunction.default_for(vol, modality="MR").name == "default (MR)"


@pytest.mark.parametrize("n", [2, 3, 5])
def test_the_default_is_the_same_for_every_decomposition(n):
    vol = ct_phantom(48, 20)
    cam = diaphane.Camera.fit(vol)
    ref = diaphane.render(vol, cam, None, 24, 24, early_termination=None)
    img = run_threads(n, lambda c: render_sort_last(c, vol, cam, None, 24, 24, early_termination=None))[0]
    assert np.abs(img.rgba - ref.rgba).max() <= 1e-5


def test_ct_presets_are_in_hounsfield_units():
    vol = ct_phantom()
    bone = diaphane.TransferFunction.preset("ct-bone", vol)
    assert opacity_at(bone, 40) == 0 and opacity_at(bone, 1000) > 0.5
    soft = diaphane.TransferFunction.preset("ct-soft-tissue", vol)
    assert opacity_at(soft, -1000) == 0 and opacity_at(soft, 40) > 0
    lung = diaphane.TransferFunction.preset("ct-lung", vol)
    assert opacity_at(lung, -600) > 0 and opacity_at(lung, -1000) == 0
    for name in ("ct-angio", "ct-skin", "ct-mip"):
        tf = diaphane.TransferFunction.preset(name, vol)
        assert tf.domain == vol.value_range and opacity_at(tf, -2048) == 0, name
    # the same HU on another scan's range, and from a plain (lo, hi) domain
    assert opacity_at(diaphane.TransferFunction.preset("ct-bone", (-1024, 3071)), 1000) == opacity_at(bone, 1000)
    half = diaphane.TransferFunction.preset("ct-bone", vol, max_opacity=0.3)
    assert max(a for _, a in half.opacities) == pytest.approx(0.3)
    assert PRESETS["ct-mip"].method == "mip"


def test_mr_presets_follow_percentiles():
    vol = mr_like()
    tf = diaphane.TransferFunction.preset("mr-brain", vol)
    scaled = diaphane.Volume((vol.array.astype(np.float32) * 3.0), name="brighter")
    tf3 = diaphane.TransferFunction.preset("mr-brain", scaled)
    for p in (200, 400, 600):     # the same tissue, three times the intensity: the same opacity
        assert opacity_at(tf3, 3 * p) == pytest.approx(opacity_at(tf, p), abs=0.02)
    assert opacity_at(tf, 0) == 0
    with pytest.raises(SceneError, match="percentiles"):
        diaphane.TransferFunction.preset("mr-brain", (0, 1000))


def test_transfer_functions_are_callable_and_round_trip_json(tmp_path):
    vol = ct_phantom()
    tf = diaphane.TransferFunction.default_for(vol)
    rgba = tf([-2048, 40, 1000])
    assert rgba.shape == (3, 4) and rgba[0, 3] == 0
    path = tf.save(tmp_path / "tf.json")
    assert diaphane.TransferFunction.load(path) == tf
    pre = PRESETS["mr-brain"]
    ppath = pre.save(tmp_path / "brain.json")
    assert Preset.from_dict(json.loads(open(ppath).read())) == pre
    built, method = load_transfer(ppath, mr_like())
    assert built == pre.build(mr_like()) and method is None
    (tmp_path / "bad.json").write_text('{"diaphane_preset": 1, "name": "x", "units": "furlongs", '
                                       '"colors": [[0, 0, 0, 0]], "opacities": [[0, 0]]}')
    with pytest.raises(SceneError, match="bad.json.*units"):
        load_transfer(tmp_path / "bad.json", vol)
    (tmp_path / "other.json").write_text('{"colors": []}')
    with pytest.raises(SceneError, match="not a diaphane transfer function"):
        diaphane.TransferFunction.load(tmp_path / "other.json")


def test_cli_presets_files_and_modality(tmp_path, capsys):
    from diaphane.cli import main
    vol = ct_phantom(32, 12)
    np.save(tmp_path / "ct.npy", vol.array)
    out = str(tmp_path / "o.png")
    for extra in ([], ["--preset", "ct-bone"], ["--preset", "ct-mip"], ["--modality", "mr"]):
        assert main(["render", str(tmp_path / "ct.npy"), "-o", out, "--size", "24x24", "-q", *extra]) == 0, extra
    assert main(["render", str(tmp_path / "ct.npy"), "-o", out, "--size", "24x24", "--preset", "ct-mip",
                 "--save-scene", str(tmp_path / "s.json")]) == 0
    assert json.loads((tmp_path / "s.json").read_text())["settings"]["method"] == "mip"
    PRESETS["ct-skin"].save(tmp_path / "skin.json")
    assert main(["render", str(tmp_path / "ct.npy"), "-o", out, "--size", "24x24", "-q",
                 "--preset", str(tmp_path / "skin.json")]) == 0
    assert main(["render", str(tmp_path / "ct.npy"), "-o", out, "--preset", str(tmp_path / "nope.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("diaphane: error: ") and "nope.json" in err[-1]


CRANIUM = "/usr/share/doc/invesalius-examples/examples/Cranium.inv3"


@pytest.mark.skipif(not __import__("os").path.exists(CRANIUM), reason="apt-get install invesalius-examples")
def test_real_head_ct_default():
    """The InVesalius head CT (HU −1024 .. 2986): recognised as CT, air transparent, bone opaque."""
    vol = diaphane.open_volume(CRANIUM)
    a = Analysis(vol.histogram(512), vol.value_range)
    assert a.modality == "CT" and -1000 < a.cut < -800
    tf = diaphane.TransferFunction.default_for(vol)
    assert opacity_at(tf, -1024) == 0 and opacity_at(tf, -1000) == 0
    assert opacity_at(tf, 40) > 0 and opacity_at(tf, 1500) > opacity_at(tf, 40)
