"""Sort-last under a real ``mpiexec``: parallel equals serial for N = 2, 3, 4;
a rank that raises or is killed ends the run with a clear error within 30 s;
ranks that disagree on the scene are named; the CLI renders in parallel."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
from conftest import MPIEXEC, mpi_missing  # noqa: E402

pytestmark = pytest.mark.mpi


skip = mpi_missing()
if skip:
    pytestmark = [pytestmark, pytest.mark.skip(reason=skip)]


def mpirun(n, *args, timeout=240):
    exe = MPIEXEC if os.path.exists(MPIEXEC) else shutil.which("mpiexec")
    env = dict(os.environ, RAYON_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    t0 = time.perf_counter()
    r = subprocess.run([exe, "-n", str(n), sys.executable, *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, env=env)
    return r.returncode, r.stdout, r.stderr, time.perf_counter() - t0


@pytest.mark.parametrize("n", [2, 3, 4])
def test_parallel_equals_serial_under_mpiexec(n):
    rc, out, err, _ = mpirun(n, os.path.join(HERE, "mpi", "sortlast_check.py"))
    assert rc == 0, out[-2000:] + err[-2000:]
    lines = [l for l in out.splitlines() if f"N={n}" in l]
    assert len(lines) == 5 * 9 * 2 and all(l.endswith("ok") for l in lines)


@pytest.mark.parametrize("mode", ["raise", "kill"])
def test_a_failing_rank_ends_the_run(mode):
    rc, out, err, seconds = mpirun(3, os.path.join(HERE, "mpi", "sortlast_check.py"), "--fail", mode, 1,
                                   timeout=60)
    assert rc != 0
    assert seconds < 30
    text = out + err
    if mode == "raise":
        assert "rank 1: RuntimeError: injected failure" in text
    else:
        assert "Killed" in text or "signal 9" in text or "BAD TERMINATION" in text


def test_disagreeing_ranks_are_named():
    rc, out, err, seconds = mpirun(3, os.path.join(HERE, "mpi", "sortlast_check.py"), "--disagree", 2,
                                   timeout=60)
    assert rc != 0 and seconds < 30
    assert "rank 2 disagrees with rank 0 on camera" in err


def test_cli_renders_sort_last(tmp_path):
    out = tmp_path / "sl.png"
    rc, so, se, _ = mpirun(3, "-m", "diaphane", "render", "--demo", "marschner-lobb", "--demo-size", 40,
                           "--size", "64x48", "--parallel", "sort-last", "--composite", "binary-swap",
                           "--early-termination", "off", "-o", out)
    assert rc == 0, se
    assert out.exists()
    ref = tmp_path / "ref.png"
    r = subprocess.run([sys.executable, "-m", "diaphane", "render", "--demo", "marschner-lobb", "--demo-size", "40",
                        "--size", "64x48", "--early-termination", "off", "-o", str(ref)], capture_output=True)
    assert r.returncode == 0
    from diaphane import _native  # noqa: F401  (PNG bytes equal up to rounding: compare decoded)
    assert _png_pixels(out).shape == (48, 64, 3)
    assert np.abs(_png_pixels(out).astype(int) - _png_pixels(ref).astype(int)).max() <= 1


def _png_pixels(path):
    """Decode our own 8-bit RGB PNGs (zlib, filter bytes per row)."""
    import struct
    import zlib
    data = open(path, "rb").read()
    pos, idat, w, h = 8, b"", 0, 0
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            w, h = struct.unpack(">II", body[:8])
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    raw = zlib.decompress(idat)
    stride = w * 3
    out = np.zeros((h, stride), np.int32)
    prev = np.zeros(stride, np.int32)
    for y in range(h):
        f = raw[y * (stride + 1)]
        line = np.frombuffer(raw[y * (stride + 1) + 1:(y + 1) * (stride + 1)], np.uint8).astype(np.int32)
        cur = np.zeros(stride, np.int32)
        for x in range(stride):
            a = cur[x - 3] if x >= 3 else 0
            b = prev[x]
            c = prev[x - 3] if x >= 3 else 0
            if f == 0:
                p = 0
            elif f == 1:
                p = a
            elif f == 2:
                p = b
            elif f == 3:
                p = (a + b) // 2
            else:
                pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                p = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            cur[x] = (line[x] + p) & 255
        out[y] = cur
        prev = cur
    return out.reshape(h, w, 3).astype(np.uint8)


@pytest.mark.slow
def test_each_rank_holds_about_its_brick(tmp_path):
    """N = 4, a 512³ uint16 volume stored as .npy: each rank's peak memory minus its
    memory before opening the volume stays under 40% of the volume's size."""
    n = 512
    path = tmp_path / "big.npy"
    arr = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint16, shape=(n, n, n))
    c = np.linspace(-1, 1, n, dtype=np.float32)
    yy, xx = np.meshgrid(c, c, indexing="ij")
    for k in range(n):
        r = np.sqrt(xx * xx + yy * yy + c[k] * c[k])
        arr[k] = (np.clip(1 - np.abs(r - 0.6) * 6, 0, 1) * 50000).astype(np.uint16)
    arr.flush()
    del arr
    rc, out, err, _ = mpirun(4, os.path.join(HERE, "mpi", "memory_check.py"), path, timeout=600)
    assert rc == 0, err[-2000:]
    rows = [l for l in out.splitlines() if l.startswith("rank ")]
    assert len(rows) == 4
    for line in rows:
        added, total = float(line.split()[3]), float(line.split()[-3])
        assert added < 0.4 * total, line


