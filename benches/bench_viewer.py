"""Interactive viewing benchmark: frames per second while the camera moves and
latency from a control message to its frame, measured from a WebSocket client.

    .venv/bin/python benches/bench_viewer.py --seconds 6

One process serves the Marschner–Lobb 256³ demo at 512² (interaction frames at
half resolution, 256², JPEG; refined to 512² PNG when still).  The client sends
a camera change every 1/60 s while reading frames; it reports the frames per
second it received while moving and their sizes, the latency of each camera
message (send → first frame rendered from it or a later state), median and
95th percentile, and the time from the last move to the refined frame.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import os
import statistics
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "python"))

import numpy as np  # noqa: E402
import websockets  # noqa: E402

import diaphane  # noqa: E402
from diaphane.bench import ml_bands_tf  # noqa: E402
from diaphane.drivers import open_driver  # noqa: E402
from diaphane.transport import SelfComm  # noqa: E402
from diaphane.view import protocol  # noqa: E402
from diaphane.view.server import Server  # noqa: E402
from diaphane.view.state import domain_info, initial_state, viewer_tf  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--volume-size", type=int, default=256)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    vol = diaphane.datasets.marschner_lobb(args.volume_size)
    tf = ml_bands_tf()
    state = initial_state(vol, (args.size, args.size))
    state = dataclasses.replace(state, scene=state.scene.replace(
        transfer_function=viewer_tf("cool-warm", tf.opacities, tf.domain)))
    srv = Server(open_driver(SelfComm(), vol), state, domain_info(vol), port=0, token="bench")
    ready = threading.Event()
    threading.Thread(target=lambda: asyncio.run(srv.run(ready, announce=lambda m: None)), daemon=True).start()
    ready.wait()
    result = asyncio.run(client(srv, state, args.seconds))
    print(json.dumps(result, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


async def client(srv, state, seconds):
    url = f"ws://127.0.0.1:{srv.port}/ws?token=bench"
    async with websockets.connect(url, max_size=None) as ws:
        await ws.recv()  # info
        sent: dict[int, float] = {}
        latencies, frames, sizes = [], [], []
        seq = 0
        stop = asyncio.Event()

        async def mover():
            nonlocal seq
            cam = state.camera
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                cam = cam.orbit(1.0, 0.2)
                seq += 1
                sent[seq] = time.perf_counter()
                await ws.send(json.dumps({"type": "camera", "seq": seq, "position": list(cam.position),
                                          "focal_point": list(cam.focal_point), "view_up": list(cam.view_up),
                                          "fov": cam.fov, "interacting": True}))
                await asyncio.sleep(1 / 60)
            stop.set()

        task = asyncio.ensure_future(mover())
        answered = 0
        t_stop = None
        refine_s = None
        while True:
            m = await ws.recv()
            if isinstance(m, str):
                continue
            f = protocol.unpack_frame(m)
            now = time.perf_counter()
            if not stop.is_set():
                frames.append(now)
                sizes.append((f["full_w"], f["full_h"], f["codec"], f["level"]))
                # latency of every message answered by this frame (the latest wins)
                for s in range(answered + 1, f["seq"] + 1):
                    if s in sent:
                        latencies.append(now - sent.pop(s))
                answered = max(answered, f["seq"])
            else:
                if t_stop is None:
                    t_stop = now
                if f["level"] == 1:
                    refine_s = now - t_stop
                    break
        await task
        moving = [s for s in sizes if s[3] == 0]
        span = frames[-1] - frames[0] if len(frames) > 1 else float("nan")
        return {
            "frames_while_moving": len(frames), "fps_while_moving": (len(frames) - 1) / span,
            "moving_frame_sizes": sorted({f"{w}x{h} {c}" for w, h, c, _ in moving}),
            "latency_ms_median": statistics.median(latencies) * 1e3,
            "latency_ms_p95": float(np.percentile(latencies, 95)) * 1e3,
            "messages_answered": len(latencies), "messages_sent": seq,
            "refined_after_stop_ms": refine_s * 1e3 if refine_s is not None else None,
            "refined_size": f"{state.size[0]}x{state.size[1]}",
        }


if __name__ == "__main__":
    sys.exit(main())
