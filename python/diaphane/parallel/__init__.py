"""Parallel rendering, as the user sees it: open a driver for a mode and give it
scenes.  The pieces live in :mod:`diaphane.decompose`, :mod:`diaphane.composite`,
:mod:`diaphane.transport` and :mod:`diaphane.drivers`; this package keeps the
public names (``diaphane.parallel.comm.world``,
``diaphane.parallel.sortlast.SortLastRenderer``) where they were."""

from ..drivers import MODES, open_driver

__all__ = ["MODES", "open_driver"]
