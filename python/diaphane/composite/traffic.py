"""Message traffic of the compositing strategies, counted by the in-process
communicator on synthetic partial images, set against the textbook figures.

Every rank draws an opaque partial covering the whole image (dense transfers,
so the counts depend only on the schedule), in a scrambled visibility order.
The default image is tall and narrow (32×512) so that the row strips of up to
256 ranks are never empty; bytes are payload bytes, without message headers.
"""

from __future__ import annotations

import math

import numpy as np

from ..model.image import Partial
from ..transport.threads import run_threads
from . import STRATEGIES, Scratch, execute, gather
from .radix_k import choose_factors

HEADER = 48  # bytes of a message header


def _partial(rank: int, size: tuple[int, int], rect=None) -> Partial:
    w, h = size
    rect = rect or (0, 0, w, h)
    rw, rh = rect[2] - rect[0], rect[3] - rect[1]
    rng = np.random.default_rng(rank)
    a = rng.uniform(0.2, 0.9, (rh, rw, 1)).astype(np.float32)
    rgba = np.concatenate([rng.uniform(0, 1, (rh, rw, 3)).astype(np.float32) * a, a], axis=2)
    return Partial("composite", "color", rect, size, rect, rgba=np.ascontiguousarray(rgba))


def simulate(strategy: str, n: int, size: tuple[int, int] = (32, 512), options: dict | None = None) -> dict:
    """Run one compositing of ``n`` ranks with thread ranks; return the counts."""
    strat = STRATEGIES[strategy]
    order = list(np.random.default_rng(n).permutation(n))
    w, h = size
    rects = [(0, 0, w, h)] * n

    # one plan for all thread ranks (each MPI rank derives the same plan itself)
    plan = strat.plan(rects, order, size, **(options or {}))
    for rnd in plan.rounds:
        rnd.sends(0)  # build the transfer index once, before the threads share it

    def body(comm):
        piece = execute(comm, plan, _partial(comm.rank, size), Scratch())
        before = comm.counters.snapshot()
        gather(comm, plan, piece, "composite", 0, Scratch())
        after = comm.counters.snapshot()
        return before, after, len(plan.rounds), len(plan.notes.get("folded", []))

    out = run_threads(n, body)
    # payload bytes: what the textbook counts (each message also carries a 48-byte header)
    comp_recv = [b["bytes_recv"] - HEADER * b["messages_recv"] for b, _, _, _ in out]
    comp_msgs = sum(b["messages_sent"] for b, _, _, _ in out)
    gather_recv = out[0][1]["bytes_recv"] - out[0][0]["bytes_recv"]
    return {
        "strategy": strategy, "ranks": n, "size": list(size), "image_bytes": w * h * 16,
        "busiest_recv_bytes": max(comp_recv), "messages": comp_msgs, "rounds": out[0][2],
        "idle_ranks": out[0][3], "gather_recv_bytes": gather_recv,
    }


def textbook(strategy: str, n: int) -> dict:
    """The textbook figures for ``n`` ranks: bytes received by the busiest rank
    (in images), messages and rounds of the compositing (before the gather)."""
    p2 = 1 << (n.bit_length() - 1)
    if n == 1:
        return {"busiest_images": 0.0, "messages": 0, "rounds": 0}
    if strategy == "serial":
        return {"busiest_images": n - 1, "messages": n - 1, "rounds": 1}
    if strategy == "direct-send":
        return {"busiest_images": (n - 1) / n, "messages": n * (n - 1), "rounds": 1}
    if strategy == "binary-swap":
        fold = 1 if n != p2 else 0
        rounds = int(math.log2(p2)) + fold
        # the fold sends one image from each of the n - p2 extra ranks
        return {"busiest_images": (1 - 1 / p2) + fold, "messages": (n - p2) + p2 * int(math.log2(p2)),
                "rounds": rounds}
    if strategy == "radix-k":
        f = choose_factors(n)
        return {"busiest_images": 1 - 1 / n, "messages": sum(n * (k - 1) for k in f), "rounds": len(f)}
    if strategy == "tree":
        r = math.ceil(math.log2(n))
        return {"busiest_images": r, "messages": n - 1, "rounds": r}
    raise KeyError(strategy)


def table(ranks=(2, 3, 4, 5, 7, 8, 16, 64, 256), size=(32, 512)) -> list[dict]:
    rows = []
    for name in STRATEGIES:
        for n in ranks:
            got = simulate(name, n, size)
            tb = textbook(name, n)
            got["busiest_images"] = got["busiest_recv_bytes"] / got["image_bytes"]
            got["textbook"] = tb
            rows.append(got)
    return rows


def markdown(rows: list[dict]) -> str:
    out = ["| strategy | N | busiest rank receives (images) | textbook | messages | textbook | rounds | "
           "textbook | idle ranks |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t = r["textbook"]
        out.append(f"| {r['strategy']} | {r['ranks']} | {r['busiest_images']:.3f} | {t['busiest_images']:.3f} | "
                   f"{r['messages']} | {t['messages']} | {r['rounds']} | {t['rounds']} | {r['idle_ranks']} |")
    return "\n".join(out)
