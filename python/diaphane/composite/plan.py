"""What every compositing schedule produces: a plan of transfers.

A schedule is a pure function of the frame's screen rectangles (one per rank,
allgathered at the start of the frame), the visibility order and the image
size, so every rank computes the same plan and knows who sends what to whom;
an empty rank appears in no transfer and nobody waits for it.

Terms: a rank's *span* is the range ``[lo, hi)`` of visibility positions its
current image composites; its *region* is the part of the image it holds.
Over a round, a rank sends parts of its region to others and merges what it
receives with its own image, in span order, into its kept region.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

Rect = tuple[int, int, int, int]
EMPTY: Rect = (0, 0, 0, 0)


def is_empty(r: Rect | None) -> bool:
    return r is None or r[2] <= r[0] or r[3] <= r[1]


def intersect(a: Rect, b: Rect) -> Rect:
    r = (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3]))
    return EMPTY if is_empty(r) else r


def union(a: Rect, b: Rect) -> Rect:
    if is_empty(a):
        return b if not is_empty(b) else EMPTY
    if is_empty(b):
        return a
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


def area(r: Rect) -> int:
    return 0 if is_empty(r) else (r[2] - r[0]) * (r[3] - r[1])


def split_rows(r: Rect, k: int, align: int = 1) -> list[Rect]:
    """``k`` horizontal strips of ``r`` with row counts differing by at most one
    (or, with ``align``, inner boundaries on multiples of ``align`` rows)."""
    if is_empty(r):
        return [EMPTY] * k
    x0, y0, x1, y1 = r
    h = y1 - y0
    edges = [y0 + (h * i) // k for i in range(k)] + [y1]
    if align > 1:
        edges = [y0] + [min(y1, max(y0, int(round(e / align)) * align)) for e in edges[1:-1]] + [y1]
    out = []
    for i in range(k):
        a, b = edges[i], edges[i + 1]
        out.append((x0, a, x1, b) if b > a else EMPTY)
    return out


@dataclass(frozen=True)
class Transfer:
    """``src`` sends the pixels of ``rect`` of its current image (compositing
    visibility positions ``span``) to ``dst``."""

    src: int
    dst: int
    rect: Rect
    span: tuple[int, int]


@dataclass
class Round:
    transfers: list[Transfer] = field(default_factory=list)
    #: in a plan for one rank (``Plan.rank``), that rank: ``transfers`` and
    #: ``expect`` then hold only its sends, receives and merges
    only: int | None = None
    #: per rank taking part: the contributions it merges this round, as
    #: (source rank, span); spans with no transfer are empty (identity)
    expect: dict[int, list[tuple[int, tuple[int, int]]]] = field(default_factory=dict)
    #: per rank: region held after the round (EMPTY once it has nothing left)
    keep: dict[int, Rect] = field(default_factory=dict)
    #: per rank: span after the round
    span: dict[int, tuple[int, int]] = field(default_factory=dict)

    def _index(self) -> tuple[dict, dict]:
        idx = self.__dict__.get("_idx")
        if idx is None or idx[2] != len(self.transfers):
            by_src: dict[int, list[Transfer]] = {}
            by_dst: dict[int, list[Transfer]] = {}
            for t in self.transfers:
                by_src.setdefault(t.src, []).append(t)
                by_dst.setdefault(t.dst, []).append(t)
            idx = (by_src, by_dst, len(self.transfers))
            self.__dict__["_idx"] = idx
        return idx[0], idx[1]

    def _check(self, rank: int) -> None:
        if self.only is not None and rank != self.only:
            raise ValueError(f"this plan was built for rank {self.only}; it holds no transfers of rank {rank}")

    def sends(self, rank: int) -> list[Transfer]:
        """Transfers ``rank`` sends this round."""
        self._check(rank)
        return self._index()[0].get(rank, [])

    def receives(self, rank: int) -> list[Transfer]:
        """Transfers ``rank`` receives this round."""
        self._check(rank)
        return self._index()[1].get(rank, [])


@dataclass
class Plan:
    strategy: str
    size: tuple[int, int]
    order: list[int]
    rects: list[Rect]
    rounds: list[Round]
    #: final piece of the image each rank holds (EMPTY for none)
    pieces: dict[int, Rect]
    #: region every rank's image covers before the first round
    start: Rect
    notes: dict = field(default_factory=dict)
    #: the rank this plan was built for (its transfers and merges only: what
    #: :func:`~.execute.execute` needs there), or None for every rank's
    rank: int | None = None

    def position(self, rank: int) -> int:
        return self.order.index(rank)


class Layout:
    """Bookkeeping shared by the schedules: the union of rectangles, content of
    spans, and (``rank``) which rank's part of the plan is wanted: a schedule
    then lists only that rank's transfers and merges, and its cost per rank
    grows with N instead of with every rank's messages (radix-k at N = 4096:
    4 × 7 messages of its own against 115 thousand)."""

    def __init__(self, rects: Sequence[Rect], order: Sequence[int], size: tuple[int, int],
                 rank: int | None = None) -> None:
        self.rects = [tuple(int(v) for v in r) if not is_empty(r) else EMPTY for r in rects]
        self.order = list(order)
        self.n = len(self.order)
        if sorted(self.order) != list(range(len(self.rects))):
            raise ValueError(f"visibility order {self.order} is not a permutation of {len(self.rects)} ranks")
        if rank is not None and not (isinstance(rank, int) and 0 <= rank < self.n):
            raise ValueError(f"plan for rank {rank!r}: there are {self.n} ranks")
        self.only = rank
        self._pos = [0] * self.n
        for p, r in enumerate(self.order):
            self._pos[r] = p
        #: the visibility position of ``rank`` (None for a plan of every rank)
        self.mine = None if rank is None else self._pos[rank]
        self.size = size
        u = EMPTY
        for r in self.rects:
            u = union(u, r)
        self.union = u
        # prefix unions would be O(1) per query; spans are few, a loop is clear
        self._content: dict[tuple[int, int], Rect] = {}

    def content(self, span: tuple[int, int]) -> Rect:
        """Bounding rectangle of what the ranks at positions ``span`` drew."""
        c = self._content.get(span)
        if c is None:
            c = EMPTY
            for p in range(span[0], span[1]):
                c = union(c, self.rects[self.order[p]])
            self._content[span] = c
        return c

    def rank(self, position: int) -> int:
        return self.order[position]

    def position(self, rank: int) -> int:
        return self._pos[rank]

    def involves(self, *positions: int) -> bool:
        """Whether a transfer between these positions belongs in the plan built."""
        return self.mine is None or self.mine in positions

    def plan(self, strategy: str, rounds: list[Round], pieces: dict[int, Rect], **notes) -> Plan:
        for rnd in rounds:
            rnd.only = self.only
        return Plan(strategy, self.size, self.order, self.rects, rounds, pieces, self.union, dict(notes), self.only)


def exchange(lay: Layout, rnd: Round, members: Sequence[int], spans: dict[int, tuple[int, int]],
             regions: dict[int, Rect], parts: Sequence[Rect]) -> None:
    """One all-to-all exchange inside a group (direct send among ``members``,
    given as visibility positions in order): member ``j`` keeps ``parts[j]`` and
    receives the part ``j`` of every other member's image."""
    merged = (spans[members[0]][0], spans[members[-1]][1])
    mine = lay.mine
    inside = mine is None or mine in members
    # what the plan's own rank holds that the others want parts of
    own = intersect(lay.content(spans[mine]), regions[mine]) if mine is not None and inside else EMPTY
    for j, p in enumerate(members):
        dst = lay.rank(p)
        rnd.keep[dst] = parts[j]
        rnd.span[dst] = merged
        if not inside:
            continue  # a group without the plan's rank: only where its members end up
        if mine is not None and p != mine:
            # the plan's rank sends member j its part; nothing else of j's is needed
            rect = intersect(own, parts[j])
            if not is_empty(rect):
                rnd.transfers.append(Transfer(lay.rank(mine), dst, rect, spans[mine]))
            continue
        rnd.expect[dst] = []
        for q in members:
            if q == p:
                continue
            src = lay.rank(q)
            rnd.expect[dst].append((src, spans[q]))
            rect = intersect(intersect(lay.content(spans[q]), regions[q]), parts[j])
            if not is_empty(rect):
                rnd.transfers.append(Transfer(src, dst, rect, spans[q]))
