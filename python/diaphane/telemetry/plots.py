"""Plots drawn from telemetry records, as plain SVG (no plotting library needed):
:func:`gantt_svg` draws one frame as a per-rank timeline and :func:`curves_svg`
draws lines of a metric against a parameter.
"""

from __future__ import annotations

import html
import statistics
from typing import Iterable, Sequence

STAGE_COLOURS = {"read": "#8c6d31", "render": "#3182bd", "composite": "#e6550d", "gather": "#31a354",
                 "finish": "#756bb1", "wait": "#bdbdbd", "compress": "#de2d26", "send": "#636363"}


def _svg(width: int, height: int, body: list[str]) -> str:
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
            f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="12">\n'
            f'<rect width="100%" height="100%" fill="white"/>\n' + "\n".join(body) + "\n</svg>\n")


def gantt_svg(records: Sequence[dict], title: str = "", table: Sequence[Sequence[str]] | None = None) -> str:
    """One frame's stages per rank (records of the same frame, one per rank)."""
    recs = sorted(records, key=lambda r: r["rank"])
    end = max((b for r in recs for _, _, b in r.get("timeline", [])), default=1e-3) or 1e-3
    left, top, row, plot_w = 70, 40, 26, 640
    h = top + row * len(recs) + 60 + (20 * (len(table) + 1) if table else 0)
    body = [f'<text x="{left}" y="22" font-size="14" font-weight="bold">{html.escape(title)}</text>']
    for i, r in enumerate(recs):
        y = top + i * row
        body.append(f'<text x="8" y="{y + 16}">rank {r["rank"]}</text>')
        body.append(f'<rect x="{left}" y="{y + 3}" width="{plot_w}" height="{row - 6}" fill="#f4f4f4"/>')
        for stage, a, b in r.get("timeline", []):
            x = left + plot_w * a / end
            w = max(plot_w * (b - a) / end, 0.5)
            body.append(f'<rect x="{x:.2f}" y="{y + 3}" width="{w:.2f}" height="{row - 6}" '
                        f'fill="{STAGE_COLOURS.get(stage, "#999")}"><title>{html.escape(stage)}: '
                        f'{(b - a) * 1e3:.2f} ms</title></rect>')
    y = top + row * len(recs) + 16
    for j in range(6):
        x = left + plot_w * j / 5
        body.append(f'<line x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{y - 10}" stroke="#ccc"/>')
        body.append(f'<text x="{x:.1f}" y="{y + 4}" text-anchor="middle">{end * 1e3 * j / 5:.1f} ms</text>')
    x = left
    for stage in ("render", "composite", "gather", "finish"):
        body.append(f'<rect x="{x}" y="{y + 14}" width="12" height="12" fill="{STAGE_COLOURS[stage]}"/>')
        body.append(f'<text x="{x + 16}" y="{y + 24}">{stage}</text>')
        x += 100
    if table:
        ty = y + 50
        for k, rowv in enumerate(table):
            weight = ' font-weight="bold"' if k == 0 else ""
            for c, cell in enumerate(rowv):
                body.append(f'<text x="{8 + 120 * c}" y="{ty + 20 * k}"{weight}>{html.escape(str(cell))}</text>')
    return _svg(left + plot_w + 30, h, body)


def curves_svg(series: dict[str, list[tuple[float, float]]], xlabel: str, ylabel: str, title: str = "") -> str:
    """Lines of (x, y) points, one per series name."""
    pts = [p for s in series.values() for p in s]
    if not pts:
        return _svg(200, 50, ['<text x="10" y="30">no data</text>'])
    x0, x1 = min(p[0] for p in pts), max(p[0] for p in pts)
    y1 = max(p[1] for p in pts) * 1.1 or 1.0
    x1 = x1 if x1 > x0 else x0 + 1
    left, top, w, h = 70, 40, 520, 300
    palette = ["#3182bd", "#e6550d", "#31a354", "#756bb1", "#de2d26", "#636363", "#8c6d31"]
    body = [f'<text x="{left}" y="22" font-size="14" font-weight="bold">{html.escape(title)}</text>',
            f'<rect x="{left}" y="{top}" width="{w}" height="{h}" fill="none" stroke="#999"/>']

    def sx(x):
        return left + w * (x - x0) / (x1 - x0)

    def sy(y):
        return top + h - h * y / y1

    for j in range(6):
        yv = y1 * j / 5
        body.append(f'<text x="{left - 6}" y="{sy(yv) + 4:.1f}" text-anchor="end">{yv:.3g}</text>')
    for xv in sorted({p[0] for p in pts}):
        body.append(f'<text x="{sx(xv):.1f}" y="{top + h + 16}" text-anchor="middle">{xv:g}</text>')
    body.append(f'<text x="{left + w / 2}" y="{top + h + 36}" text-anchor="middle">{html.escape(xlabel)}</text>')
    body.append(f'<text x="16" y="{top + h / 2}" transform="rotate(-90 16 {top + h / 2})" '
                f'text-anchor="middle">{html.escape(ylabel)}</text>')
    for i, (name, s) in enumerate(series.items()):
        col = palette[i % len(palette)]
        s = sorted(s)
        path = " ".join(f"{'M' if k == 0 else 'L'}{sx(x):.1f},{sy(y):.1f}" for k, (x, y) in enumerate(s))
        body.append(f'<path d="{path}" fill="none" stroke="{col}" stroke-width="2"/>')
        for x, y in s:
            body.append(f'<circle cx="{sx(x):.1f}" cy="{sy(y):.1f}" r="3" fill="{col}"/>')
        body.append(f'<text x="{left + w + 10}" y="{top + 16 + 18 * i}" fill="{col}">{html.escape(name)}</text>')
    return _svg(left + w + 160, top + h + 50, body)


def frame_summary(records: Iterable[dict]) -> dict:
    """Max over ranks of each stage of one frame (the frame waits for the slowest rank)."""
    recs = list(records)
    out = {k: max(r.get(k, 0.0) for r in recs) for k in ("render", "composite", "gather", "wait", "total")}
    out["bytes"] = sum(r.get("bytes_sent", 0) for r in recs)
    out["busiest_recv"] = max(r.get("bytes_recv", 0) for r in recs)
    return out


def median_of(frames: Sequence[dict], key: str) -> float:
    return statistics.median(f[key] for f in frames)


def stack_svg(svgs: Sequence[str]) -> str:
    """Several SVG charts one below the other in one SVG."""
    return _arrange(svgs, across=False)


def row_svg(svgs: Sequence[str]) -> str:
    """Several SVG charts side by side in one SVG."""
    return _arrange(svgs, across=True)


def _arrange(svgs: Sequence[str], across: bool) -> str:
    import re
    parts, at, width, height = [], 0.0, 0.0, 0.0
    for s in svgs:
        m = re.search(r'width="(\d+(?:\.\d+)?)" height="(\d+(?:\.\d+)?)"', s)
        w, h = (float(m.group(1)), float(m.group(2))) if m else (600.0, 400.0)
        inner = s[s.index(">", s.index("<svg")) + 1:s.rindex("</svg>")]
        parts.append(f'<g transform="translate({at:.0f} 0)">{inner}</g>' if across else
                     f'<g transform="translate(0 {at:.0f})">{inner}</g>')
        at += w if across else h
        width, height = (at, max(height, h)) if across else (max(width, w), at)
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0f}" height="{height:.0f}" '
            f'font-family="sans-serif" font-size="12">\n' + "\n".join(parts) + "\n</svg>\n")
