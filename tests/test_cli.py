"""The command line: renders, info, bench, and one-line errors with exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest


def run(*args, cwd=None):
    r = subprocess.run([sys.executable, "-m", "diaphane", *map(str, args)], capture_output=True, text=True,
                       cwd=cwd, timeout=300)
    return r.returncode, r.stdout, r.stderr


def png_size(path):
    with open(path, "rb") as fh:
        head = fh.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def assert_one_line_error(rc, err, *words):
    assert rc == 2, err
    lines = [l for l in err.strip().splitlines() if l.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], lines[0]


def test_render_demo(tmp_path):
    out = tmp_path / "ml.png"
    rc, so, se = run("render", "--demo", "marschner-lobb", "--demo-size", 32, "--size", "64x48", "-o", out,
                     "--preset", "viridis", "--shading", "--method", "composite", "--early-termination", "off")
    assert rc == 0, se
    assert png_size(out) == (64, 48)
    assert "64x48" in so and "ms" in so


def test_render_file_with_scene_round_trip(tmp_path):
    arr = (np.random.default_rng(0).random((10, 12, 14)) * 200).astype(np.uint8)
    np.save(tmp_path / "vol.npy", arr)
    scene = tmp_path / "scene.json"
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    rc, _, se = run("render", tmp_path / "vol.npy", "-o", a, "--size", "40x30", "--azimuth", 60, "--elevation",
                    -10, "--method", "mip", "--save-scene", scene, "--crop", "1,12,0,10,2,9", "--crop-space", "voxel")
    assert rc == 0, se
    rc, _, se = run("render", tmp_path / "vol.npy", "-o", b, "--scene", scene)
    assert rc == 0, se
    assert open(a, "rb").read() == open(b, "rb").read()
    assert json.loads(scene.read_text())["settings"]["method"] == "mip"


def test_info(tmp_path):
    rc, so, se = run("info", "--demo", "ct-phantom", "--demo-size", 16)
    assert rc == 0, se
    assert "16 x 16 x 12" in so and "int16" in so and "histogram" in so
    rc, so, _ = run("info", "--demo", "marschner-lobb", "--demo-size", 8, "--json")
    info = json.loads(so)
    assert info["dims"] == [8, 8, 8] and info["dtype"] == "float32"


def test_bench_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    rc, so, se = run("bench", "--reps", 1, "--volume-size", 24, "--sizes", "32x32", "--scenes",
                     "ml-composite,ml-mip", "--json", out)
    assert rc == 0, se
    recs = json.loads(out.read_text())["records"]
    assert {r["scene"] for r in recs} == {"ml-composite", "ml-mip"}
    assert all(r["median_s"] > 0 and r["samples"] > 0 for r in recs)


@pytest.mark.parametrize("args, words", [
    (("render", "nope.nii", "-o", "x.png"), ["nope.nii"]),
    (("render", "-o", "x.png"), ["no input"]),
    (("render", "--demo", "teapot", "-o", "x.png"), ["teapot"]),
    (("render", "--demo", "ml", "-o", "x.jpg"), ["PNG"]),
    (("render", "--demo", "ml", "-o", "x.png", "--size", "0x10"), ["size"]),
    (("render", "--demo", "ml", "-o", "x.png", "--method", "xray-vision"), ["xray-vision"]),
    (("render", "--demo", "ml", "-o", "x.png", "--preset", "unicorn"), ["unicorn"]),
    (("render", "--demo", "ml", "-o", "x.png", "--early-termination", "2"), ["early termination"]),
    (("render", "--demo", "ml", "-o", "x.png", "--crop", "1,2,3"), ["crop"]),
    (("render", "--demo", "ml", "-o", "x.png", "--scene", "missing.json"), ["missing.json"]),
    (("render", "--demo", "ml", "-o", "no/such/folder/x.png"), ["does not exist"]),
    (("render", "--demo", "ml", "-o", "x.png", "--step", "1e-9"), ["step", "too small"]),
    (("render", "--demo", "ml", "-o", "x.png", "--fov", "0"), ["fov", "(0, 180)"]),
    (("render", "--demo", "ml", "-o", "x.png", "--azimuth", "inf"), ["--azimuth", "finite"]),
    (("render", "--demo", "ml", "-o", "x.png", "--gpu-budget", "-5"), ["--gpu-budget"]),
    (("render", "--demo", "ml", "-o", "x.png", "--channel-tf", "0:viridis"), ["channel axis"]),
    (("render", "--demo", "ml", "-o", "x.png", "--labels", "missing.nii"), ["missing.nii"]),
    (("render", "--demo", "ml", "-o", "x.png", "--save-scene", "no/such/s.json"), ["does not exist"]),
    (("render", "--demo", "ml", "-o", "x.png", "--save-scene", "s.txt"), ["JSON"]),
    (("serve", "--demo", "ml", "--port", "99999"), ["--port", "65535"]),
    (("animate", "--demo", "ml", "-o", "m.mp4", "--fps", "-3"), ["--fps"]),
    (("animate", "--demo", "ml", "-o", "m.mp4", "--groups", "abc"), ["--groups"]),
    (("animate", "--demo", "time-varying", "-o", "movie.avi"), ["movie.avi", ".mp4"]),
    (("render", "--demo", "ml", "-o", "x.png", "--composite", "nonsense"), ["--composite", "radix-k"]),
    (("render", "--demo", "ml", "-o", "x.png", "--wire-codec", "bogus"), ["--wire-codec", "f16"]),
    (("render", "--demo", "ml", "-o", "x.png", "--dims", "1,2,3"), ["--dims", "demo"]),
    (("info", "nope.raw"), ["nope.raw"]),
    (("frobnicate",), ["invalid choice"]),
])
def test_errors_are_one_line(tmp_path, args, words):
    rc, _, err = run(*args, cwd=tmp_path)
    assert_one_line_error(rc, err, *words)


def test_bad_raw_input_is_one_line(tmp_path):
    raw = tmp_path / "v.raw"
    raw.write_bytes(b"\0" * 1000)
    (tmp_path / "v.json").write_text(json.dumps({"dims": [10, 10, 11], "dtype": "uint8"}))
    rc, _, err = run("render", raw, "-o", tmp_path / "x.png")
    assert_one_line_error(rc, err, "v.raw", "1100", "1000")
    (tmp_path / "v.json").write_text(json.dumps({"dims": [100000, 100000, 100000], "dtype": "uint16"}))
    rc, _, err = run("info", raw)
    assert_one_line_error(rc, err, "v.raw")


def test_a_wild_spacing_is_named_not_rendered_for_hours(tmp_path):
    # one spacing 1e9 times the others (a damaged header): the step counts in the
    # smallest, so a ray would take ~1e10 samples; the error names file and spacing
    raw = tmp_path / "v.raw"
    raw.write_bytes(bytes(range(64)))
    (tmp_path / "v.json").write_text(json.dumps({"dims": [4, 4, 4], "dtype": "uint8", "spacing": [1e9, 1, 1]}))
    rc, _, err = run("render", raw, "-o", tmp_path / "x.png", "--size", "8x8")
    assert_one_line_error(rc, err, "v.raw", "spacing", "--spacing", "larger step")
    assert not (tmp_path / "x.png").exists()
    rc, _, err = run("render", raw, "-o", tmp_path / "x.png", "--size", "8x8", "--spacing", "1,1,1")
    assert rc == 0, err


def test_output_never_overwrites_the_input(tmp_path):
    src = tmp_path / "in.png"
    src.write_bytes(b"not really a volume")
    rc, _, err = run("render", src, "-o", src, "--format", "raw", "--dims", "2,2,2", "--dtype", "uint8")
    assert_one_line_error(rc, err, "overwrite")
    assert src.read_bytes() == b"not really a volume"
    # nor the scene file: it must be a .json, checked before anything is rendered
    vol = tmp_path / "v.npy"
    np.save(vol, np.zeros((4, 4, 4), np.float32))
    kept = vol.read_bytes()
    rc, _, err = run("render", vol, "-o", tmp_path / "o.png", "--save-scene", vol)
    assert_one_line_error(rc, err, "JSON")
    assert vol.read_bytes() == kept and not (tmp_path / "o.png").exists()
    (tmp_path / "d.png").mkdir()
    rc, _, err = run("render", vol, "-o", tmp_path / "d.png")
    assert_one_line_error(rc, err, "folder")
    assert not list(tmp_path.glob("*.part"))
    # an earlier render is replaced, any other file only when asked
    notes = tmp_path / "notes.png"
    notes.write_text("precious")
    rc, _, err = run("render", vol, "-o", notes, "--size", "8x8")
    assert_one_line_error(rc, err, "--overwrite")
    assert notes.read_text() == "precious"
    for extra in (["--overwrite"], []):
        rc, _, err = run("render", vol, "-o", notes, "--size", "8x8", *extra)
        assert rc == 0, err
        assert png_size(notes) == (8, 8)


def test_negative_values_in_comma_lists_and_empty_images(tmp_path):
    # a CT window in Hounsfield units and a camera at negative coordinates,
    # without the --opt=value form; an image with nothing in it says so
    out = tmp_path / "o.png"
    rc, _, err = run("render", "--demo", "ct-phantom", "--demo-size", "24", "-o", out, "--size", "16x16",
                     "--domain", "-1000,400", "--camera-position", "-500,-20,10", "--focal-point", "0,0,0")
    assert rc == 0, err
    assert "empty" not in err
    np.save(tmp_path / "c.npy", np.full((6, 6, 6), 5.0, np.float32))
    rc, _, err = run("render", tmp_path / "c.npy", "-o", out, "--size", "16x16")
    assert rc == 0 and "the image is empty" in err and "constant" in err, err
    rc, _, err = run("render", "--demo", "ml", "--demo-size", "16", "-o", out, "--size", "16x16", "--domain", "5,6")
    assert rc == 0 and "misses the data" in err, err


def test_warnings_name_their_package_and_the_format_is_put_back():
    """A command's warnings are one line each: diaphane's own as they are,
    another package's with its name in front, other packages' deprecation
    notices not at all; after the command, Python's warning format is what it
    was (programs that call ``main`` keep their own).  In a fresh interpreter:
    pytest records warnings instead of printing them."""
    code = """
import os, sys, warnings
import diaphane, diaphane.cli as cli
ours = os.path.join(os.path.dirname(diaphane.__file__), "io", "_common.py")
def noisy(args):
    warnings.warn_explicit("a library's notice", UserWarning, "/x/site-packages/somelib/io.py", 3, module="somelib.io")
    warnings.warn_explicit("an old call", DeprecationWarning, "/x/site-packages/somelib/io.py", 4, module="somelib.io")
    warnings.warn_explicit("our notice", UserWarning, ours, 5, module="diaphane.io._common")
    return 0
before = warnings.formatwarning
cli.COMMANDS["info"] = (noisy, "test")
rc = cli.main(["info", "anything.npy"])
print(rc, warnings.formatwarning is before)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.split() == ["0", "True"], (r.stdout, r.stderr)
    assert r.stderr.splitlines() == ["diaphane: warning: somelib: a library's notice",
                                     "diaphane: warning: our notice"], r.stderr
