"""Carry out a compositing plan on one rank, then gather the pieces.

Receives are posted before anything is sent and blended as they arrive (the
Rust blend kernels release the GIL, so the transport keeps moving): a piece is
merged as soon as its span is adjacent to what the rank already holds, in front
or behind, and pieces that arrive early wait for the gap to fill.  Pixels
travel in the wire format of :mod:`diaphane.transport.wire`, through the wire
codec ``codec`` (``--wire-codec``: none, or shuffled lz4/zstd, or float16).
"""

from __future__ import annotations

from .. import _native
from ..errors import ParallelError
from ..model.image import Partial
from ..transport.wire import Scratch, decode, encode, max_message_bytes, message_rect, place, run_coded
from . import blend as _blend
from .meter import timed
from .plan import EMPTY, Plan, area, intersect, is_empty

TAG_ROUND = 100
TAG_GATHER = 99


# the image kernels, timed while a frame is metered (meter.metering: bench --probe-kernels)
def empty_partial(method: str, size, rect=None) -> Partial:
    r = tuple(rect) if rect is not None else (0, 0, size[0], size[1])
    return timed("clear_pixel", area(r), _blend.empty_partial, method, size, r)


def blend_into(dst: Partial, src: Partial, src_in_front: bool) -> None:
    timed("blend_pixel", area(intersect(tuple(dst.rect), tuple(src.rect))), _blend.blend_into, dst, src, src_in_front)


def copy_into(dst: Partial, src: Partial) -> None:
    """``src`` into a region of ``dst`` that is still transparent (a copy, see
    :func:`.blend.copy_into`)."""
    timed("place_pixel", area(intersect(tuple(dst.rect), tuple(src.rect))), _blend.copy_into, dst, src)


def _kernel(name: str, msg) -> str:
    """The meter's name of kernel ``name`` on message ``msg``: dense and run-coded are priced apart."""
    return f"{name}_sparse_pixel" if run_coded(msg) else f"{name}_pixel"


def _encoded(msg) -> str:
    return _kernel("encode", msg)


def _decoded(buf, method, size, scratch, key):
    x0, y0, x1, y1 = message_rect(buf)
    return timed(_kernel("decode", buf), max(0, x1 - x0) * max(0, y1 - y0), decode, buf, method, size, scratch, key)


def _placed(buf, out, scratch, key, expect):
    return timed(_kernel("place", buf), area(expect), place, buf, out, scratch, key, expect=expect)


def merge_order(spans, span: tuple[int, int]) -> list[tuple[int, int]]:
    """The fixed sequence in which pieces of ``spans`` merge into a rank's ``span``:
    those in front, nearest first, then those behind, nearest first (the
    simulator's schedule walks the same)."""
    spans = [tuple(sp) for sp in spans]
    front = sorted((sp for sp in spans if sp[1] <= span[0]), key=lambda sp: -sp[1])
    back = sorted((sp for sp in spans if sp[0] >= span[1]), key=lambda sp: sp[0])
    if len(front) + len(back) != len(spans):
        raise ParallelError(f"pieces {spans} overlap the span {tuple(span)} they are merged into")
    return front + back


class OrderedMerge:
    """Merges the pieces a rank receives in a round into ``image`` in visibility
    order, in one fixed sequence: the pieces in front, nearest first, then those
    behind, nearest first (``expect``: every (source, span) the round brings).
    ``over`` is associative only up to rounding, so merging in the order the
    pieces arrive made the same frame differ by an ulp from run to run; a piece
    that comes before its turn waits for it."""

    def __init__(self, image: Partial | None, span: tuple[int, int], expect) -> None:
        self.image = image
        self.lo, self.hi = span
        self.order = merge_order([sp for _, sp in expect], span)
        self.pending: dict[tuple[int, int], Partial | None] = {}

    def add(self, piece: Partial | None, span: tuple[int, int]) -> None:
        span = tuple(span)
        if span in self.pending or span not in self.order:
            raise ParallelError(f"a piece of span {span} was not expected (expected {self.order})")
        self.pending[span] = piece
        while self.order and self.order[0] in self.pending:
            sp = self.order.pop(0)
            pc = self.pending.pop(sp)
            front = sp[1] == self.lo
            if not front and sp[0] != self.hi:
                raise ParallelError(f"the piece of span {sp} does not adjoin the span {self.span}")
            if pc is not None and self.image is not None:
                blend_into(self.image, pc, src_in_front=front)
            self.lo, self.hi = (sp[0], self.hi) if front else (self.lo, sp[1])

    @property
    def span(self) -> tuple[int, int]:
        return (self.lo, self.hi)


