"""Drivers: one per mode of running a frame, all behind one interface.

>>> from diaphane.drivers import open_driver
>>> from diaphane.transport import world
>>> driver = open_driver(world(), volume, mode="sort-last")          # doctest: +SKIP
>>> image = driver.frame(scene)    # every rank calls it; the image on rank 0   # doctest: +SKIP

``render``, ``bench``, ``serve`` and ``animate`` all go through these; a driver
keeps its decomposition, bricks, balancer, prefetcher and buffers from frame to
frame and rebuilds only what a change invalidates (a new time step: the data
of that step; a new transfer function: the classification, cached per table
by the renderer).  :data:`MODES` is the registry: tests iterate it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..errors import SceneError
from .base import STOP, Driver, Frame, ListSource, Piece, Source
from .groups import GroupsDriver
from .single import SingleDriver
from .sortfirst import SortFirstDriver
from .sortlast import SortLastDriver


@dataclass(frozen=True)
class Mode:
    name: str
    driver: type
    description: str
    #: every rank holds the whole volume
    replicated: bool
    #: renders time series across processor groups
    series_only: bool = False


MODES: dict[str, Mode] = {m.name: m for m in (
    Mode("single", SingleDriver, "one process renders every frame (all its cores)", True),
    Mode("sort-last", SortLastDriver, "every rank renders its brick; partial images composited in visibility "
         "order", False),
    Mode("sort-first", SortFirstDriver, "every worker holds the volume; rank 0 hands out strips or tiles, "
         "balanced, with frames in flight", True),
    Mode("groups", GroupsDriver, "L processor groups render the frames of a time series, sort-last or "
         "sort-first inside each group, reading ahead", False, series_only=True),
)}


def open_driver(comm, source: Any, mode: str = "single", **options: Any) -> Driver:
    """The driver of ``mode`` for this rank (every rank opens one, together).

    ``source`` is a :class:`~diaphane.Volume`, a file source or a series;
    ``options`` go to the mode's driver (see each class).  ``groups`` mode
    takes ``groups=L`` and ``inner="sort-last"|"sort-first"``.
    """
    key = str(mode).strip().lower()
    if key not in MODES:
        raise SceneError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    return MODES[key].driver(comm, source, **options)


__all__ = ["Driver", "Frame", "GroupsDriver", "ListSource", "MODES", "Mode", "Piece", "STOP", "SingleDriver",
           "SortFirstDriver", "SortLastDriver", "Source", "open_driver"]
