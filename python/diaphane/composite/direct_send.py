"""Direct send: the image is cut into N strips, the rank at visibility position
``i`` owns strip ``i``, and every rank sends each owner the part of its drawing
that falls in that strip (at most N(N−1) messages, fewer where rectangles miss
strips); each owner composites the pieces in visibility order."""

from __future__ import annotations

from .plan import Layout, Plan, Round, exchange, split_rows

NAME = "direct-send"


def plan(rects, order, size, align: int = 1, full: bool = False, rank: int | None = None, **_) -> Plan:
    """``full`` cuts the whole image (not just the union of the rectangles) so that
    the pieces tile the frame; ``align`` puts strip boundaries on multiples of
    that many rows (16 keeps JPEG blocks inside one piece); ``rank``: that rank's
    part only (see :class:`~.plan.Layout`)."""
    lay = Layout(rects, order, size, rank)
    if full:
        lay.union = (0, 0, size[0], size[1])
    positions = list(range(lay.n))
    parts = split_rows(lay.union, lay.n, align)
    rnd = Round()
    exchange(lay, rnd, positions, {p: (p, p + 1) for p in positions}, {p: lay.union for p in positions}, parts)
    pieces = {lay.rank(p): parts[p] for p in positions}
    return lay.plan(NAME, [rnd] if lay.n > 1 else [], pieces)
