"""Radix-k (Peterka et al.): N = k0·k1·…, one round per factor; in round i the
ranks form groups of k_i whose images composite adjacent spans, and each group
does a direct send among its members on its current region.  k_i = 2 for every
round is binary swap, one round of k = N is direct send; any N works without
idle ranks (a prime N is one round).

The factors: N's prime factors combined greedily into factors no larger than
``k`` (default :data:`DEFAULT_K`), largest first; ``factors=`` overrides.
"""

from __future__ import annotations

import math

from .plan import Layout, Plan, Round, exchange, split_rows

NAME = "radix-k"
DEFAULT_K = 8


def prime_factors(n: int) -> list[int]:
    out, p = [], 2
    while p * p <= n:
        while n % p == 0:
            out.append(p)
            n //= p
        p += 1
    if n > 1:
        out.append(n)
    return out


def choose_factors(n: int, k: int = DEFAULT_K) -> list[int]:
    """Factors of ``n``, each at most ``k`` where the primes allow, product ``n``."""
    if n <= 1:
        return []
    factors: list[int] = []
    for p in sorted(prime_factors(n), reverse=True):
        for i, f in enumerate(factors):
            if f * p <= k:
                factors[i] = f * p
                break
        else:
            factors.append(p)
    return sorted(factors, reverse=True)


def rounds_for(lay: Layout, factors: list[int], positions: list[int], base_span: dict[int, tuple[int, int]],
               regions: dict[int, tuple]) -> list[Round]:
    """Radix-k rounds over ``positions`` (virtual positions: index into this list),
    starting from the given spans and regions (keyed by real position)."""
    if lay.mine is not None and len(set(regions[p] for p in positions)) <= 1:
        return _own_rounds(lay, factors, positions, base_span, regions)
    n = len(positions)
    rounds = []
    spans = dict(base_span)
    regs = dict(regions)
    stride = 1
    for k in factors:
        rnd = Round()
        for v in range(n):
            digit = (v // stride) % k
            if digit != 0:
                continue
            members = [positions[v + j * stride] for j in range(k)]
            parts = split_rows(regs[members[0]], k)
            exchange(lay, rnd, members, spans, regs, parts)
        for v in range(n):
            p = positions[v]
            spans[p] = rnd.span[lay.rank(p)]
            regs[p] = rnd.keep[lay.rank(p)]
        rounds.append(rnd)
        stride *= k
    return rounds


def _own_rounds(lay: Layout, factors: list[int], positions: list[int], base_span: dict[int, tuple[int, int]],
                regions: dict[int, tuple]) -> list[Round]:
    """:func:`rounds_for` for the plan's own rank only, when every position starts
    from the same region: its group in each round (the positions that differ from
    it in that round's digit alone) and what they hold, in O(k) per round.

    After the rounds of strides below ``stride``, virtual position ``v`` composites
    the aligned block of ``stride`` positions holding it, and its region is the
    union split by its lower digits, the same for every member of its next group."""
    rounds = []
    try:
        v = positions.index(lay.mine)
    except ValueError:  # not among these positions: no part in the rounds
        return [Round() for _ in factors]
    region = regions[positions[v]]
    low = 0  # v mod stride
    stride = 1
    for k in factors:
        rnd = Round()
        digit = (v // stride) % k
        lead = v - digit * stride
        members, spans, regs = [], {}, {}
        for j in range(k):
            m = lead + j * stride
            start = m - low
            p = positions[m]
            members.append(p)
            spans[p] = (base_span[positions[start]][0], base_span[positions[start + stride - 1]][1])
            regs[p] = region
        parts = split_rows(region, k)
        exchange(lay, rnd, members, spans, regs, parts)
        region = parts[digit]
        rounds.append(rnd)
        low += digit * stride
        stride *= k
    return rounds


def final_regions(factors: list[int], n: int, region: tuple) -> list[tuple]:
    """Per virtual position, the region it holds after the rounds of ``factors``
    when every position starts from ``region``: split by its digits, lowest first
    (about n splits in all, none of the transfers)."""
    level = {0: region}
    stride = 1
    for k in factors:
        nxt = {}
        for low, reg in level.items():
            for d, part in enumerate(split_rows(reg, k)):
                nxt[low + d * stride] = part
        level = nxt
        stride *= k
    return [level[v] for v in range(n)] if factors else [region] * n


def plan(rects, order, size, k: int | None = None, factors=None, rank: int | None = None, **_) -> Plan:
    lay = Layout(rects, order, size, rank)
    if factors is None:
        factors = choose_factors(lay.n, k or DEFAULT_K)
    factors = [int(f) for f in factors]
    if math.prod(factors or [1]) != lay.n or any(f < 2 for f in factors):
        raise ValueError(f"radix-k factors {factors} do not multiply to {lay.n} ranks")
    positions = list(range(lay.n))
    rounds = rounds_for(lay, factors, positions, {p: (p, p + 1) for p in positions},
                        {p: lay.union for p in positions})
    if lay.mine is None:
        pieces = {lay.rank(p): (rounds[-1].keep[lay.rank(p)] if rounds else lay.union) for p in positions}
    else:  # the other ranks' pieces without their transfers (the display rank gathers them)
        final = final_regions(factors, lay.n, lay.union)
        pieces = {lay.rank(p): final[p] for p in positions}
    return lay.plan(NAME, rounds, pieces, factors=factors)
