"""The fixed costs of a composited frame, timed in the real code under
``mpiexec -n 2`` on an 8×8 image, where the pixel costs vanish
(``diaphane bench --calibrate``; see :mod:`.model` for what each constant is).

Each quantity is the slowest of the two ranks per repetition (a barrier
before each), then the median over repetitions (or the mean, which keeps the
preemptions of a loaded machine):

* ``allgather``: the rectangles' allgather (a pickled tuple per rank);
* ``idle0``: :func:`~diaphane.composite.execute` then
  :func:`~diaphane.composite.gather` of a plan with no rounds (the per-frame
  work of both, without a message);
* ``idle8``: the same with 8 rounds in which nobody sends (``round`` is the
  slope);
* ``exchange``: the real direct-send plan of two ranks (one message each way)
  and its gather (one message to the root): four message ends and two
  latencies on the slowest path beyond ``idle0`` and one round.

* ``exchange_big``: the same exchange on a dense 256×256 image, against the
  simulated time for it (:func:`effective_bandwidth`).
* ``driver``: composite + gather of the real sort-last driver's frames of an
  8×8 image (direct send), each after its render: what a frame pays beyond
  the tight loop of ``exchange`` (the driver's own steps, the visibility
  order, the plan, and code and data gone cold while the rank rendered:
  0.3-0.4 ms a frame here against 0.1 ms in the loop).

The model's constants follow: ``round = (idle8 − idle0) / 8``,
``message = (exchange − idle0 − round − 2 latency) / 4``, and ``frame`` is
``idle0`` plus what the allgather costs beyond the model's own Bruck exchange
(one latency and one message end) plus ``driver − exchange``; and the bandwidth of this machine's
platform is the one at which the simulated dense exchange takes as long as the
real one.
"""

from __future__ import annotations

import json
import statistics
import sys
import time

#: the least a fixed cost can be (the model's constants are positive)
FLOOR = 1e-7
SIZE = (8, 8)
#: the image of the bandwidth check (dense: every pixel is sent, blended and found)
BIG = (256, 256)
#: the constants that scale with pixels
STATS = {"median": statistics.median, "mean": statistics.fmean}


def _idle_plan(rounds: int, n: int = 2):
    from ..composite.plan import Plan, Round
    full = (0, 0) + SIZE
    rnds = [Round(keep={r: full for r in range(n)}, span={r: (r, r + 1) for r in range(n)}) for _ in range(rounds)]
    return Plan("idle", SIZE, list(range(n)), [full] * n, rnds, {0: full}, full)


def exchange_plan(size: tuple[int, int], n: int = 2):
    """Direct send among ``n`` ranks that all cover the whole image."""
    from ..composite import STRATEGIES
    return STRATEGIES["direct-send"].plan([(0, 0) + tuple(size)] * n, list(range(n)), tuple(size), root=0)


