"""The wire format of partial images: a small header and either dense pixels or,
where most of the rectangle is empty, run-length coded runs of empty /
non-empty pixels (raw bytes, never pickled), and the named scratch buffers they
are encoded into and decoded from (reused from frame to frame)."""

from __future__ import annotations

import numpy as np

from ..errors import ParallelError
from ..model.image import Partial

Rect = tuple[int, int, int, int]

HEADER_INTS = 12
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


def max_message_bytes(rect: Rect, kind: str) -> int:
    """Upper bound of an encoded piece (run coding is used only when smaller than dense)."""
    return HEADER_INTS * 4 + (rect[2] - rect[0]) * (rect[3] - rect[1]) * (16 if kind == "color" else 8)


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


def encode(p: Partial, rect: Rect, span: tuple[int, int], out: np.ndarray) -> np.ndarray:
    """Encode the pixels of ``rect`` of ``p`` into the byte buffer ``out``; returns the used part."""
    arrays = _view(p, rect)
    h, w = rect[3] - rect[1], rect[2] - rect[0]
    npix = h * w
    full = (arrays[0][..., 3] > 0) if p.kind == "color" else (arrays[1] > 0)
    nfull = int(np.count_nonzero(full))
    hdr = np.zeros(HEADER_INTS, np.int32)
    hdr[:9] = [MAGIC, KIND[p.kind], DENSE, *rect, *span]
    if nfull < RLE_BELOW * npix:
        runs = _runs(full.reshape(-1))
        hdr[2], hdr[9], hdr[10] = RUNS, runs.size, nfull
        parts = [hdr.view(np.uint8), runs.view(np.uint8)]
        flat = full.reshape(-1)
        if p.kind == "color":
            parts.append(np.ascontiguousarray(arrays[0].reshape(-1, 4)[flat]).view(np.uint8).reshape(-1))
        else:
            parts.append(np.ascontiguousarray(arrays[0].reshape(-1)[flat]).view(np.uint8))
            parts.append(np.ascontiguousarray(arrays[1].reshape(-1)[flat]).view(np.uint8))
    else:
        hdr[10] = nfull
        parts = [hdr.view(np.uint8)] + [np.ascontiguousarray(a).view(np.uint8).reshape(-1) for a in arrays]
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
    kind = "color" if hdr[1] == 0 else "scalar"
    rect = tuple(int(v) for v in hdr[3:7])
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
    mask = np.repeat(np.tile(np.array([False, True]), (nruns + 1) // 2)[:nruns], runs)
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


def encoded_size(buf: np.ndarray) -> int:
    """Length of the piece encoded at the start of ``buf`` (from its header)."""
    hdr = buf[:HEADER_INTS * 4].view(np.int32)
    x0, y0, x1, y1 = (int(v) for v in hdr[3:7])
    npix = (x1 - x0) * (y1 - y0)
    color = hdr[1] == 0
    if hdr[2] == DENSE:
        return HEADER_INTS * 4 + npix * (16 if color else 8)
    nruns, nfull = int(hdr[9]), int(hdr[10])
    return HEADER_INTS * 4 + nruns * 4 + nfull * (16 if color else 8)
