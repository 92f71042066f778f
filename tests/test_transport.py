"""Image transport: every codec of the table round-trips (the lossless ones bit
for bit), the compositing wire's codecs give the float32 image bit for bit
(float16 within its stated bound), pieces are compressed where the pixels are
(sort-first workers, sort-last ranks, group members), and PNG frames joined
from bands deflated on different ranks are valid PNGs of the whole frame."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

import diaphane
from diaphane import _native
from diaphane.drivers import open_driver
from diaphane.errors import SceneError
from diaphane.model.image import Partial
from diaphane.transport import run_threads
from diaphane.transport import wire
from diaphane.transport.pngstrips import assemble, encode_band

from conftest import smooth_field

codecs = pytest.importorskip("diaphane.transport.codecs")
for _mod in ("lz4", "zstandard", "simplejpeg"):
    pytest.importorskip(_mod, reason=f"pip install 'diaphane[serve]' for the {_mod} codecs")


def frame_like(h=72, w=88, seed=0):
    """8-bit RGB with smooth structure and an empty (background) border, like a rendered frame."""
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot((xx - w / 2) / w, (yy - h / 2) / h)
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float64)
    img[..., 0] = 200 * np.exp(-8 * r * r)
    img[..., 1] = 120 + 80 * np.sin(xx / 7.0) * (r < 0.4)
    img[..., 2] = 60 * (r < 0.35) + rng.normal(0, 2, (h, w))
    img[r > 0.45] = (13, 15, 20)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("name", list(codecs.CODECS))
def test_every_codec_round_trips(name):
    c = codecs.CODECS[name]
    rgb = frame_like()
    data = codecs.encode(name, rgb, quality=90, level=None)
    back = codecs.decode(name, data, rgb.shape[1], rgb.shape[0])
    assert back.shape == rgb.shape and back.dtype == np.uint8
    if c.lossless:
        assert np.array_equal(back, rgb), f"{name} is lossless: the rows come back bit for bit"
    else:
        # JPEG q90 of this frame (sharp rim, noise, 4:2:0 chroma): PSNR ≈ 30 dB, q50 ≈ 28 dB;
        # the bound says "a faithful picture", and lower quality must cost fidelity
        psnr = 10 * np.log10(255.0 ** 2 / ((back.astype(float) - rgb) ** 2).mean())
        low = codecs.decode(name, codecs.encode(name, rgb, quality=50), rgb.shape[1], rgb.shape[0])
        psnr_low = 10 * np.log10(255.0 ** 2 / ((low.astype(float) - rgb) ** 2).mean())
        assert 28.5 < psnr < 60 and psnr_low < psnr, (name, psnr, psnr_low)
    assert codecs.BY_ID[c.id] is c
    shown, payload = codecs.for_browser(name, data, rgb.shape[1], rgb.shape[0])
    assert codecs.CODECS[shown].browser
    assert np.array_equal(codecs.decode(shown, payload, rgb.shape[1], rgb.shape[0]), back)


def test_two_phase_codecs_hold_the_jpeg_inside_and_levels_matter():
    rgb = frame_like(128, 128)
    jpeg = codecs.encode("jpeg", rgb, quality=80)
    for name in ("jpeg+lz4", "jpeg+zstd"):
        data = codecs.encode(name, rgb, quality=80)
        assert codecs.for_browser(name, data, 128, 128) == ("jpeg", jpeg)
    fast, small = codecs.encode("zstd", rgb, level=1), codecs.encode("zstd", rgb, level=19)
    assert len(small) <= len(fast)
    assert len(codecs.encode("zstd", rgb)) < rgb.nbytes / 2, "a frame with a flat background compresses"


@pytest.mark.parametrize("call, words", [
    (lambda: codecs.codec("lzo"), "unknown codec 'lzo'"),
    (lambda: codecs.encode("jpeg", frame_like(), quality=0), "quality"),
    (lambda: codecs.encode("zstd", frame_like(), level=99), "level"),
    (lambda: codecs.encode("png", np.zeros((4, 4), np.uint8)), "H×W×3"),
    (lambda: codecs.decode("raw", b"123", 2, 2), "raw piece"),
])
def test_bad_codec_arguments_are_named(call, words):
    with pytest.raises(SceneError, match=words):
        call()


def test_byte_shuffle_is_inverted_exactly():
    src = np.random.default_rng(3).integers(0, 256, 4 * 1001, dtype=np.uint8)
    sh, back = np.empty_like(src), np.empty_like(src)
    _native.byte_shuffle(src, 4, sh, False)
    assert np.array_equal(sh[:1001], src[0::4]) and np.array_equal(sh[1001:2002], src[1::4])
    _native.byte_shuffle(sh, 4, back, True)
    assert np.array_equal(back, src)
    with pytest.raises(SceneError):
        _native.byte_shuffle(src[:7], 4, back[:7], False)


# -- the compositing wire ------------------------------------------------------------

def partial(kind, fill, seed=1, size=(40, 30)):
    w, h = size
    rng = np.random.default_rng(seed)
    mask = rng.random((h, w)) < fill
    if kind == "color":
        a = (rng.random((h, w, 1)) * 0.9).astype(np.float32)
        rgba = np.concatenate([rng.random((h, w, 3)).astype(np.float32) * a, a], axis=2) * mask[..., None]
        return Partial("composite", "color", (3, 2, 3 + w, 2 + h), (50, 40), None, rgba=rgba.astype(np.float32))
    value = (rng.normal(100, 30, (h, w)) * mask).astype(np.float32)
    count = (mask * rng.integers(1, 9, (h, w))).astype(np.uint32)
    return Partial("mip", "scalar", (3, 2, 3 + w, 2 + h), (50, 40), None, value=value, count=count)


@pytest.mark.parametrize("codec", list(wire.WIRE_CODECS))
@pytest.mark.parametrize("kind", ["color", "scalar"])
@pytest.mark.parametrize("fill", [0.2, 0.95])  # run-coded and dense
def test_wire_codecs_round_trip(codec, kind, fill):
    p = partial(kind, fill)
    rect = (5, 4, 40, 31)
    out = np.empty(wire.max_message_bytes(rect, kind), np.uint8)
    msg = wire.encode(p, rect, (1, 3), out, codec, wire.Scratch())
    assert wire.encoded_size(out) == msg.nbytes
    q, span = wire.decode(msg.copy(), p.method, p.size, wire.Scratch(), ("t",))
    assert span == (1, 3) and tuple(q.rect) == rect
    sl = (slice(2, 29), slice(2, 37))
    if kind == "color":
        got, want = q.rgba, p.rgba[sl]
        if wire.WIRE_CODECS[codec].half:
            assert np.abs(got - want).max() <= 2.0 ** -12  # one rounding to float16 of values in [0, 1]
            return
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    else:  # scalar partials always travel as float32; an empty pixel is count 0 (its value is not sent)
        assert np.array_equal(q.count, p.count[sl])
        hit = p.count[sl] > 0
        assert np.array_equal(q.value[hit].view(np.uint32), p.value[sl][hit].view(np.uint32))


@pytest.mark.parametrize("codec", list(wire.WIRE_CODECS))
@pytest.mark.parametrize("kind", ["color", "scalar"])
@pytest.mark.parametrize("fill", [0.2, 0.95])  # run-coded and dense
def test_placing_a_piece_equals_blending_it_into_a_new_frame(codec, kind, fill):
    """``wire.place`` (how the display rank gathers) writes the same bits into a
    fresh frame as decoding the message and blending it in front; a message whose
    rectangle is not the one expected is refused with both named."""
    from diaphane.composite.blend import blend_into, empty_partial
    p = partial(kind, fill)
    rect = (5, 4, 40, 31)
    out = np.empty(wire.max_message_bytes(rect, kind), np.uint8)
    msg = wire.encode(p, rect, (1, 3), out, codec, wire.Scratch()).copy()
    want = empty_partial(p.method, p.size)
    q, _ = wire.decode(msg, p.method, p.size, wire.Scratch(), ("t",))
    blend_into(want, q, src_in_front=True)
    got = empty_partial(p.method, p.size)
    assert wire.place(msg, got, wire.Scratch(), ("t",), expect=rect) == (rect, (1, 3))
    if kind == "color":
        assert np.array_equal(got.rgba.view(np.uint32), want.rgba.view(np.uint32))
    else:
        assert np.array_equal(got.count, want.count)
        assert np.array_equal(got.value.view(np.uint32), want.value.view(np.uint32))
    with pytest.raises(diaphane.errors.ParallelError, match=r"covers \(5, 4, 40, 31\).*expects \(5, 4, 40, 30\)"):
        wire.place(msg, empty_partial(p.method, p.size), wire.Scratch(), ("t",), expect=(5, 4, 40, 30))


@pytest.mark.parametrize("kind", ["color", "scalar"])
def test_copying_into_a_new_region_equals_blending_there(kind):
    """``copy_into`` (a rank's own partial into its first region, what it keeps
    into the next round's, its piece into the frame) writes the bits that
    blending into the same new region writes, on any overlap, bounding box too."""
    from diaphane.composite.blend import blend_into, copy_into, empty_partial
    p = partial(kind, 0.6)
    p.bbox = (10, 8, 30, 20)
    for rect in [(0, 0, 50, 40), (5, 4, 40, 31), (20, 10, 60, 45), (40, 30, 50, 40)]:
        want, got = empty_partial(p.method, p.size, rect), empty_partial(p.method, p.size, rect)
        blend_into(want, p, src_in_front=True)
        copy_into(got, p)
        assert got.bbox == want.bbox == (10, 8, 30, 20)
        if kind == "color":
            assert np.array_equal(got.rgba.view(np.uint32), want.rgba.view(np.uint32)), rect
        else:
            assert np.array_equal(got.count, want.count), rect
            assert np.array_equal(got.value.view(np.uint32), want.value.view(np.uint32)), rect


def test_unknown_wire_codec_is_refused():
    with pytest.raises(SceneError, match="wire codec 'gzip'"):
        wire.wire_codec("gzip")


W, H = 45, 37


@pytest.fixture(scope="module")
def vol():
    return diaphane.Volume(smooth_field((19, 17, 15), seed=4), spacing=(1.0, 0.9, 1.1))


@pytest.mark.parametrize("n", [4, 5])
@pytest.mark.parametrize("strategy", ["binary-swap", "radix-k", "direct-send"])
def test_compressed_compositing_equals_float32(vol, n, strategy):
    cams = [diaphane.Camera.fit(vol, azimuth=a, elevation=15) for a in (10, 130)]
    scenes = [diaphane.Scene(c, None, W, H, early_termination=None, method=m) for c in cams
              for m in ("composite", "mip")]

    def body(comm, codec):
        # static planes: dynamic balancing by measured time would give each run its own bricks
        with open_driver(comm, vol, "sort-last", strategy=strategy, wire_codec=codec, balance="static") as d:
            out = d.frames(scenes)
            return out, [r["rounds"] for r in d.records]

    ref, _ = run_threads(n, body, "none")[0]
    for codec, c in wire.WIRE_CODECS.items():
        got, rounds = run_threads(n, body, codec)[0]
        for k, (a, b) in enumerate(zip(got, ref)):
            if c.half and scenes[k].method == "composite":
                bound = wire.half_error_bound(rounds[k])
                err = np.abs(a.rgba - b.rgba).max()
                assert err <= bound, f"{codec} N={n}: {err:.3g} > {bound:.3g}"
                assert err > 0, "float16 is lossy: a zero error means it did not travel as float16"
            else:  # lossless: the same pieces merged in the same fixed sequence, whatever their arrival
                assert np.array_equal(a.rgba, b.rgba), f"{codec} N={n} {scenes[k].method}: not bit-exact"


# -- PNG from bands ---------------------------------------------------------------------

def png_chunks(data: bytes) -> dict:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    o, out = 8, {}
    while o < len(data):
        n, = struct.unpack(">I", data[o:o + 4])
        kind, body = data[o + 4:o + 8], data[o + 8:o + 8 + n]
        assert struct.unpack(">I", data[o + 8 + n:o + 12 + n])[0] == zlib.crc32(kind + body), kind
        out[kind] = body
        o += 12 + n
    return out


def test_png_joined_from_bands_is_the_frame():
    rgb = frame_like(70, 53)
    cuts = [0, 16, 32, 48, 70]
    bands = [(a, encode_band(rgb[a:b])) for a, b in zip(cuts, cuts[1:])]
    png = assemble(53, 70, bands[::-1])  # any order
    zlib.decompress(png_chunks(png)[b"IDAT"])  # the joined stream and its Adler-32 are valid zlib
    assert np.array_equal(_native.decode_png(png), rgb)


def test_png_rows_no_band_covers_are_background():
    rgb = frame_like(40, 20)
    png = assemble(20, 40, [(8, encode_band(rgb[8:24]))], background=(1, 2, 3))
    want = rgb.copy()
    want[:8] = (1, 2, 3)
    want[24:] = (1, 2, 3)
    assert np.array_equal(_native.decode_png(png), want)
    with pytest.raises(SceneError, match="overlap"):
        assemble(20, 40, [(0, encode_band(rgb[0:16])), (8, encode_band(rgb[8:24]))])


# -- pieces compressed where the pixels are -------------------------------------------

def raw_encoder(img, scene, tag):
    assert tag == "t", "the source's tag reaches the rank that encodes"
    return codecs.encode("zstd", img.to_uint8(scene.background))


class Tagged(diaphane.drivers.ListSource):
    def tag(self, scene):
        return "t"


def pieces_of(n, source, mode, scenes, **options):
    """Every rank encodes what it owns; rank 0's frames (pieces and records)."""
    def body(comm):
        frames = []
        with open_driver(comm, source, mode, **options) as d:
            d.follow(Tagged(scenes) if comm.rank == 0 else None, frames.append, encode=raw_encoder)
        return frames
    return run_threads(n, body)[0]


def assembled(frame):
    w, h = frame.scene.size
    out = np.zeros((h, w, 3), np.uint8)
    covered = np.zeros((h, w), int)
    for p in frame.pieces:
        x0, y0, x1, y1 = p.rect
        out[y0:y1, x0:x1] = codecs.decode("zstd", p.data, x1 - x0, y1 - y0)
        covered[y0:y1, x0:x1] += 1
    assert (covered == 1).all(), "the pieces tile the frame, each pixel once"
    return out


@pytest.mark.parametrize("mode, n, options", [
    ("sort-first", 3, {}), ("sort-first", 4, {"division": "tiles", "tile": (16, 16)}), ("sort-last", 3, {}),
])
def test_each_rank_compresses_its_own_piece(vol, mode, n, options):
    scenes = [diaphane.Scene(diaphane.Camera.fit(vol, azimuth=a), None, W, H, early_termination=None)
              for a in (0, 70)]
    frames = pieces_of(n, vol, mode, scenes, **options)
    assert len(frames) == 2
    for fr, sc in zip(frames, scenes):
        ref = diaphane.render(vol, scene=sc)
        assert np.array_equal(assembled(fr), ref.to_uint8(sc.background))
        assert len(fr.pieces) >= n - 1
        enc = {r["rank"]: r.get("encode", 0.0) for r in fr.records}
        if mode == "sort-first":  # the console only forwards: the workers that rendered encoded
            # (with tiles handed out by demand a worker slowed by the machine may get none)
            busy = [r["rank"] for r in fr.records if r["rank"] and r.get("share", 0) > 0]
            assert enc[0] == 0.0 and busy and all(enc[w] > 0 for w in busy)
        else:
            assert all(enc[r] > 0 for r in range(n))


def test_group_members_compress_their_group_pieces():
    arr = diaphane.datasets.time_varying_array(20, 4)
    from diaphane.io.series import ArraySeries
    ser = ArraySeries(arr, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    v0 = diaphane.Volume(arr[0])
    scenes = [diaphane.Scene(diaphane.Camera.fit(v0, azimuth=20 * t), None, W, H, time_step=t,
                             early_termination=None) for t in range(4)]
    frames = pieces_of(4, ser, "groups", scenes, groups=2, inner="sort-last")
    assert [f.scene.time_step for f in frames] == [0, 1, 2, 3]
    for fr in frames:
        assert len(fr.pieces) == 2, "both ranks of the frame's group sent a band"
        ref = diaphane.render(diaphane.Volume(arr[fr.scene.time_step]),
                              scene=fr.scene.replace(transfer_function=frames[0].scene.transfer_function))
        assert np.array_equal(assembled(fr), ref.to_uint8(fr.scene.background))


def test_animate_video_from_pieces_compressed_on_the_ranks(tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="pip install 'diaphane[video]'")
    import subprocess
    import sys
    out = tmp_path / "movie.mp4"
    r = subprocess.run([sys.executable, "-m", "diaphane", "animate", "--demo", "time-varying", "--demo-size", "20",
                        "--demo-steps", "6", "--size", "48x32", "--ranks", "3", "--parallel", "sort-first", "-o",
                        str(out), "-q"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    assert tuple(meta["size"]) == (48, 32)
    assert sum(1 for _ in reader) == 6


# -- adaptive quality -------------------------------------------------------------------

class _Tag:
    def __init__(self, codec, quality=80, level=0):
        self.codec, self.quality, self.level = codec, quality, level


class _Frame:
    def __init__(self, codec, quality, size, render, encode):
        self.tag = _Tag(codec, quality)
        self.scene = diaphane.Scene(None, None, *size)
        self.stage_seconds = {"render": render, "composite": 0.0, "encode": encode}


def test_adaptive_quality_follows_the_link():
    from diaphane.view.adaptive import Adaptive
    size = (512, 512)
    mbit = lambda m: {"bytes_per_s": m * 1e6 / 8}  # noqa: E731
    a = Adaptive(15)
    a.observe(_Frame("jpeg", 80, (256, 256), 0.004, 0.0002), 9000)     # cheap renders, ~0.14 B/px JPEG
    a.observe(_Frame("png", 0, (512, 512), 0.016, 0.008), 180000)
    fast, mid, slow, crawl = (a.choose(size, mbit(m)) for m in (1000, 100, 10, 1))
    assert (fast.codec, fast.scale) == ("png", 1.0), "a fast link gets lossless frames even while moving"
    assert slow.codec == "jpeg" and slow.predicted_fps >= 15
    assert crawl.scale < slow.scale or crawl.quality < slow.quality
    order = [(c.scale ** 2) * {"png": 1.0}.get(c.codec, c.quality / 100) for c in (fast, mid, slow, crawl)]
    assert order == sorted(order, reverse=True), "a slower link never gets a better picture"
    # JPEG turns out four times larger than thought: the choice at 10 Mbit/s gets cheaper
    b = Adaptive(15)
    b.observe(_Frame("jpeg", 80, (256, 256), 0.004, 0.0002), 36000)
    b.observe(_Frame("png", 0, (512, 512), 0.016, 0.008), 180000)
    heavy = b.choose(size, mbit(10))
    assert heavy.scale ** 2 * heavy.quality < slow.scale ** 2 * slow.quality
    # without any link measurement the job's own speed decides
    assert a.choose(size, {"bytes_per_s": None}).predicted_fps >= 15


def test_link_meter_takes_the_send_buffer_out_of_the_rate():
    """Every send's first bytes leave at once (a socket's buffer, a token
    bucket's burst: here 1500 bytes over a 500 kB/s link), so small moving
    frames look faster than the link; a still frame among them gives the
    marginal rate, which holds after it has left the window."""
    from diaphane.view.hub import LinkMeter
    rate, burst = 500e3, 1500.0
    send = lambda b: max(b - burst, 0.0) / rate  # noqa: E731
    plain, fitted = LinkMeter(), LinkMeter()
    plain.record(9000, send(9000))
    assert plain.rate == pytest.approx(9000 / 7500 * rate), "small frames alone: the buffer cannot be told apart"
    fitted.record(150000, send(150000))                      # the still refinement
    for i in range(3 * LinkMeter.WINDOW):                     # then moving frames of 8.5-9.2 kB
        b = 8500 + 700 * (i % 5) / 4
        fitted.record(b, send(b))
        assert fitted.rate == pytest.approx(rate, rel=0.01), (i, fitted.rate)
    assert len(fitted.recent) == LinkMeter.WINDOW
    # a link that gets slower is followed by the plain ratio (the lower of the two)
    for _ in range(10):
        fitted.record(9000, 9000 / (rate / 4))
    assert fitted.rate == pytest.approx(rate / 4, rel=0.05)