def measure(comm, reps: int = 200, stat: str = "median") -> dict:
    """The four timings (seconds), on every rank of ``comm`` (two ranks):
    ``stat`` (median or mean) over repetitions of the slowest rank's time."""
    if stat not in STATS:
        raise ValueError(f"stat must be one of {', '.join(STATS)}, got {stat!r}")
    from ..composite import execute, gather
    from ..transport.wire import Scratch
    from .calibrate import _partial
    part = _partial(SIZE[0], SIZE[1], 1.0, comm.rank)
    big = _partial(BIG[0], BIG[1], 1.0, comm.rank)
    full = (0, 0) + SIZE
    scratch = Scratch()

    def frame(plan, mine=part):
        def go():
            gather(comm, plan, execute(comm, plan, mine, scratch), "composite", 0, scratch)
        return go

    jobs = {"allgather": lambda: comm.allgather(full), "idle0": frame(_idle_plan(0, comm.size)),
            "idle8": frame(_idle_plan(8, comm.size)), "exchange": frame(exchange_plan(SIZE, comm.size)),
            "exchange_big": frame(exchange_plan(BIG, comm.size), big)}
    mine: dict[str, list[float]] = {}
    for _ in range(max(1, reps // 50)):  # interleaved, so a burst of load hits every quantity alike
        for key, fn in jobs.items():
            fn()
            ts = mine.setdefault(key, [])
            for _ in range(50):
                comm.barrier()
                t0 = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - t0)
    mine["driver"] = _driver_frames(comm, max(10, reps // 4))
    every = comm.allgather(mine)
    return {k: STATS[stat]([max(r[k][i] for r in every) for i in range(len(mine[k]))]) for k in mine}


def _driver_frames(comm, reps: int) -> list[float]:
    """This rank's composite + gather seconds in ``reps`` frames of the real
    sort-last driver (8×8, direct send, a 16³ volume, rendered before each)."""
    from .. import datasets
    from ..bench import ml_bands_tf, ml_camera
    from ..drivers.sortlast import SortLastRenderer
    r = SortLastRenderer(comm, datasets.marschner_lobb(16))
    cam, tf = ml_camera(), ml_bands_tf()
    out = []
    for i in range(reps + 1):
        r.render(cam, tf, SIZE[0], SIZE[1], strategy="direct-send", sync=True)
        rec = r.records[-1]
        if i:  # after a warm-up frame
            out.append(rec.get("composite", 0.0) + rec.get("gather", 0.0))
    return out


def constants(timings: dict, latency: float, message_model: float) -> dict:
    """``frame``, ``round`` and ``message`` (seconds) from :func:`measure`'s
    timings, the measured MPI ``latency`` and the model's allgather message
    end ``message_model`` (a first guess of ``message``)."""
    rnd = max(FLOOR, (timings["idle8"] - timings["idle0"]) / 8)
    msg = max(FLOOR, (timings["exchange"] - timings["idle0"] - rnd - 2 * latency) / 4)
    frame = max(FLOOR, timings["idle0"] + max(0.0, timings["allgather"] - latency - message_model)
                + max(0.0, timings.get("driver", 0.0) - timings["exchange"]))
    return {"frame": frame, "round": rnd, "message": msg}


def oversubscribed_wait(two: dict, four: dict) -> float:
    """Seconds per message received where 4 ranks share fewer cores: the tiny
    exchange at 4 ranks beyond 2 (where each rank has a core), over the 6
    messages the display rank receives at 4 (3 in the exchange, 3 in the
    gather)."""
    return max(FLOOR, (four["exchange"] - two["exchange"]) / 6)


def effective_bandwidth(timings: dict, costs, cores: int) -> float | None:
    """The loopback bandwidth at which this machine's simulated platform gives
    the real code's extra time for the dense 256² exchange (``exchange_big``
    beyond ``exchange``), the kernels' costs held fixed; None without SimGrid
    or when the real code is no slower than the kernels alone.

    MPICH moves a large message between ranks of one machine by copies that
    progress only inside MPI calls, on the ranks' own cores, so the exchange
    runs well below the ping-pong's bandwidth; the simulated time is linear in
    the time per byte, so two simulations give the rate."""
    import dataclasses
    from .actors import simgrid_reason
    from .run import in_process
    if simgrid_reason() is not None:
        return None
    ref = costs.net_bandwidth
    free = in_process(_exchange_extra, dataclasses.replace(costs, net_bandwidth=1e15), cores)
    paid = in_process(_exchange_extra, costs, cores) - free
    real = timings["exchange_big"] - timings["exchange"]
    if paid <= 0 or real <= free:
        return None
    return ref * paid / (real - free)


def _exchange_extra(costs, cores: int) -> float:
    """Simulated composite + gather seconds of the dense exchange at ``BIG``
    beyond ``SIZE``, on this machine's platform (polling waits, as compared)."""
    import tempfile
    from .actors import Simulation, SortLastPhase
    from .geometry import Opaque
    from .platforms import local
    from .schedule import build
    with tempfile.TemporaryDirectory() as tmp:
        plat = local(costs, cores, tmp)
        phases = [SortLastPhase(build(exchange_plan(size), Opaque(), costs), [0.0, 0.0], f"{size}")
                  for size in (SIZE, BIG)]
        res = Simulation(plat.path, list(plat.hosts), costs, plat.cores, polling=True).run(phases)
    small, big = (r.stages.get("composite", 0.0) + r.stages.get("gather", 0.0) for r in res)
    return big - small


def main() -> int:
    from ..transport import world
    comm = world()
    reps = int(sys.argv[1]) if len(sys.argv) > 1 else 200
    got = measure(comm, reps, sys.argv[2] if len(sys.argv) > 2 else "median")
    if comm.rank == 0:
        print(json.dumps(got))
    return 0


if __name__ == "__main__":
    sys.exit(main())
