"""The wire format of partial images: a small header and either dense pixels or,
where most of the rectangle is empty, run-length coded runs of empty /
non-empty pixels (raw bytes, never pickled), and the named scratch buffers they
are encoded into and decoded from (reused from frame to frame).

The pixels may travel compressed (:data:`WIRE_CODECS`, ``--wire-codec``): the
arrays byte-shuffled (byte k of every element together, so the slowly varying
exponent bytes of neighbouring floats line up) and then LZ4 or Zstandard —
bit-exact; or, opt-in, colour as float16 (lossy, bounded below), alone or
followed by the same lossless stage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParallelError, SceneError
from ..model.image import Partial

Rect = tuple[int, int, int, int]

HEADER_INTS = 16
MAGIC = 0x44494150  # "DIAP"
KIND = {"color": 0, "scalar": 1}
DENSE, RUNS = 0, 1
#: use run-length coding when fewer than this fraction of the pixels are non-empty
RLE_BELOW = 0.6


class Scratch:
    """Named buffers reused from frame to frame (grown, never shrunk)."""

    def __init__(self) -> None:
        self._bufs: dict[tuple, np.ndarray] = {}

    def get(self, key: tuple, nbytes: int) -> np.ndarray:
        b = self._bufs.get(key)
        if b is None or b.nbytes < nbytes:
            b = np.empty(max(nbytes, 64), np.uint8)
            self._bufs[key] = b
        return b[:nbytes]


@dataclass(frozen=True)
class WireCodec:
    """How the pixels of a compositing message travel.

    ``half``: premultiplied colour as float16, each value rounded with a relative
    error of at most u = 2^-11.  In one round, the operands merged into a pixel
    by "over" each carry that error in colour and alpha; since premultiplied
    colour never exceeds alpha, the colour errors add up to at most u·C and the
    alpha errors, through the transmittance of what lies behind, to at most u·A
    (C, A: the pixel's composite colour and alpha, ≤ 1), so a round adds at
    most 2u and the errors of earlier rounds pass through "over" with factors
    ≤ 1; the gather rounds the final piece once more (u).  Hence the final
    image is within (2 · rounds + 1) · 2^-11 of the float32 one per channel, to
    first order (docs/transport.md; tests/test_transport.py checks it).  Scalar
    partials (MIP, MinIP, average: values in data units) always travel as float32.
    ``stage``: the lossless byte compressor after shuffling (None: as they are).
    """

    name: str
    id: int
    half: bool
    stage: str | None

    @property
    def lossless(self) -> bool:
        return not self.half


WIRE_CODECS: dict[str, WireCodec] = {c.name: c for c in (
    WireCodec("none", 0, False, None),
    WireCodec("lz4", 1, False, "lz4"),
    WireCodec("zstd", 2, False, "zstd"),
    WireCodec("f16", 3, True, None),
    WireCodec("f16+lz4", 4, True, "lz4"),
    WireCodec("f16+zstd", 5, True, "zstd"),
)}
_WIRE_BY_ID = {c.id: c for c in WIRE_CODECS.values()}
#: float16's unit roundoff: the float16 wire's error per channel is at most (2 · rounds + 1) times this
HALF_UNIT_ROUNDOFF = 2.0 ** -11


def half_error_bound(rounds: int) -> float:
    """The float16 wire's bound on a final channel's error after ``rounds`` rounds and the gather."""
    return (2 * rounds + 1) * HALF_UNIT_ROUNDOFF


def wire_codec(name: str | None) -> WireCodec:
    """The entry of :data:`WIRE_CODECS` for ``name`` (None: uncompressed)."""
    c = WIRE_CODECS.get(str(name or "none").strip().lower())
    if c is None:
        raise SceneError(f"unknown wire codec {name!r}; choose one of {', '.join(WIRE_CODECS)}")
    return c


def max_message_bytes(rect: Rect, kind: str) -> int:
    """Upper bound of an encoded piece (run coding is used only when smaller than
    dense; a compressed payload may exceed its input by the compressors' bound)."""
    n = (rect[2] - rect[0]) * (rect[3] - rect[1]) * (16 if kind == "color" else 8)
    return HEADER_INTS * 4 + n + (n + 4 * n // 3) // 64 + 1024


def message_bytes(npix: int, nfull: int, nruns: int, kind: str = "color") -> int:
    """Bytes :func:`encode` produces for ``npix`` pixels of which ``nfull`` are
    non-empty, in ``nruns`` alternating runs (starting with an empty one): the
    message sizes a simulated schedule sends."""
    per = 16 if kind == "color" else 8
    if nfull < RLE_BELOW * npix:
        return HEADER_INTS * 4 + nruns * 4 + nfull * per
    return HEADER_INTS * 4 + npix * per


def _view(p: Partial, rect: Rect):
    x0, y0 = p.rect[0], p.rect[1]
    sl = (slice(rect[1] - y0, rect[3] - y0), slice(rect[0] - x0, rect[2] - x0))
    if p.kind == "color":
        return (p.rgba[sl],)
    return (p.value[sl], p.count[sl])


def _runs(mask: np.ndarray) -> np.ndarray:
    """Alternating empty / non-empty run lengths of a flat boolean mask, starting with empty."""
    m = mask.astype(np.int8)
    edges = np.flatnonzero(np.diff(m)) + 1
    bounds = np.concatenate(([0], edges, [m.size]))
    runs = np.diff(bounds).astype(np.uint32)
    if m.size and m[0]:
        runs = np.concatenate(([0], runs)).astype(np.uint32)
    return runs


def encode(p: Partial, rect: Rect, span: tuple[int, int], out: np.ndarray, codec: str | None = None,
           scratch: Scratch | None = None) -> np.ndarray:
    """Encode the pixels of ``rect`` of ``p`` into the byte buffer ``out`` (through
    the wire codec ``codec``, default none); returns the used part."""
    arrays = _view(p, rect)
    h, w = rect[3] - rect[1], rect[2] - rect[0]
    npix = h * w
    full = (arrays[0][..., 3] > 0) if p.kind == "color" else (arrays[1] > 0)
    nfull = int(np.count_nonzero(full))
    hdr = np.zeros(HEADER_INTS, np.int32)
    hdr[:9] = [MAGIC, KIND[p.kind], DENSE, *rect, *span]
    wc = wire_codec(codec)
    if nfull < RLE_BELOW * npix:
        runs = _runs(full.reshape(-1))
        hdr[2], hdr[9], hdr[10] = RUNS, runs.size, nfull
        parts = [hdr.view(np.uint8), runs.view(np.uint8)]
        # the non-empty pixels in row-major order, picked from the (strided) view itself:
        # reshaping a sub-rectangle's view first would copy all of it
        for a in arrays:
            parts.append(np.ascontiguousarray(a[full]).view(np.uint8).reshape(-1))
    else:
        hdr[10] = nfull
        if not wc.id:
            # dense and uncompressed: each array copied once, straight from its view of the
            # image (a sub-rectangle's rows are strided) into the buffer; a contiguous copy
            # first made every dense message cost an allocation and two copies
            n = hdr.nbytes + sum(a.nbytes for a in arrays)
            if n > out.nbytes:
                raise ParallelError(f"encoded piece of {n} bytes exceeds its {out.nbytes}-byte buffer")
            out[:hdr.nbytes] = hdr.view(np.uint8)
            o = hdr.nbytes
            for a in arrays:
                np.copyto(out[o:o + a.nbytes].view(a.dtype).reshape(a.shape), a)
                o += a.nbytes
            return out[:n]
        parts = [hdr.view(np.uint8)] + [np.ascontiguousarray(a).view(np.uint8).reshape(-1) for a in arrays]
    if wc.id:
        parts = _compress(wc, hdr, parts, p.kind, scratch or Scratch())
    n = sum(x.nbytes for x in parts)
    if n > out.nbytes:
        raise ParallelError(f"encoded piece of {n} bytes exceeds its {out.nbytes}-byte buffer")
    o = 0
    for x in parts:
        out[o:o + x.nbytes] = x.reshape(-1)
        o += x.nbytes
    return out[:n]


def decode(buf: np.ndarray, method: str, size: tuple[int, int], scratch: Scratch, key: tuple) -> tuple[Partial, tuple]:
    """A piece from its bytes: (partial covering its rect, span)."""
    hdr = buf[:HEADER_INTS * 4].view(np.int32)
    if hdr[0] != MAGIC:
        raise ParallelError("corrupt compositing message (bad magic number)")
    if hdr[11]:
        buf = _decompress(buf, scratch, key)
        hdr = buf[:HEADER_INTS * 4].view(np.int32)
    kind = "color" if hdr[1] == 0 else "scalar"
    rect = message_rect(buf)
    span = (int(hdr[7]), int(hdr[8]))
    h, w = rect[3] - rect[1], rect[2] - rect[0]
    npix = h * w
    body = buf[HEADER_INTS * 4:]
    if hdr[2] == DENSE:
        if kind == "color":
            rgba = body[:npix * 16].view(np.float32).reshape(h, w, 4)
            return Partial(method, kind, rect, size, rect, rgba=rgba), span
        value = body[:npix * 4].view(np.float32).reshape(h, w)
        count = body[npix * 4:npix * 8].view(np.uint32).reshape(h, w)
        return Partial(method, kind, rect, size, rect, value=value, count=count), span
    nruns, nfull = int(hdr[9]), int(hdr[10])
    runs = body[:nruns * 4].view(np.uint32)
    data = body[nruns * 4:]
    mask = _run_mask(runs)
    if kind == "color":
        dense = scratch.get(key + ("rgba",), npix * 16).view(np.float32).reshape(npix, 4)
        dense[:] = 0
        dense[mask] = data[:nfull * 16].view(np.float32).reshape(nfull, 4)
        return Partial(method, kind, rect, size, rect, rgba=dense.reshape(h, w, 4)), span
    value = scratch.get(key + ("value",), npix * 4).view(np.float32)
    count = scratch.get(key + ("count",), npix * 4).view(np.uint32)
    count[:] = 0
    value[mask] = data[:nfull * 4].view(np.float32)
    count[mask] = data[nfull * 4:nfull * 8].view(np.uint32)
    return Partial(method, kind, rect, size, rect, value=value.reshape(h, w), count=count.reshape(h, w)), span


def place(buf: np.ndarray, dst: Partial, scratch: Scratch, key: tuple,
          expect: Rect | None = None) -> tuple[Rect, tuple]:
    """Decode a colour piece straight into its rectangle of ``dst`` (a colour
    partial covering it, still transparent there): dense pixels are copied from
    the message, run-coded ones written where their runs say (the empty ones
    stay as they are); returns the piece's (rect, span).

    On a region that is still transparent this is what decoding and blending
    the piece in front would give, for finite pixels bit for bit (``f + (1 −
    a)·0 = f``), in one pass instead of the blend's read, modify and write of
    both images: the display rank gathers disjoint pieces (every plan's pieces
    tile its start region) this way.  Scalar pieces are decoded and blended
    (their identities are not zero), likewise into ``dst``.  ``expect``: the
    rectangle the piece must cover (the plan's), else an error names both."""
    hdr = buf[:HEADER_INTS * 4].view(np.int32)
    if hdr[0] != MAGIC:
        raise ParallelError("corrupt compositing message (bad magic number)")
    rect = message_rect(buf)
    if expect is not None and rect != tuple(expect):
        raise ParallelError(f"compositing message covers {rect}, the plan expects {tuple(expect)}")
    if hdr[1] != KIND["color"] or dst.kind != "color":
        from ..composite.blend import blend_into
        pc, span = decode(buf, dst.method, dst.size, scratch, key)
        blend_into(dst, pc, src_in_front=True)
        return rect, span
    if hdr[11]:
        buf = _decompress(buf, scratch, key)
        hdr = buf[:HEADER_INTS * 4].view(np.int32)
    span = (int(hdr[7]), int(hdr[8]))
    d = dst.rect
    if not (d[0] <= rect[0] and d[1] <= rect[1] and rect[2] <= d[2] and rect[3] <= d[3]):
        raise ParallelError(f"compositing message for rectangle {rect} lies outside the image's {tuple(d)}")
    h, w = rect[3] - rect[1], rect[2] - rect[0]
    npix = h * w
    view = dst.rgba[rect[1] - d[1]:rect[3] - d[1], rect[0] - d[0]:rect[2] - d[0]]
    body = buf[HEADER_INTS * 4:]
    if hdr[2] == DENSE:
        np.copyto(view, body[:npix * 16].view(np.float32).reshape(h, w, 4))
        return rect, span
    nruns, nfull = int(hdr[9]), int(hdr[10])
    runs = body[:nruns * 4].view(np.uint32)
    mask = _run_mask(runs).reshape(h, w)
    view[mask] = body[nruns * 4:nruns * 4 + nfull * 16].view(np.float32).reshape(nfull, 4)
    return rect, span


def message_rect(buf: np.ndarray) -> Rect:
    """The rectangle of the piece encoded at the start of ``buf`` (from its header)."""
    return tuple(int(v) for v in buf[:HEADER_INTS * 4].view(np.int32)[3:7])


def _run_mask(runs: np.ndarray) -> np.ndarray:
    """Which pixels are non-empty, from the lengths of alternating empty and non-empty runs."""
    n = runs.size
    return np.repeat(np.tile(np.array([False, True]), (n + 1) // 2)[:n], runs)


def run_coded(buf: np.ndarray) -> bool:
    """Whether the message at the start of ``buf`` is run-length coded (else dense)."""
    return int(buf[:HEADER_INTS * 4].view(np.int32)[2]) == RUNS


def encoded_size(buf: np.ndarray) -> int:
    """Length of the piece encoded at the start of ``buf`` (from its header)."""
    hdr = buf[:HEADER_INTS * 4].view(np.int32)
    if hdr[11]:
        return HEADER_INTS * 4 + int(hdr[12])
    x0, y0, x1, y1 = message_rect(buf)
    npix = (x1 - x0) * (y1 - y0)
    color = hdr[1] == 0
    if hdr[2] == DENSE:
        return HEADER_INTS * 4 + npix * (16 if color else 8)
    nruns, nfull = int(hdr[9]), int(hdr[10])
    return HEADER_INTS * 4 + nruns * 4 + nfull * (16 if color else 8)


# -- compressed payloads ------------------------------------------------------------
# header ints: [11] the wire codec's id, [12] bytes of the compressed payload,
# [13] bytes of the shuffled payload before compression.  The payload is the
# arrays after the header (runs, pixels), each byte-shuffled by its element size.

def _compress(wc: WireCodec, hdr: np.ndarray, parts: list, kind: str, scratch: Scratch) -> list:
    from .. import _native
    from .codecs import BYTE_CODECS, DEFAULT_LEVEL
    arrays = parts[1:]
    if wc.half and kind == "color":
        pix = arrays[-1].view(np.float32)
        half = scratch.get(("wire-half",), pix.size * 2).view(np.float16)
        np.copyto(half, pix, casting="same_kind")
        arrays = arrays[:-1] + [half.view(np.uint8)]
    total = sum(a.nbytes for a in arrays)
    shuffled = scratch.get(("wire-shuffled",), total)
    o = 0
    elems = _elements(kind, wc.half, len(arrays))
    for a, e in zip(arrays, elems):
        _native.byte_shuffle(a.reshape(-1), e, shuffled[o:o + a.nbytes], False)
        o += a.nbytes
    if wc.stage is None:
        body = shuffled
    else:
        body = np.frombuffer(BYTE_CODECS[wc.stage].compress(shuffled, DEFAULT_LEVEL[wc.stage]), np.uint8)
    hdr[11], hdr[12], hdr[13] = wc.id, body.nbytes, total
    return [hdr.view(np.uint8), body]


def _elements(kind: str, half: bool, n_arrays: int) -> list[int]:
    """Element sizes of the payload's arrays (runs first when run-coded)."""
    pix = [2 if half and kind == "color" else 4] if kind == "color" else [4, 4]
    return [4] * (n_arrays - len(pix)) + pix


def _decompress(buf: np.ndarray, scratch: Scratch, key: tuple) -> np.ndarray:
    """The message as it would have travelled uncompressed (float32 pixels)."""
    from .. import _native
    from .codecs import BYTE_CODECS
    hdr = buf[:HEADER_INTS * 4].view(np.int32)
    wc = _WIRE_BY_ID.get(int(hdr[11]))
    if wc is None:
        raise ParallelError(f"compositing message with unknown wire codec id {int(hdr[11])}")
    stored, total = int(hdr[12]), int(hdr[13])
    body = buf[HEADER_INTS * 4:HEADER_INTS * 4 + stored]
    if wc.stage is not None:
        body = np.frombuffer(BYTE_CODECS[wc.stage].decompress(body, total), np.uint8)
    if body.nbytes != total:
        raise ParallelError(f"compositing message decompresses to {body.nbytes} bytes, expected {total}")
    color = hdr[1] == 0
    npix = (int(hdr[5]) - int(hdr[3])) * (int(hdr[6]) - int(hdr[4]))
    if hdr[2] == DENSE:
        sizes = [npix * 16] if color else [npix * 4, npix * 4]
    else:
        nruns, nfull = int(hdr[9]), int(hdr[10])
        sizes = [nruns * 4] + ([nfull * 16] if color else [nfull * 4, nfull * 4])
    half = wc.half and color
    wire_sizes = sizes[:-1] + [sizes[-1] // 2] if half else sizes
    out = scratch.get(key + ("wire-raw",), HEADER_INTS * 4 + sum(sizes))
    out[:HEADER_INTS * 4] = buf[:HEADER_INTS * 4]
    out[:HEADER_INTS * 4].view(np.int32)[11:14] = 0
    o_in, o_out = 0, HEADER_INTS * 4
    for i, (n_in, e) in enumerate(zip(wire_sizes, _elements("color" if color else "scalar", half, len(sizes)))):
        seg = body[o_in:o_in + n_in]
        if half and i == len(sizes) - 1:
            tmp = scratch.get(key + ("wire-half",), n_in)
            _native.byte_shuffle(seg, e, tmp, True)
            np.copyto(out[o_out:o_out + sizes[i]].view(np.float32), tmp.view(np.float16))
        else:
            _native.byte_shuffle(seg, e, out[o_out:o_out + n_in], True)
        o_in += n_in
        o_out += sizes[i]
    return out
