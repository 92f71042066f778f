"""Binary swap (Ma et al.): log2 N rounds; in each, partners whose images
composite adjacent spans swap halves of their common region.  For N not a power
of two, the ranks beyond the largest power of two P first fold: position 2i+1
sends its image to position 2i (i < N − P) and then idles (the textbook cost).
After the rounds each of the P active ranks holds 1/P of the image."""

from __future__ import annotations

from .plan import EMPTY, Layout, Plan, Round, Transfer, is_empty
from .radix_k import final_regions, rounds_for

NAME = "binary-swap"


def plan(rects, order, size, rank: int | None = None, **_) -> Plan:
    lay = Layout(rects, order, size, rank)
    n = lay.n
    p2 = 1 << (n.bit_length() - 1)
    extra = n - p2
    rounds: list[Round] = []
    spans = {p: (p, p + 1) for p in range(n)}
    regions = {p: lay.union for p in range(n)}
    idle: set[int] = set()
    if extra:
        fold = Round()
        for i in range(extra):
            front, back = 2 * i, 2 * i + 1
            dst, src = lay.rank(front), lay.rank(back)
            if lay.involves(front, back):
                if lay.involves(front):
                    fold.expect[dst] = [(src, spans[back])]
                if not is_empty(lay.rects[src]):
                    fold.transfers.append(Transfer(src, dst, lay.rects[src], spans[back]))
            spans[front] = (front, back + 1)
            idle.add(back)
        for p in range(n) if lay.mine is None else (lay.mine,):
            fold.keep[lay.rank(p)] = EMPTY if p in idle else regions[p]
            fold.span[lay.rank(p)] = spans[p]
        rounds.append(fold)
    active = [p for p in range(n) if p not in idle]
    factors = [2] * (p2.bit_length() - 1)
    swap = rounds_for(lay, factors, active, spans, regions)
    for rnd in swap:
        for p in idle if lay.mine is None else idle & {lay.mine}:
            rnd.keep[lay.rank(p)] = EMPTY
            rnd.span[lay.rank(p)] = spans[p]
    rounds += swap
    if lay.mine is None:
        final = {p: (rounds[-1].keep[lay.rank(p)] if rounds else lay.union) for p in active}
    else:  # the other ranks' pieces without their transfers (the display rank gathers them)
        final = dict(zip(active, final_regions(factors, len(active), lay.union)))
    pieces = {lay.rank(p): final.get(p, EMPTY) for p in range(n)}
    return lay.plan(NAME, rounds, pieces, folded=sorted(lay.rank(p) for p in idle))
