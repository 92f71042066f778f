"""``diaphane relay``: the display daemon (:mod:`diaphane.view.relay`) as its own process."""

from __future__ import annotations

import argparse
import asyncio
import sys

from ..errors import SceneError


def add_relay_parser(sub) -> None:
    from . import COMMANDS
    from .options import _positive_float
    r = sub.add_parser("relay", help=COMMANDS["relay"][1], description=COMMANDS["relay"][1] + ". Prints the "
                       "viewer URL (with its token); jobs attach with diaphane serve VOL --relay HOST:PORT "
                       "--secret-file FILE.")
    r.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    r.add_argument("--port", type=int, default=8800, help="port for viewers and jobs (0: any free port)")
    r.add_argument("--secret-file", metavar="FILE", help="the job secret (created with mode 0600 when missing); "
                   "or set DIAPHANE_RELAY_SECRET")
    r.add_argument("--link-mbps", type=_positive_float, default=None, metavar="M",
                   help="throttle each viewer's stream to M Mbit/s (a token bucket; for tests of slow links)")
    r.add_argument("-q", "--quiet", action="store_true", help="do not log jobs attaching and leaving")


def cmd_relay(args: argparse.Namespace) -> int:
    from ..view.relay import Relay, read_secret
    if not 0 <= args.port < 65536:
        raise SceneError(f"--port must be in 0..65535, got {args.port}")
    created = args.secret_file is not None and not _exists(args.secret_file)
    secret = read_secret(args.secret_file, create=True)
    relay = Relay(secret, host=args.host, port=args.port, link_mbps=args.link_mbps)
    if not args.quiet:
        relay.log = lambda m: print(f"diaphane relay: {m}", file=sys.stderr, flush=True)
    if created:
        print(f"diaphane relay: created the job secret in {args.secret_file} (mode 0600)", file=sys.stderr)
    try:
        asyncio.run(relay.run(announce=lambda m: print(m, flush=True)))
    except OSError as exc:
        raise SceneError(f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}") from None
    return 0


def _exists(path: str) -> bool:
    import os
    return os.path.exists(path)
