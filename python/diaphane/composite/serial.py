"""Serial gather: every rank sends what it drew to the display rank, which
composites all of it in visibility order (the reference; ≈ (N−1) images to one rank)."""

from __future__ import annotations

from .plan import EMPTY, Layout, Plan, Round, Transfer, is_empty

NAME = "serial"


def plan(rects, order, size, root: int = 0, rank: int | None = None, **_) -> Plan:
    lay = Layout(rects, order, size, rank)
    rnd = Round()
    at_root = lay.involves(lay.position(root)) if 0 <= root < lay.n else True
    if at_root:
        rnd.expect[root] = []
    for p, r in enumerate(lay.order):
        if r == root or not (at_root or lay.involves(p)):
            continue
        if at_root:
            rnd.expect[root].append((r, (p, p + 1)))
        if not is_empty(lay.rects[r]):
            rnd.transfers.append(Transfer(r, root, lay.rects[r], (p, p + 1)))
    for r in lay.order:
        rnd.keep[r] = lay.union if r == root else EMPTY
        rnd.span[r] = (0, lay.n) if r == root else (lay.position(r), lay.position(r) + 1)
    return lay.plan(NAME, [rnd] if lay.n > 1 else [], {r: (lay.union if r == root else EMPTY) for r in lay.order},
                    root=root)

