"""`diaphane relay` with jobs that connect out to it (`diaphane serve --relay`, one
process and `mpiexec -n 3`) and viewers that attach to it (Python WebSocket
clients): both viewers get whole frames; one that stops reading does not stop
the other; a killed job tells the viewers and a restarted one serves them again
on the same connection, with the control state they had chosen; a wrong
secret or token is refused; the secret file is private."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest

websockets = pytest.importorskip("websockets", reason="pip install websockets for the protocol tests")
pytest.importorskip("aiohttp", reason="pip install aiohttp to run the relay")

import diaphane  # noqa: E402
from diaphane.view import protocol  # noqa: E402
from diaphane.view.relay import Controls, read_secret  # noqa: E402

from conftest import MPIEXEC, mpi_missing  # noqa: E402

PY = [sys.executable, "-m", "diaphane"]
ENV = dict(os.environ, RAYON_NUM_THREADS="1")


class RelayProcess:
    """`diaphane relay --port 0 --secret-file FILE` and the URL it printed."""

    def __init__(self, secret_file, *args):
        self.secret_file = str(secret_file)
        self.p = subprocess.Popen(PY + ["relay", "--port", "0", "--secret-file", self.secret_file, *map(str, args)],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        line = self.p.stdout.readline()
        if not line.startswith("diaphane viewer:"):
            self.stop()
            raise AssertionError(f"no URL printed: {line!r} {self.p.stderr.read()[-2000:]}")
        url = line.split()[2]
        self.port, self.token = int(url.split(":")[2].split("/")[0]), url.split("token=")[1]
        self.address = f"127.0.0.1:{self.port}"

    def stop(self):
        self.p.terminate()
        try:
            self.p.wait(10)
        except subprocess.TimeoutExpired:
            self.p.kill()

    async def connect(self, token=None, max_queue=16, rcvbuf=None):
        sock = None
        if rcvbuf is not None:  # a small, fixed receive buffer (no autotuning): a reader that stops is felt soon
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            sock.connect(("127.0.0.1", self.port))
        ws = await websockets.connect(f"ws://127.0.0.1:{self.port}/ws?token={token or self.token}", max_size=None,
                                      max_queue=max_queue, sock=sock)
        first = json.loads(await ws.recv())
        return ws, first


class Job:
    """`[mpiexec -n N] diaphane serve ... --relay ADDRESS --secret-file FILE`, attached."""

    def __init__(self, relay, *args, ranks=1, secret_file=None, wait=True, env=None):
        cmd = PY + ["serve", *map(str, args), "--relay", relay.address]
        if secret_file is not False:
            cmd += ["--secret-file", str(secret_file or relay.secret_file)]
        if ranks > 1:
            exe = MPIEXEC if os.path.exists(MPIEXEC) else shutil.which("mpiexec")
            cmd = [exe, "-n", str(ranks)] + cmd
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env or ENV,
                                  start_new_session=True)
        if wait:
            line = self.p.stdout.readline()
            if not line.startswith("diaphane: serving through the relay"):
                self.kill()
                raise AssertionError(f"job did not attach: {line!r} {self.p.stderr.read()[-2000:]}")

    def kill(self):
        """End the job as a crash would (every process of it, the launcher included)."""
        try:
            os.killpg(self.p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.p.wait(10)


async def whole_frame(ws, pred=lambda f: True, timeout=60.0, texts=None):
    """The next whole frame (its pieces) that satisfies ``pred``; text messages go to ``texts``."""
    deadline = time.monotonic() + timeout
    pieces: dict[int, list] = {}
    while True:
        m = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
        if isinstance(m, str):
            if texts is not None:
                texts.append(json.loads(m))
            continue
        f = protocol.unpack_frame(m)
        got = pieces.setdefault(f["frame"], [])
        got.append(f)
        assert len(pieces) == 1, "the relay forwards whole frames, one after the other"
        if len(got) == f["pieces"]:
            del pieces[f["frame"]]
            assert sorted(p["piece"] for p in got) == list(range(f["pieces"]))
            if pred(f):
                return got


async def text_where(ws, pred, timeout=30.0):
    deadline = time.monotonic() + timeout
    while True:
        m = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
        if isinstance(m, str) and pred(json.loads(m)):
            return json.loads(m)


def run(coro, timeout=240):
    return asyncio.run(asyncio.wait_for(coro, timeout))


@pytest.fixture
def relay(tmp_path):
    r = RelayProcess(tmp_path / "secret")
    yield r
    r.stop()


def ranks_or_skip(ranks):
    if ranks > 1 and mpi_missing():
        pytest.skip(mpi_missing())


@pytest.mark.parametrize("ranks", [1, pytest.param(3, marks=pytest.mark.mpi)])
def test_two_viewers_get_whole_frames_and_a_stalled_one_does_not_hold_the_other(relay, ranks):
    """Viewer A stops reading while B turns the view: B's round trips (camera
    change → frame showing it) go on, and the relay drops A's stale frames
    instead of queueing them.  Raw 512² frames (786 KB each), so that A's
    side fills up within the test."""
    ranks_or_skip(ranks)
    mode = ["--parallel", "sort-last"] if ranks > 1 else []
    job = Job(relay, "--demo", "marschner-lobb", "--demo-size", 32, "--size", "512x512", *mode, ranks=ranks)
    try:
        async def body():
            a, info = await relay.connect(max_queue=1, rcvbuf=1 << 16)  # A's client reads ahead one message
            b, _ = await relay.connect()
            assert info["type"] == "info" and info["job"] is True and info["dims"] == [32, 32, 32]
            await b.send(json.dumps({"type": "settings", "codec": "raw", "seq": 1}))
            fa = await whole_frame(a, lambda f: f["seq"] >= 1)
            fb = await whole_frame(b, lambda f: f["seq"] >= 1)
            if ranks > 1:
                assert len(fa) == len(fb) == ranks, "every rank's piece, as one frame"
            assert fa[0]["codec"] == "raw" and sum(p["nbytes"] for p in fa) == 512 * 512 * 3
            # A stops reading now; B goes on for 60 round trips (the kernel takes ~20 MB of A's
            # frames on loopback before A's side is full)
            cam = diaphane.Camera.from_dict(info["state"]["camera"])
            for i in range(60):
                cam = cam.orbit(3, 0)
                await b.send(protocol.camera_message(cam, 10 + i, interacting=False))
                got = await whole_frame(b, lambda f, s=10 + i: f["seq"] >= s)
                assert got[0]["seq"] == 10 + i
            await b.send(json.dumps({"type": "ping", "seq": 99}))
            pong = await text_where(b, lambda m: m["type"] == "pong")
            await a.close()
            await b.close()
            return pong

        pong = run(body())
    finally:
        job.kill()
    assert pong["stats"]["frames"] >= 61
    assert pong["stats"]["incomplete"] == 0 and pong["stats"]["bad_pieces"] == 0
    assert pong["stats"]["link"]["dropped"] > 0, "the stalled viewer's stale frames were dropped, not queued"


def test_a_killed_job_is_reported_and_a_restarted_one_serves_the_same_viewer(relay):
    args = ("--demo", "marschner-lobb", "--demo-size", 24, "--size", "64x64")
    job = Job(relay, *args)
    try:
        async def body():
            ws, info = await relay.connect()
            await whole_frame(ws)
            # the viewer's choices, kept by the relay: a size and the raw codec
            await ws.send(json.dumps({"type": "settings", "size": [80, 72], "codec": "raw", "seq": 5}))
            await whole_frame(ws, lambda f: f["seq"] >= 5 and f["level"] == 1)
            job.kill()
            gone = await text_where(ws, lambda m: m.get("job") is False)
            assert "job disconnected" in gone["message"]
            # a viewer that arrives now is told nobody renders, and keeps its page
            late, hello = await relay.connect()
            assert hello["type"] == "info" and hello["job"] is False
            again = Job(relay, *args)
            try:
                new_info = await text_where(ws, lambda m: m["type"] == "info")
                assert new_info["job"] is True
                f = await whole_frame(ws, lambda f: f["level"] == 1)
                fl = await whole_frame(late, lambda f: f["level"] == 1)
            finally:
                again.kill()
            await ws.close()
            await late.close()
            return f, fl

        f, fl = run(body())
    finally:
        job.kill()
    for got in (f, fl):
        assert (got[0]["full_w"], got[0]["full_h"], got[0]["codec"]) == (80, 72, "raw"), \
            "the restarted job got the viewers' control state replayed"


def test_wrong_secret_wrong_token_and_public_secret_files_are_refused(relay, tmp_path):
    bad = tmp_path / "other"
    bad.write_text("not-the-secret\n")
    bad.chmod(0o600)
    job = Job(relay, "--demo", "marschner-lobb", "--demo-size", 16, secret_file=bad, wait=False)
    out, err = job.p.communicate(timeout=60)
    assert job.p.returncode == 2
    lines = err.strip().splitlines()
    assert lines == [f"diaphane: error: wrong job secret: the relay at {relay.address} holds another one "
                     f"(check --secret-file or DIAPHANE_RELAY_SECRET)"], err
    # the secret in the environment instead of a file (never on the command line)
    env = dict(ENV, DIAPHANE_RELAY_SECRET="also-wrong")
    job = Job(relay, "--demo", "marschner-lobb", "--demo-size", 16, secret_file=False, wait=False, env=env)
    _, err = job.p.communicate(timeout=60)
    assert job.p.returncode == 2 and "wrong job secret" in err
    env = dict(ENV, DIAPHANE_RELAY_SECRET=read_secret(relay.secret_file))
    job = Job(relay, "--demo", "marschner-lobb", "--demo-size", 16, secret_file=False, env=env)
    job.kill()
    # the relay made its secret private; a readable one is refused by name
    assert stat.S_IMODE(os.stat(relay.secret_file).st_mode) == 0o600
    bad.chmod(0o644)
    job = Job(relay, "--demo", "marschner-lobb", secret_file=bad, wait=False)
    _, err = job.p.communicate(timeout=60)
    assert job.p.returncode == 2 and "other users may read this secret file (mode 0644)" in err
    # viewers need the token
    with pytest.raises(urllib.error.HTTPError) as exc:
        urllib.request.urlopen(f"http://127.0.0.1:{relay.port}/api/info?token=nope", timeout=10)
    assert exc.value.code == 403

    async def ws_refused():
        with pytest.raises(websockets.exceptions.InvalidStatus):
            await relay.connect(token="nope")
    run(ws_refused(), 30)


def test_viewers_before_any_job_wait_and_bad_messages_are_refused(relay):
    async def body():
        ws, first = await relay.connect()
        assert first["type"] == "waiting"
        await ws.send('{"type": "settings", "path": "/etc/passwd"}')
        err = await text_where(ws, lambda m: m["type"] == "error")
        assert "unknown field" in err["message"]
        await ws.send(json.dumps({"type": "settings", "size": [96, 64], "seq": 3}))  # kept for the job to come
        job = Job(relay, "--demo", "marschner-lobb", "--demo-size", 16, "--size", "48x48")
        try:
            f = await whole_frame(ws, lambda f: f["level"] == 1)
        finally:
            job.kill()
        await ws.close()
        return f

    f = run(body())
    assert (f[0]["full_w"], f[0]["full_h"]) == (96, 64) and f[0]["seq"] == 3


def test_controls_keep_the_latest_of_each_kind_in_order():
    c = Controls()
    c.record({"type": "settings", "seq": 1, "size": [64, 64]})
    c.record({"type": "camera", "seq": 2, "position": [1, 2, 3]})
    c.record({"type": "settings", "seq": 3, "codec": "png"})
    c.record({"type": "camera", "seq": 4, "position": [4, 5, 6]})
    assert c.replay() == [{"type": "settings", "seq": 3, "size": [64, 64], "codec": "png"},
                          {"type": "camera", "seq": 4, "position": [4, 5, 6]}]


def test_a_job_without_a_relay_or_a_bad_address_says_so(tmp_path):
    secret = tmp_path / "s"
    secret.write_text("x\n")
    secret.chmod(0o600)
    r = subprocess.run(PY + ["serve", "--demo", "marschner-lobb", "--relay", "127.0.0.1:1", "--secret-file",
                             str(secret)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot reach the relay at 127.0.0.1:1" in r.stderr
    r = subprocess.run(PY + ["serve", "--demo", "marschner-lobb", "--relay", "nohost", "--secret-file",
                             str(secret)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--relay must look like HOST:PORT" in r.stderr
    r = subprocess.run(PY + ["serve", "--demo", "marschner-lobb", "--relay", "127.0.0.1:1", "--secret-file",
                             str(tmp_path / "missing")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no such secret file" in r.stderr


def test_the_relay_refuses_a_job_that_cannot_prove_the_secret(relay):
    async def body():
        ws = await websockets.connect(f"ws://127.0.0.1:{relay.port}/job")
        await ws.send(json.dumps({"type": "hello-job", "version": 1, "nonce": "abc"}))
        challenge = json.loads(await ws.recv())
        assert challenge["type"] == "challenge" and challenge["proof"] != "abc"
        await ws.send(json.dumps({"type": "auth", "proof": "0" * 64}))
        answer = json.loads(await ws.recv())
        await ws.close()
        return answer

    assert run(body(), 30) == {"type": "refused", "message": "wrong job secret"}


def test_target_fps_over_a_throttled_relay_fits_moving_frames_to_the_link(tmp_path):
    """A 4 Mbit/s relay (token bucket) and --target-fps 8: once the link is
    measured, every moving frame fits the link's budget per frame
    (4e6 / 8 / 8 = 62.5 KB); the still frame is the lossless refinement at
    full size."""
    relay = RelayProcess(tmp_path / "secret", "--link-mbps", 4)
    job = Job(relay, "--demo", "marschner-lobb", "--demo-size", 32, "--size", "384x384", "--target-fps", 8)
    try:
        async def body():
            ws, info = await relay.connect()
            await whole_frame(ws)
            cam = diaphane.Camera.from_dict(info["state"]["camera"])
            moving = []
            for i in range(40):
                cam = cam.orbit(2, 0)
                await ws.send(protocol.camera_message(cam, 10 + i))
                moving.append(await whole_frame(ws, lambda f, s=10 + i: f["seq"] >= s))
            still = await whole_frame(ws, lambda f: f["level"] == 1 and f["seq"] >= 49)
            await ws.close()
            return moving, still

        moving, still = run(body())
    finally:
        job.kill()
        relay.stop()
    late = [m for m in moving[20:] if m[0]["level"] == 0]
    assert late, "frames while moving are coarse"
    budget = 4e6 / 8 / 8
    sizes = [sum(p["nbytes"] + protocol.HEADER_BYTES for p in m) for m in late]
    assert max(sizes) <= budget, (sizes, [(m[0]["codec"], m[0]["full_w"]) for m in late])
    assert (still[0]["codec"], still[0]["full_w"], still[0]["full_h"]) == ("png", 384, 384)
