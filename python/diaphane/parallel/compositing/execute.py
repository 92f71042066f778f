"""Carry out a compositing plan on one rank, then gather the pieces.

Receives are posted before anything is sent and blended as they arrive (the
Rust blend kernels release the GIL, so the transport keeps moving): a piece is
merged as soon as its span is adjacent to what the rank already holds, in front
or behind, and pieces that arrive early wait for the gap to fill.  Pixels
travel as raw bytes: a small header and either dense pixels or, where most of
the rectangle is empty, run-length coded runs of empty / non-empty pixels.
"""

from __future__ import annotations

import numpy as np

from ...errors import ParallelError
from ...render import Partial
from ..blend import blend_into, empty_partial
from .plan import EMPTY, Plan, Rect, area, is_empty

HEADER_INTS = 12
MAGIC = 0x44494150  # "DIAP"
KIND = {"color": 0, "scalar": 1}
DENSE, RUNS = 0, 1
#: use run-length coding when fewer than this fraction of the pixels are non-empty
RLE_BELOW = 0.6
TAG_ROUND = 100
TAG_GATHER = 99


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


def _pixels(rect: Rect) -> int:
    return area(rect)


def max_message_bytes(rect: Rect, kind: str) -> int:
    """Upper bound of an encoded piece (run coding is used only when smaller than dense)."""
    return HEADER_INTS * 4 + _pixels(rect) * (16 if kind == "color" else 8)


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


class OrderedMerge:
    """Merges pieces into ``image`` in visibility order as they arrive."""

    def __init__(self, image: Partial | None, span: tuple[int, int]) -> None:
        self.image = image
        self.lo, self.hi = span
        self.pending: list[tuple[tuple[int, int], Partial | None]] = []

    def add(self, piece: Partial | None, span: tuple[int, int]) -> None:
        self.pending.append((span, piece))
        merged = True
        while merged:
            merged = False
            for i, (sp, pc) in enumerate(self.pending):
                if sp[1] == self.lo or sp[0] == self.hi:
                    front = sp[1] == self.lo
                    if pc is not None and self.image is not None:
                        blend_into(self.image, pc, src_in_front=front)
                    self.lo, self.hi = (sp[0], self.hi) if front else (self.lo, sp[1])
                    del self.pending[i]
                    merged = True
                    break

    @property
    def span(self) -> tuple[int, int]:
        return (self.lo, self.hi)


def execute(comm, plan: Plan, partial: Partial, scratch: Scratch | None = None) -> Partial | None:
    """Run this rank's part of ``plan`` starting from its rendered ``partial``;
    returns its piece of the final image (None where it holds none)."""
    scratch = scratch or Scratch()
    me = comm.rank
    method, size = partial.method, plan.size
    pos = plan.position(me)
    span = (pos, pos + 1)
    cur: Partial | None = None
    if not is_empty(plan.start):
        cur = empty_partial(method, size, plan.start)
        if partial.bbox is not None:
            blend_into(cur, partial, src_in_front=True)
    for ri, rnd in enumerate(plan.rounds):
        tag = TAG_ROUND + ri
        incoming = rnd.receives(me)
        outgoing = rnd.sends(me)
        recv_reqs, recv_bufs = [], []
        for i, t in enumerate(incoming):
            buf = scratch.get(("recv", ri, i), max_message_bytes(t.rect, partial.kind))
            recv_reqs.append(comm.irecv(buf, t.src, tag))
            recv_bufs.append(buf)
        send_reqs = []
        for i, t in enumerate(outgoing):
            if cur is None:
                raise ParallelError(f"rank {me}: plan {plan.strategy} sends from an empty image")
            msg = encode(cur, t.rect, t.span, scratch.get(("send", ri, i), max_message_bytes(t.rect, partial.kind)))
            send_reqs.append(comm.isend(msg, t.dst, tag))
        keep = rnd.keep.get(me, EMPTY)
        if is_empty(keep):
            new = None
        elif cur is not None and tuple(cur.rect) == tuple(keep):
            new = cur
        else:
            new = empty_partial(method, size, keep)
            if cur is not None:
                blend_into(new, cur, src_in_front=True)
        merge = OrderedMerge(new, span)
        senders = {t.src for t in incoming}
        for src, sp in rnd.expect.get(me, []):
            if src not in senders:
                merge.add(None, sp)
        pending = list(range(len(recv_reqs)))
        while pending:
            j, nbytes = comm.waitany([recv_reqs[i] for i in pending])
            i = pending.pop(j)
            piece, sp = decode(recv_bufs[i][:nbytes], method, size, scratch, ("dec", ri, i))
            merge.add(piece, sp)
        if send_reqs:
            comm.waitall(send_reqs)
        want = rnd.span.get(me, span)
        if new is not None and merge.span != tuple(want):
            raise ParallelError(f"rank {me}: plan {plan.strategy} round {ri} left span {merge.span}, "
                                f"expected {want}")
        cur, span = new, tuple(want)
    piece = plan.pieces.get(me, EMPTY)
    if is_empty(piece) or cur is None:
        return None
    if tuple(cur.rect) != tuple(piece):
        out = empty_partial(method, size, piece)
        blend_into(out, cur, src_in_front=True)
        cur = out
    return cur


def gather(comm, plan: Plan, piece: Partial | None, method: str, root: int = 0,
           scratch: Scratch | None = None) -> Partial | None:
    """Collect every rank's piece on ``root`` into a full-frame partial (None elsewhere)."""
    scratch = scratch or Scratch()
    kind = "color" if method == "composite" else "scalar"
    me = comm.rank
    if me == root:
        w, h = plan.size
        out = empty_partial(method, plan.size, (0, 0, w, h))
        if piece is not None:
            blend_into(out, piece, src_in_front=True)
        senders = [r for r, rect in sorted(plan.pieces.items()) if r != root and not is_empty(rect)]
        reqs, bufs = [], []
        for i, r in enumerate(senders):
            b = scratch.get(("gather", i), max_message_bytes(plan.pieces[r], kind))
            reqs.append(comm.irecv(b, r, TAG_GATHER))
            bufs.append(b)
        pending = list(range(len(reqs)))
        while pending:
            j, nbytes = comm.waitany([reqs[i] for i in pending])
            i = pending.pop(j)
            pc, _ = decode(bufs[i][:nbytes], method, plan.size, scratch, ("gdec", i))
            blend_into(out, pc, src_in_front=True)
        out.bbox = None if is_empty(plan.start) else _bbox(out)
        return out
    if piece is not None:
        rect = tuple(piece.rect)
        msg = encode(piece, rect, (0, len(plan.order)), scratch.get(("gsend",), max_message_bytes(rect, kind)))
        comm.waitall([comm.isend(msg, root, TAG_GATHER)])
    return None


def _bbox(p: Partial):
    full = (p.rgba[..., 3] > 0) if p.kind == "color" else (p.count > 0)
    ys, xs = np.nonzero(full)
    if ys.size == 0:
        return None
    return (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)


