"""Load balancing of image strips across unequal workers.

The classic estimate (as in the sort-first study this follows): with ``w_i`` the
work worker ``i`` did in the last frame (in samples, since strips differ in
cost) and ``m_i`` the time it took,

    r_i(t) = (w_i / m_i) / Σ_j (w_j / m_j)
    p_i(t) = α · p_i(t−1) + (1 − α) · r_i(t),     p_i(0) = 1/n

``α`` (default 0.9) makes the estimate forget slowly, so one noisy frame moves
it little.  Strips are cut so that each worker's expected cost, from the
previous frame's cost per row, matches its share ``p_i``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

DEFAULT_ALPHA = 0.9


class Balancer:
    def __init__(self, workers: int, alpha: float = DEFAULT_ALPHA) -> None:
        if workers < 1:
            raise ValueError(f"need at least one worker, got {workers}")
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"alpha must be in [0, 1), got {alpha}")
        self.n = workers
        self.alpha = alpha
        self.p = np.full(workers, 1.0 / workers)
        self.history: list[np.ndarray] = [self.p.copy()]

    def update(self, work: Sequence[float], seconds: Sequence[float]) -> np.ndarray:
        """Fold one frame's measurements into the estimate (workers that did no
        work keep their estimate's weight in the new share)."""
        w = np.asarray(work, float)
        m = np.asarray(seconds, float)
        speed = np.where((m > 0) & (w > 0), w / np.maximum(m, 1e-12), np.nan)
        if np.all(np.isnan(speed)):
            return self.p
        # a worker without a measurement this frame is assumed to keep its speed
        known = ~np.isnan(speed)
        total_known = speed[known].sum()
        r = np.empty(self.n)
        r[known] = speed[known] / total_known * self.p[known].sum()
        r[~known] = self.p[~known]
        r /= r.sum()
        self.p = self.alpha * self.p + (1.0 - self.alpha) * r
        self.p /= self.p.sum()
        self.history.append(self.p.copy())
        return self.p

    def cut(self, height: int, row_cost: np.ndarray | None = None) -> list[tuple[int, int]]:
        """Row ranges ``[y0, y1)`` per worker whose expected costs are in the
        proportions ``p`` (uniform cost per row when nothing is known yet)."""
        cost = np.ones(height) if row_cost is None else np.maximum(np.asarray(row_cost, float), 1e-9)
        cum = np.concatenate(([0.0], np.cumsum(cost)))
        targets = np.cumsum(self.p)[:-1] * cum[-1]
        cuts = np.searchsorted(cum, targets).tolist()
        edges = [0] + [int(min(max(c, 0), height)) for c in cuts] + [height]
        for i in range(1, len(edges)):
            edges[i] = max(edges[i], edges[i - 1])
        return [(edges[i], edges[i + 1]) for i in range(self.n)]


def equal_strips(height: int, n: int) -> list[tuple[int, int]]:
    return [(height * i // n, height * (i + 1) // n) for i in range(n)]


def row_costs(height: int, strips: Sequence[tuple[int, int]], samples: Sequence[float]) -> np.ndarray:
    """Cost per row estimated from each strip's samples spread evenly over its rows."""
    cost = np.zeros(height)
    for (y0, y1), s in zip(strips, samples):
        if y1 > y0:
            cost[y0:y1] = s / (y1 - y0)
    return cost
