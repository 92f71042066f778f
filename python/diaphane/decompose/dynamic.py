"""View-dependent load balancing of a sort-last kd-tree: the split planes move
toward equal cost per rank, frame after frame, and no pixel changes.

After each frame every rank reports its cost (render seconds, or samples
interpolated: deterministic) and its *profile*: how that cost spreads over its
voxel planes along each axis.  The shape of a profile comes from the predicted
cost of its macrocells (the pixels each non-transparent cell covers,
``grid/cost.rs``), interpolated uniformly within each macrocell layer and
scaled to the measured total, so a rank that is slower per sample (a CPU
beside GPUs, a loaded node) weighs its planes more.  Before a first frame, and
for a frame whose transfer function changed, the predicted cost alone is used,
so an edit that makes one region opaque moves the planes before the first slow
frame.

Every rank gathers the same reports and :meth:`PlaneMover.propose` derives the
same new planes from them (deterministic: no rank decides alone).  For each
split, low side first, the imbalance is the relative difference of the cost per
rank of its two sides; a split at rest starts moving when it exceeds
``restart`` (hysteresis) and keeps moving while it exceeds ``threshold``; a
moving split goes ``gain`` of the way (at least half) to the plane where the
summed profile divides the cost in the proportion of the ranks on each side,
on voxel planes, keeping one plane per rank on each side.  Ownership by
position (DESIGN §2) makes every split render the same samples, so the image
is the same after every move.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .kdtree import Box, KdTree

COSTS = ("time", "samples")


def profiles_from_cells(cells: np.ndarray, edge: int, stored: Box, owned: Box) -> list[np.ndarray]:
    """A brick's cost along each axis (x, y, z), per owned voxel plane, from its
    macrocell costs ``cells[mz, my, mx]`` (edge ``edge`` voxel cells, covering
    the stored box): each cell's cost spread evenly over the planes it covers."""
    out = []
    sums = (cells.sum(axis=(0, 1)), cells.sum(axis=(0, 2)), cells.sum(axis=(1, 2)))  # per mx, my, mz
    for a in range(3):
        s0, s1 = stored[a]
        o0, o1 = owned[a]
        per_cell = sums[a]
        prof = np.zeros(o1 - o0)
        for k, c in enumerate(per_cell):
            if c <= 0:
                continue
            lo, hi = s0 + k * edge, min(s0 + (k + 1) * edge, s1 - 1)  # the voxel cells it covers
            lo_o, hi_o = max(lo, o0), min(hi, o1)
            if hi_o > lo_o and hi > lo:
                prof[lo_o - o0:hi_o - o0] += c / (hi - lo)
        out.append(prof)
    return out


def scaled(profiles: list[np.ndarray], total: float) -> list[np.ndarray]:
    """Profiles rescaled so each sums to ``total`` (uniform when they are all zero)."""
    out = []
    for p in profiles:
        s = float(p.sum())
        out.append(p * (total / s) if s > 0 else np.full(p.size, total / max(p.size, 1)))
    return out


@dataclass
class Report:
    """One rank's cost and profiles for the last frame."""

    cost: float
    owned: Box
    profiles: list[np.ndarray]


@dataclass
class PlaneMover:
    """The state of the balancing: which splits are moving (hysteresis)."""

    threshold: float = 0.10
    restart: float = 0.20
    gain: float = 0.75
    moving: dict[int, bool] = field(default_factory=dict)
    #: per split: the sign of its last imbalance and its own gain, halved when
    #: the imbalance changes sign (the last move overshot), regrown otherwise
    sign: dict[int, int] = field(default_factory=dict)
    gains: dict[int, float] = field(default_factory=dict)

    def imbalance(self, costs: Sequence[float]) -> float:
        """max / mean of the ranks' costs (1 is perfect)."""
        mean = float(np.mean(costs)) if len(costs) else 0.0
        return float(np.max(costs)) / mean if mean > 0 else 1.0

    def propose(self, tree: KdTree, reports: Sequence[Report]) -> KdTree | None:
        """The tree with its planes moved, or None when no split moves."""
        planes, changed = [], False
        for i, node in enumerate(tree.splits()):
            a, b = node.parts
            m = a + (b - a) // 2
            c_low = sum(reports[r].cost for r in range(a, m)) / (m - a)
            c_high = sum(reports[r].cost for r in range(m, b)) / (b - m)
            mean = 0.5 * (c_low + c_high)
            imb = abs(c_low - c_high) / mean if mean > 0 else 0.0
            moving = self.moving.get(i, False)
            moving = imb > (self.threshold if moving else self.restart)
            self.moving[i] = moving
            s = node.split
            sign = 1 if c_low > c_high else -1
            g = self.gains.get(i, self.gain)
            if i in self.sign and self.sign[i] != sign:
                g = max(0.5 * g, 0.5 * self.gain * 0.25)
            elif i in self.sign:
                g = min(1.0, 1.25 * g)
            self.sign[i], self.gains[i] = sign, g
            if moving:
                target = self._equal_cost_plane(node, reports, (m - a) / (b - a))
                if target is not None:
                    step = g * (target - s)
                    s_new = s + int(math.copysign(math.ceil(abs(step) - 1e-9), step)) if step else s
                    lo, hi = node.box[node.axis]
                    s_new = min(max(s_new, lo + (m - a)), hi - (b - m))
                    changed |= s_new != s
                    s = s_new
            planes.append(s)
        return tree.with_planes(planes) if changed else None

    @staticmethod
    def _equal_cost_plane(node, reports: Sequence[Report], fraction: float) -> float | None:
        """The (fractional) plane along the node's axis where the summed profile of
        its ranks holds ``fraction`` of their cost on the low side."""
        axis = node.axis
        lo, hi = node.box[axis]
        density = np.zeros(hi - lo)
        a, b = node.parts
        for r in range(a, b):
            o0, o1 = reports[r].owned[axis]
            density[o0 - lo:o1 - lo] += reports[r].profiles[axis]
        total = float(density.sum())
        if total <= 0:
            return None
        cum = np.concatenate(([0.0], np.cumsum(density)))
        goal = fraction * total
        k = int(np.searchsorted(cum, goal))
        k = min(max(k, 1), len(cum) - 1)
        # linear within plane k-1's share of the cost
        c0, c1 = cum[k - 1], cum[k]
        frac = (goal - c0) / (c1 - c0) if c1 > c0 else 0.0
        return lo + (k - 1) + frac


def box_difference(new: Box, old: Box) -> list[Box]:
    """Disjoint boxes covering the part of ``new`` outside ``old`` (the slabs a
    rank gains when its brick moves)."""
    out: list[Box] = []
    rest = [list(r) for r in new]
    for a in range(3):
        (n0, n1), (o0, o1) = rest[a], old[a]
        for lo, hi in ((n0, min(n1, o0)), (max(n0, o1), n1)):
            if hi > lo:
                b = [tuple(r) for r in rest]
                b[a] = (lo, hi)
                out.append(tuple(b))  # type: ignore[arg-type]
        rest[a] = [max(n0, o0), min(n1, o1)]
        if rest[a][1] <= rest[a][0]:
            return out
    return out


def overlap(a: Box, b: Box) -> Box | None:
    box = tuple((max(x0, y0), min(x1, y1)) for (x0, x1), (y0, y1) in zip(a, b))
    return None if any(hi <= lo for lo, hi in box) else box  # type: ignore[return-value]
