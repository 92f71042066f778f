"""``mpiexec -n N diaphane serve ... --parallel sort-last|sort-first``: rank 0
serves, every rank renders.

Rank 0's render thread broadcasts each view state to the other ranks, which
loop on it.  Sort-last: every rank renders its brick, the partial images are
composited into strips aligned to 16 rows, and every rank colours, puts the
background under and compresses its own strip (parallel compression); the
pieces travel to rank 0 and on to the viewer, which draws each at its offset.
Sort-first: rank 0 is the console and compresses the assembled frame.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np

from ..errors import SceneError
from .engine import Piece, Rendered, encode

TAG_PIECE = 31


class SortLastEngine:
    def __init__(self, comm, source, n_steps: int = 1) -> None:
        from ..parallel.sortlast import SortLastRenderer
        self.comm = comm
        self.renderer = SortLastRenderer(comm, source)
        self.n_steps = n_steps

    def ready(self, t: int) -> bool:
        return True

    def render(self, state, width: int, height: int, codec: str) -> Rendered:
        self.comm.bcast(("render", state, width, height, codec), 0)
        return render_pieces(self.comm, self.renderer, state, width, height, codec)

    def close(self) -> None:
        self.comm.bcast(("stop",), 0)


def render_pieces(comm, renderer, state, width, height, codec) -> Rendered | None:
    """Every rank: composite, then colour and compress its own strip; rank 0
    collects the pieces."""
    from ..parallel.compositing import execute, resolve
    from ..render import Partial, finish, render_partial
    from .. import _native
    t0 = time.perf_counter()
    tf = state.transfer_function()
    cam = state.camera
    lo, hi = renderer.brick.bounds
    rect = _native.box_rect(cam.native(), width, height, lo, hi)
    if rect[2] > rect[0] and rect[3] > rect[1]:
        part = render_partial(renderer.brick, cam, tf, width, height, step=state.step, method=state.method,
                              shading=state.shading, early_termination=state.early_termination, rect=rect)
    else:
        from ..render import method_info
        info = method_info(state.method)
        part = Partial(info["name"], info["partial"], (0, 0, 0, 0), (width, height), None)
    t1 = time.perf_counter()
    rects = [g if g is not None else (0, 0, 0, 0) for g in comm.allgather(part.bbox)]
    order = renderer.tree.visibility_order(cam, renderer.origin)
    strat = resolve("direct-send", comm.size, width * height)
    # strips of the whole image, 16-row aligned, one per rank: each rank's piece
    # of the final image is a band it can compress alone (JPEG MCUs never straddle)
    plan = strat.plan(rects, order, (width, height), align=16, full=True)
    piece = execute(comm, plan, part, renderer.scratch)
    t2 = time.perf_counter()
    data = b""
    prect = plan.pieces.get(comm.rank, (0, 0, 0, 0))
    if piece is not None:
        img = finish(piece, tf)
        data = encode(img.to_uint8(state.background), codec, state.jpeg_quality)
    t3 = time.perf_counter()
    # pieces to rank 0 as bytes (allgather of small metadata, bytes point to point)
    meta = comm.allgather((prect, len(data), (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3))
    if comm.rank != 0:
        if data:
            comm.isend(np.frombuffer(data, np.uint8), 0, TAG_PIECE).wait()
        return None
    pieces = []
    for r, (pr, n, *_rest) in enumerate(meta):
        if n == 0 or pr[2] <= pr[0] or pr[3] <= pr[1]:
            continue
        if r == 0:
            pdata = data
        else:
            buf = np.empty(n, np.uint8)
            comm.irecv(buf, r, TAG_PIECE).wait()
            pdata = buf.tobytes()
        pieces.append(Piece(tuple(pr), codec, pdata))
    return Rendered(pieces, (width, height), max(m[2] for m in meta), max(m[3] for m in meta),
                    max(m[4] for m in meta), state.time)


class SortFirstEngine:
    def __init__(self, comm, volume, n_steps: int = 1) -> None:
        self.comm, self.volume, self.n_steps = comm, volume, n_steps

    def ready(self, t: int) -> bool:
        return True

    def render(self, state, width: int, height: int, codec: str) -> Rendered:
        from ..parallel import sortfirst as sf
        self.comm.bcast(("render", state, width, height, codec), 0)
        t0 = time.perf_counter()
        job = sf.Job(state.camera, state.transfer_function(), width, height, method=state.method, step=state.step,
                     shading=state.shading, early_termination=state.early_termination)
        img = sf.render_sort_first(self.comm, self.volume, [job], scheme="preassign", mode="tiles")[0]
        t1 = time.perf_counter()
        data = encode(img.to_uint8(state.background), codec, state.jpeg_quality)
        t2 = time.perf_counter()
        return Rendered([Piece((0, 0, width, height), codec, data)], (width, height), (t1 - t0) * 1e3, 0.0,
                        (t2 - t1) * 1e3, state.time, img)

    def close(self) -> None:
        self.comm.bcast(("stop",), 0)


def serve_parallel(comm, args) -> int:
    """Rank 0 serves and drives; the others render on command until stopped."""
    from ..cli import load_source, load_volume, _Domain
    from ..parallel.comm import guarded
    from .app import Server, apply_render_args, initial_state, make_token, volume_info

    def run() -> int:
        mode = args.parallel or "sort-last"
        if mode == "sort-last":
            engine = SortLastEngine(comm, load_source(args))
            domain = _Domain(engine.renderer)
            like = domain
            like.name = "volume"
        else:
            vol = load_volume(args)
            engine = SortFirstEngine(comm, vol)
            like = vol
        if comm.rank != 0:
            while True:
                cmd = comm.bcast(None, 0)
                if cmd[0] == "stop":
                    return 0
                _, state, w, h, codec = cmd
                if mode == "sort-last":
                    render_pieces(comm, engine.renderer, state, w, h, codec)
                else:
                    from ..parallel import sortfirst as sf
                    job = sf.Job(state.camera, state.transfer_function(), w, h, method=state.method,
                                 step=state.step, shading=state.shading, early_termination=state.early_termination)
                    sf.render_sort_first(comm, vol, [job], scheme="preassign", mode="tiles")
        state = initial_state(like, args.size)
        apply_render_args(state, args)
        token = None if args.no_token else make_token()
        server = Server(engine, state, volume_info(like), host=args.host, port=args.port, token=token)
        try:
            asyncio.run(server.run(announce=lambda m: print(m + f"  ({comm.size} ranks, {mode})", flush=True)))
        except OSError as exc:
            raise SceneError(f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}") from None
        finally:
            engine.close()
        return 0

    return guarded(comm, run)
