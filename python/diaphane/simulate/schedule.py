"""A compositing plan as each rank carries it out: the messages it sends and
receives per round, their sizes in the wire format, and the compute each
step costs — the same walk as :func:`diaphane.composite.execute` and
:func:`~diaphane.composite.gather` make over the same :class:`Plan`, with
the pixels replaced by their counts.

Sizes come from :func:`diaphane.transport.wire.message_bytes` (the encoder's
own rule: dense, or run-length coded below 60 % non-empty pixels) for the
non-empty pixels a coverage model gives (:mod:`.geometry`), so for the
traffic tables' opaque frames the counts are the communicator's counts,
byte for byte.
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass, field
from typing import Any

from ..composite import STRATEGIES
from ..composite.execute import merge_order
from ..composite.plan import EMPTY, Plan, area, intersect, is_empty
from ..transport.wire import RLE_BELOW, message_bytes
from .model import Costs

Rect = tuple[int, int, int, int]


@dataclass(frozen=True)
class Message:
    src: int
    dst: int
    nbytes: int
    npix: int
    sparse: bool


@dataclass
class Step:
    """One rank's part of one round: compute before sending (``before``: the
    first round's region of identities with the rank's own partial in it), the
    sends, the kept region (``prepare``), the receives (each decoded as it
    arrives and blended in ``recvs``' order, the fixed sequence of
    :class:`~diaphane.composite.execute.OrderedMerge`: one that arrives before
    its turn waits for the ones ahead of it)."""

    before: float = 0.0
    prepare: float = 0.0
    sends: list[Message] = field(default_factory=list)
    recvs: list[Message] = field(default_factory=list)


@dataclass
class Schedule:
    """Every rank's steps for one frame's compositing and gather."""

    strategy: str
    n: int
    size: tuple[int, int]
    root: int
    steps: list[list[Step]]
    #: per rank: (compute before its gather send, the message) or None; root: what it receives
    gather: list[Message]
    gather_root_cost: float
    final_cost: list[float]
    plan_seconds: float
    transfers: int

    def counts(self) -> list[dict]:
        """Per rank: bytes and messages of the compositing (before the gather), and
        what the root receives in the gather."""
        out = [{"bytes_sent": 0, "bytes_recv": 0, "messages_sent": 0, "messages_recv": 0} for _ in range(self.n)]
        for r, steps in enumerate(self.steps):
            for st in steps:
                for m in st.sends:
                    out[r]["bytes_sent"] += m.nbytes
                    out[r]["messages_sent"] += 1
                for m in st.recvs:
                    out[r]["bytes_recv"] += m.nbytes
                    out[r]["messages_recv"] += 1
        out[self.root]["gather_recv_bytes"] = sum(m.nbytes for m in self.gather)
        return out


def _message(coverage: Any, src: int, dst: int, rect: Rect, span: tuple[int, int]) -> Message:
    npix = area(rect)
    nfull, nruns = coverage.covered(span, rect)
    return Message(src, dst, message_bytes(npix, nfull, nruns, "color"), npix, nfull < RLE_BELOW * npix)


def send_cost(m: Message, c: Costs) -> float:
    return c.message + m.npix * (c.encode_sparse_pixel if m.sparse else c.encode_pixel)


def recv_cost(m: Message, c: Costs) -> float:
    """A message of a round: decoded, then blended into the rank's image."""
    return c.message + m.npix * (c.decode_sparse_pixel if m.sparse else c.decode_pixel) + c.blend(m.npix)


def place_cost(m: Message, c: Costs) -> float:
    """A piece the display rank gathers (or a sort-first strip the console
    assembles): written into the frame where it belongs, not blended."""
    return c.message + m.npix * (c.place_sparse_pixel if m.sparse else c.place_pixel)


def build(plan: Plan, coverage: Any, costs: Costs, root: int = 0, plan_seconds: float = 0.0) -> Schedule:
    """Every rank's walk through ``plan`` (as :func:`~diaphane.composite.execute`
    does it), then the gather of the pieces on ``root``."""
    n = len(plan.order)
    w, h = plan.size
    steps: list[list[Step]] = [[] for _ in range(n)]
    final = [0.0] * n
    transfers = 0
    for me in range(n):
        cur: Rect | None = None if is_empty(plan.start) else plan.start
        pos = plan.position(me)
        span = (pos, pos + 1)
        first = Step()
        if cur is not None:
            # a region of identities, then the rank's own partial copied into it
            first.before = costs.clear_pixel * area(cur) + costs.place_pixel * area(intersect(cur, plan.rects[me]))
        for ri, rnd in enumerate(plan.rounds):
            st = first if ri == 0 else Step()
            st.prepare += costs.round  # the round's own requests, merge and checks
            for t in rnd.sends(me):
                st.sends.append(_message(coverage, t.src, t.dst, t.rect, t.span))
            keep = rnd.keep.get(me, EMPTY)
            if is_empty(keep):
                new = None
            elif cur is not None and tuple(cur) == tuple(keep):
                new = cur
            else:
                new = keep
                st.prepare += costs.clear_pixel * area(keep) + (costs.place_pixel * area(intersect(cur, keep)) if cur else 0)
            # in the merge's sequence (execute's own)
            incoming = {tuple(t.span): t for t in rnd.receives(me)}
            for sp in merge_order(list(incoming), span):
                t = incoming[sp]
                st.recvs.append(_message(coverage, t.src, t.dst, t.rect, t.span))
            span = tuple(rnd.span.get(me, span))
            transfers += len(st.sends)
            steps[me].append(st)
            cur = new
        if not plan.rounds:
            steps[me].append(first)
        piece = plan.pieces.get(me, EMPTY)
        if cur is not None and not is_empty(piece) and tuple(cur) != tuple(piece):
            final[me] = costs.clear_pixel * area(piece) + costs.place_pixel * area(piece)
    gather = []
    for r, rect in sorted(plan.pieces.items()):
        if r == root or is_empty(rect):
            continue
        gather.append(_message(coverage, r, root, rect, (0, n)))
    covered, _ = coverage.covered((0, n), (0, 0, w, h))
    root_cost = (costs.clear_pixel + costs.bbox_pixel) * w * h + costs.bbox_covered_pixel * covered
    mine = plan.pieces.get(root, EMPTY)
    if not is_empty(mine):
        root_cost += costs.place_pixel * area(mine)  # its own piece, copied into the frame
    return Schedule(plan.strategy, n, (w, h), root, steps, gather, root_cost, final, plan_seconds, transfers)


def plan_for(strategy: str, rects, order, size, root: int = 0, **options) -> tuple[Plan, float]:
    """The strategy's real plan for this frame (every rank's part, which the
    schedule walks), and the seconds a rank takes to build its own part, as
    every rank does each frame (:class:`~diaphane.composite.plan.Layout`'s
    ``rank``): the display rank's, in this thread's CPU time, so that other
    work on a shared machine does not inflate it, the fastest of three builds
    with the garbage collector held off: a full collection can fall into a
    single timed build (at N = 4096 the tree's plan once came out at 245 ms;
    its build alone takes about 16 ms here, 50 ms with a collection inside)."""
    plan = STRATEGIES[strategy].plan(rects, order, size, root=root, **options)
    best = float("inf")
    was = gc.isenabled()
    gc.disable()
    try:
        for _ in range(3):
            t0 = time.thread_time()
            own = STRATEGIES[strategy].plan(rects, order, size, root=root, rank=root, **options)
            for rnd in own.rounds:
                rnd.sends(root)
            best = min(best, time.thread_time() - t0)
    finally:
        if was:
            gc.enable()
    return plan, best
