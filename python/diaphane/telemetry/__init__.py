"""Telemetry: per-frame, per-rank stage timings, written as JSON lines and drawn as plots.

A record (DESIGN §4) has ``frame``, ``mode``, ``rank``, ``ranks``, ``time_step``
and seconds for ``read``, ``render``, ``composite``, ``gather``, ``encode``,
``total``, plus ``samples``, ``bytes_sent`` and the mode's own state
(``shares`` for sort-first, ``brick`` for sort-last, ``group`` for groups);
sort-last records also carry a ``timeline`` of ``(stage, start, end)``
intervals.  Every driver hands each finished frame's records to its
telemetry writer on the display rank (:class:`JsonlWriter`: one JSON line per
frame and rank).  Frame ids are unique and increasing for a whole run.
"""

from __future__ import annotations

import json
import os
import threading
from typing import Any

from .plots import curves_svg, frame_summary, gantt_svg, median_of, row_svg, stack_svg

#: every line has these (a stage a mode does not have is 0)
FIELDS = ("frame", "mode", "rank", "ranks", "time_step", "render", "composite", "gather", "encode", "samples",
          "bytes_sent")


class JsonlWriter:
    """Writes one JSON line per frame and rank to ``path`` (flushed per frame, so
    a long run can be watched as it goes).  An existing file is replaced only
    with ``overwrite``."""

    def __init__(self, path: str | os.PathLike, overwrite: bool = True) -> None:
        from ..errors import SceneError
        self.path = os.fspath(path)
        if not self.path.lower().endswith(".jsonl"):
            raise SceneError(f"{self.path}: telemetry is written as JSON lines; give a path ending in .jsonl")
        parent = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(parent):
            raise SceneError(f"{self.path}: folder {parent} does not exist")
        if os.path.exists(self.path) and not overwrite:
            raise SceneError(f"{self.path}: exists; pass --overwrite to replace it")
        self.fh = open(self.path, "w")
        self.lock = threading.Lock()
        self.lines = 0

    def write_frame(self, frame: Any, mode: str) -> None:
        with self.lock:
            for rec in frame.records:
                line = {k: rec.get(k, 0) for k in FIELDS}
                line["mode"] = rec.get("mode", mode)
                line["frame"] = frame.id
                line.update({k: v for k, v in rec.items() if k not in line and k != "timeline"})
                self.fh.write(json.dumps(line, default=_plain) + "\n")
                self.lines += 1
            self.fh.flush()

    def close(self) -> None:
        with self.lock:
            if not self.fh.closed:
                self.fh.close()


def _plain(v: Any) -> Any:
    """numpy scalars and tuples as JSON values."""
    if hasattr(v, "item"):
        return v.item()
    if isinstance(v, (set, tuple)):
        return list(v)
    return str(v)


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    with open(path) as fh:
        return [json.loads(line) for line in fh if line.strip()]


__all__ = ["FIELDS", "JsonlWriter", "curves_svg", "frame_summary", "gantt_svg", "median_of", "read_jsonl",
           "row_svg", "stack_svg"]
