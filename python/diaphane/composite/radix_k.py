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


def plan(rects, order, size, k: int | None = None, factors=None, **_) -> Plan:
    lay = Layout(rects, order, size)
    if factors is None:
        factors = choose_factors(lay.n, k or DEFAULT_K)
    factors = [int(f) for f in factors]
    if math.prod(factors or [1]) != lay.n or any(f < 2 for f in factors):
        raise ValueError(f"radix-k factors {factors} do not multiply to {lay.n} ranks")
    positions = list(range(lay.n))
    rounds = rounds_for(lay, factors, positions, {p: (p, p + 1) for p in positions},
                        {p: lay.union for p in positions})
    pieces = {lay.rank(p): (rounds[-1].keep[lay.rank(p)] if rounds else lay.union) for p in positions}
    return lay.plan(NAME, rounds, pieces, factors=factors)