def execute(comm, plan: Plan, partial: Partial, scratch: Scratch | None = None,
            codec: str | None = None) -> Partial | None:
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
            copy_into(cur, partial)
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
            msg = timed(_encoded, area(t.rect), encode, cur, t.rect, t.span,
                        scratch.get(("send", ri, i), max_message_bytes(t.rect, partial.kind)), codec, scratch)
            send_reqs.append(comm.isend(msg, t.dst, tag))
        keep = rnd.keep.get(me, EMPTY)
        if is_empty(keep):
            new = None
        elif cur is not None and tuple(cur.rect) == tuple(keep):
            new = cur
        else:
            new = empty_partial(method, size, keep)
            if cur is not None:
                copy_into(new, cur)
        merge = OrderedMerge(new, span, rnd.expect.get(me, []))
        senders = {t.src for t in incoming}
        for src, sp in rnd.expect.get(me, []):
            if src not in senders:
                merge.add(None, sp)
        pending = list(range(len(recv_reqs)))
        while pending:
            j, nbytes = comm.waitany([recv_reqs[i] for i in pending])
            i = pending.pop(j)
            piece, sp = _decoded(recv_bufs[i][:nbytes], method, size, scratch, ("dec", ri, i))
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
        copy_into(out, cur)
        cur = out
    return cur


def gather(comm, plan: Plan, piece: Partial | None, method: str, root: int = 0,
           scratch: Scratch | None = None, codec: str | None = None) -> Partial | None:
    """Collect every rank's piece on ``root`` into a full-frame partial (None elsewhere)."""
    scratch = scratch or Scratch()
    kind = "color" if method == "composite" else "scalar"
    me = comm.rank
    if me == root:
        # The pieces tile the plan's start region without overlapping, so each
        # lands on pixels still transparent in a new frame: colour pieces are
        # copied into place (copy_into, wire.place) instead of blended, one pass
        # over the piece instead of reading and writing both images.
        w, h = plan.size
        out = empty_partial(method, plan.size, (0, 0, w, h))
        if piece is not None:
            want = plan.pieces.get(me, EMPTY)
            if tuple(piece.rect) != tuple(want):
                raise ParallelError(f"rank {me}: its piece covers {tuple(piece.rect)}, the {plan.strategy} "
                                    f"plan gives it {tuple(want)}")
            copy_into(out, piece)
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
            r = senders[i]
            try:
                _placed(bufs[i][:nbytes], out, scratch, ("gdec", i), tuple(plan.pieces[r]))
            except ParallelError as e:
                raise ParallelError(f"gather on rank {me}, the piece of rank {r}: {e}") from None
        out.bbox = None if is_empty(plan.start) else timed("bbox_pixel", w * h, _bbox, out)
        return out
    if piece is not None:
        rect = tuple(piece.rect)
        msg = timed(_encoded, area(rect), encode, piece, rect,
                    (0, len(plan.order)), scratch.get(("gsend",), max_message_bytes(rect, kind)), codec, scratch)
        comm.waitall([comm.isend(msg, root, TAG_GATHER)])
    return None


def _bbox(p: Partial):
    """The bounding rectangle of ``p``'s non-empty pixels in its array's coordinates (None: all empty)."""
    return _native.content_bbox(p.rgba if p.kind == "color" else p.count)
