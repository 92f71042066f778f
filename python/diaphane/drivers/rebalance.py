"""Dynamic balancing of a sort-last driver (``balance="dynamic"``): before every
frame the ranks agree on new kd split planes (:mod:`diaphane.decompose.dynamic`)
and each rank moves to its new brick, reading only the slabs it gains.

Each rank predicts the frame's cost per macrocell of its brick (the pixels every
non-transparent cell covers) and multiplies it by its own speed: the measured
cost of its last frame (render seconds, or samples) over that frame's
prediction.  So a first frame, or one after a transfer-function change, moves
the planes from the prediction alone (the speed is 1 until a frame is
measured, or stays what it was), a slower rank weighs its planes more, and the
camera's motion is followed before it has been measured.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from ..decompose.dynamic import COSTS, PlaneMover, Report, box_difference, overlap, profiles_from_cells, scaled
from ..errors import SceneError
from ..model.scene import Scene
from ..model.volume import Volume, grow_box

BALANCES = ("static", "dynamic")


class Balancing:
    """One rank's side of the dynamic balance of a sort-last driver."""

    def __init__(self, driver, cost: str = "time", threshold: float = 0.10) -> None:
        if cost not in COSTS:
            raise SceneError(f"balance cost must be one of {', '.join(COSTS)}, got {cost!r}")
        self.d = driver
        self.cost = cost
        self.mover = PlaneMover(threshold=threshold, restart=2 * threshold)
        self.speed: float | None = None       # measured cost per predicted unit, last frame
        self.predicted: dict[int, float] = {}  # frame id -> this rank's predicted total
        self.last: dict = {}

    def before(self, scene: Scene, fid: int) -> dict:
        """Agree on the planes for the frame ``fid`` of ``scene``; move if they moved.
        Returns what the frame's record notes of it."""
        d = self.d
        t0 = time.perf_counter()
        brick = d._brick_at(scene.time_step)
        cells, edge = brick.native().predicted_cost(scene.camera.native(), scene.width, scene.height,
                                                    scene.transfer_function.native(), scene.step, scene.method)
        profiles = profiles_from_cells(np.asarray(cells, np.float64), edge, d.stored, d.owned)
        total = float(sum(p.sum() for p in profiles[:1]))
        self.predicted[fid] = total
        speeds = d.comm.allgather(self.speed)
        known = [s for s in speeds if s is not None and s > 0]
        fill = statistics.median(known) if known else 1.0
        speed = self.speed if self.speed is not None and self.speed > 0 else fill
        expected = speed * total
        reports = d.comm.allgather(Report(expected, d.owned, scaled(profiles, expected)))
        imbalance = self.mover.imbalance([r.cost for r in reports])
        moved = self.mover.propose(d.tree, reports)
        bytes_moved = 0
        if moved is not None:
            bytes_moved = d._move_to(moved, scene.time_step)
        note = {"predicted_imbalance": imbalance, "moved": moved is not None, "bytes_moved": bytes_moved,
                "planes": [n.split for n in d.tree.splits()], "balance_seconds": time.perf_counter() - t0}
        self.last = note
        return note

    def after(self, record: dict) -> None:
        """Learn this rank's speed from a finished frame's record."""
        pred = self.predicted.pop(record["frame"], 0.0)
        measured = record["render"] if self.cost == "time" else float(record["samples"])
        if pred > 0 and measured > 0:
            self.speed = measured / pred


def move_brick(driver, tree, t: int) -> int:
    """Give ``driver`` the brick of ``tree`` for this rank, for time step ``t``:
    a view of an in-memory volume, or the old brick's voxels where the boxes
    overlap and the gained slabs read from the source.  Returns the bytes read."""
    d = driver
    old_stored = d.stored
    old = d.brick if not isinstance(d.source, Volume) else None
    d.tree = tree
    d.owned = tree.leaves[d.comm.rank]
    d.stored = grow_box(d.owned, d.dims, shading=True)
    if isinstance(d.source, Volume):
        d._brick = None
        return 0
    new = np.empty(tuple(hi - lo for lo, hi in reversed(d.stored)), d.dtype)
    common = overlap(d.stored, old_stored)
    if common is not None and old is not None:
        dst = tuple(slice(lo - s0, hi - s0) for (lo, hi), (s0, _) in zip(reversed(common), reversed(d.stored)))
        src = tuple(slice(lo - s0, hi - s0) for (lo, hi), (s0, _) in zip(reversed(common), reversed(old_stored)))
        new[dst] = old.array[src]
    read = 0
    for box in box_difference(d.stored, old_stored if common is not None else ((0, 0), (0, 0), (0, 0))):
        part = d.source.read(box, t)
        dst = tuple(slice(lo - s0, hi - s0) for (lo, hi), (s0, _) in zip(reversed(box), reversed(d.stored)))
        new[dst] = part
        read += int(np.prod([hi - lo for lo, hi in box])) * np.dtype(d.dtype).itemsize
    d.data.close()
    d._open_data()
    d.data.adopt(t, new)
    return read


def check_balance(balance: Any) -> str:
    key = str(balance).strip().lower()
    if key not in BALANCES:
        raise SceneError(f"--balance must be one of {', '.join(BALANCES)}, got {balance!r}")
    return key


__all__ = ["BALANCES", "Balancing", "check_balance", "move_brick"]