@pytest.mark.parametrize("n", [2, 3, 4])
def test_sort_first_equals_serial_under_mpiexec(n):
    rc, out, err, _ = mpirun(n, os.path.join(HERE, "mpi", "sortfirst_check.py"))
    assert rc == 0, out[-2000:] + err[-2000:]
    lines = [l for l in out.splitlines() if f"N={n}" in l]
    assert len(lines) == 6 and all(l.endswith("ok") for l in lines)


def test_a_killed_sort_first_worker_ends_the_run():
    rc, out, err, seconds = mpirun(3, os.path.join(HERE, "mpi", "sortfirst_check.py"), "--kill", 2, timeout=60)
    assert rc != 0 and seconds < 30
    assert "Killed" in out + err or "BAD TERMINATION" in out + err


def test_cli_renders_sort_first(tmp_path):
    out = tmp_path / "sf.png"
    rc, so, se, _ = mpirun(3, "-m", "diaphane", "render", "--demo", "marschner-lobb", "--demo-size", 40,
                           "--size", "64x48", "--parallel", "sort-first", "--scheme", "pipelined", "-o", out)
    assert rc == 0, se
    ref = tmp_path / "ref.png"
    r = subprocess.run([sys.executable, "-m", "diaphane", "render", "--demo", "marschner-lobb", "--demo-size", "40",
                        "--size", "64x48", "-o", str(ref)], capture_output=True)
    assert r.returncode == 0
    assert out.read_bytes() == ref.read_bytes(), "sort-first frames are exact: the PNGs are identical"


@pytest.mark.parametrize("mode", ["sort-last", "sort-first"])
def test_serve_under_mpiexec(mode):
    """Rank 0 serves, every rank renders; sort-last frames arrive as one piece per
    rank (16-row aligned strips each rank compressed), assembled by the client."""
    websockets = pytest.importorskip("websockets")
    pytest.importorskip("aiohttp")
    import asyncio
    import json as _json

    from diaphane.view import protocol
    exe = MPIEXEC if os.path.exists(MPIEXEC) else shutil.which("mpiexec")
    p = subprocess.Popen([exe, "-n", "3", sys.executable, "-m", "diaphane", "serve", "--demo", "marschner-lobb",
                          "--demo-size", "40", "--port", "0", "--parallel", mode, "--size", "96x80",
                          "--early-termination", "off"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, RAYON_NUM_THREADS="1"))
    try:
        line = p.stdout.readline()
        url = line.split()[2]
        port, token = url.split(":")[2].split("/")[0], url.split("token=")[1]

        async def body():
            async with websockets.connect(f"ws://127.0.0.1:{port}/ws?token={token}", max_size=None) as ws:
                info = _json.loads(await ws.recv())
                await ws.send(_json.dumps({"type": "settings", "codec": "raw", "seq": 1}))
                pieces = []
                while True:
                    m = await asyncio.wait_for(ws.recv(), 60)
                    if isinstance(m, str):
                        continue
                    f = protocol.unpack_frame(m)
                    if f["seq"] >= 1 and f["level"] == 1:
                        pieces.append(f)
                        if len(pieces) == f["pieces"]:
                            return info, pieces

        info, pieces = asyncio.run(body())
    finally:
        p.terminate()
        p.wait(10)
    if mode == "sort-last":
        assert len(pieces) == 3 and all(f["y"] % 16 == 0 for f in pieces)
    img = np.zeros((80, 96, 3), np.uint8)
    for f in pieces:
        img[f["y"]:f["y"] + f["h"], f["x"]:f["x"] + f["w"]] = np.frombuffer(f["payload"], np.uint8).reshape(
            f["h"], f["w"], 3)
    import diaphane
    from diaphane.model.camera import Camera
    from diaphane.view.state import initial_state
    vol = diaphane.datasets.marschner_lobb(40)
    s0 = initial_state(vol, (96, 80))
    ref = diaphane.render(vol, Camera.from_dict(info["state"]["camera"]), s0.transfer_function(), 96, 80,
                          early_termination=None).to_uint8(s0.background)
    assert np.abs(img.astype(int) - ref.astype(int)).max() <= 1
