"""``diaphane serve``: the browser viewer over any driver, on one process or
every rank of an MPI run (rank 0 serves; every rank renders).  With
``--relay HOST:PORT`` rank 0 serves no page: it connects out to a relay
(``diaphane relay``) that the viewers attach to."""

from __future__ import annotations

import argparse
import asyncio
import sys
from dataclasses import replace

from ..errors import DiaphaneError, SceneError
from .options import build_scene, load_input, open_for, run_ranks

#: options that say the user chose the transfer function (else the viewer's default)
_TF_OPTIONS = ("scene", "preset", "domain", "max_opacity")


def max_size(text: str) -> int:
    """``--max-size``: the longest side of a frame, 16..8192 pixels."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--max-size must be a number of pixels, got {text!r}") from None
    if not 16 <= v <= 8192:
        raise argparse.ArgumentTypeError(f"--max-size must be in 16..8192 pixels, got {text!r}")
    return v


def cmd_serve(args: argparse.Namespace) -> int:
    return run_ranks(args, _serve_rank)


def _serve_rank(comm, args: argparse.Namespace) -> int:
    from ..view.frames import encode_piece
    link, err = None, None
    if args.relay and comm.rank == 0:  # authenticate before reading anything: a wrong secret ends the job at once
        link, err = _connect(args)
    err = comm.bcast(err, 0) if comm.size > 1 else err
    if err:
        if comm.rank == 0:
            print(f"diaphane: error: {err}", file=sys.stderr, flush=True)
        return 2
    source = load_input(args)
    driver = open_for(args, comm, source)
    try:
        histogram = driver.histogram(64)  # every rank counts its part
        if comm.rank != 0:
            while True:
                try:
                    driver.follow(None, None, encode=encode_piece)
                    return 0
                except DiaphaneError:
                    continue  # rank 0 reports it to the viewer; the next change renders again
        return _serve(comm, args, driver, histogram, link, source)
    finally:
        if link is not None:
            link.close()
        driver.close()
        if driver.telemetry is not None:
            driver.telemetry.close()


def _connect(args: argparse.Namespace):
    from ..view.joblink import RelayLink
    from ..view.relay import read_secret
    try:
        link = RelayLink(args.relay, read_secret(args.secret_file))
    except DiaphaneError as exc:
        return None, str(exc)
    err = link.connect()
    if err:
        link.close()
        return None, err
    return link, None


def _serve(comm, args: argparse.Namespace, driver, histogram, link=None, source=None) -> int:
    from ..view.server import Server, make_token
    from ..view.state import default_view, domain_info, initial_state
    domain = driver.domain
    scene = build_scene(args, domain)
    if not any(getattr(args, k, None) for k in _TF_OPTIONS) and args.opacity == "ramp":
        base = default_view(domain, args.size)
        scene = scene.replace(transfer_function=base.transfer_function,
                              background=base.background if args.background is None else scene.background)
    state = replace(initial_state(domain, args.size, scene), max_size=args.max_size)
    token = None if args.no_token else make_token()
    adaptive = None
    if args.target_fps:
        from ..view.adaptive import Adaptive
        adaptive = Adaptive(args.target_fps)
    server = Server(driver, state, domain_info(domain, histogram, source), host=args.host, port=args.port,
                    token=token, adaptive=adaptive)
    where = f"  ({comm.size} ranks, {driver.mode})" if comm.size > 1 else ""
    if link is not None:
        server.out = link
        link.attach(server)
        print(f"diaphane: serving through the relay at {link.address}{where}", flush=True)
        server.render_loop()
        if link.error:
            print(f"diaphane: error: {link.error}", file=sys.stderr, flush=True)
            return 2
        return 0
    if args.host not in ("127.0.0.1", "localhost", "::1") and token is None:
        print("diaphane: warning: serving without a token on a public address", file=sys.stderr)
    try:
        asyncio.run(server.run(announce=lambda m: print(m + where, flush=True)))
    except OSError as exc:
        raise SceneError(f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}") from None
    return 0
