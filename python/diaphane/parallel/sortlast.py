"""Sort-last rendering (public names kept; the driver lives in :mod:`diaphane.drivers.sortlast`)."""

from ..drivers.sortlast import SortLastDriver, SortLastRenderer, render_sort_last

__all__ = ["SortLastDriver", "SortLastRenderer", "render_sort_last"]
