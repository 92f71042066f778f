"""Tree (pairwise) reduction: in round k the rank at position p (p a multiple of
2^(k+1)) receives the whole image of position p + 2^k; after ⌈log2 N⌉ rounds
position 0 holds the image (the root receives log2 N images)."""

from __future__ import annotations

from .plan import EMPTY, Layout, Plan, Round, Transfer, is_empty

NAME = "tree"


def plan(rects, order, size, rank: int | None = None, **_) -> Plan:
    lay = Layout(rects, order, size, rank)
    n = lay.n
    spans = {p: (p, p + 1) for p in range(n)}
    alive = set(range(n))
    rounds = []
    step = 1
    while step < n:
        rnd = Round()
        for p in range(0, n, 2 * step):
            q = p + step
            if q >= n:
                continue
            dst, src = lay.rank(p), lay.rank(q)
            if lay.involves(p, q):
                if lay.involves(p):
                    rnd.expect[dst] = [(src, spans[q])]
                content = lay.content(spans[q])
                if not is_empty(content):
                    rnd.transfers.append(Transfer(src, dst, content, spans[q]))
            spans[p] = (spans[p][0], spans[q][1])
            alive.discard(q)
        for p in range(n) if lay.mine is None else (lay.mine,):
            rnd.keep[lay.rank(p)] = lay.union if p in alive else EMPTY
            rnd.span[lay.rank(p)] = spans[p]
        rounds.append(rnd)
        step *= 2
    pieces = {lay.rank(p): (lay.union if p == 0 else EMPTY) for p in range(n)}
    return lay.plan(NAME, rounds, pieces)
