"""The frame structures of the drivers as SimGrid S4U actors.

One simulation (one SimGrid engine, in a process of its own: an engine is a
singleton) runs a list of *phases* on the first ranks of a platform's hosts;
every actor takes part in every phase (idle where the phase has fewer ranks)
and a barrier separates phases, so each phase starts on a quiet network.

* ``sort-last`` (:class:`diaphane.drivers.SortLastDriver`): render the brick
  (the node's cores in parallel), wait for every rank (the benchmarks' ``sync``,
  so composite times are the compositing's own), allgather the rectangles, build the plan,
  carry out its rounds — receives posted first, each send encoded then sent,
  the kept region prepared, each piece decoded and blended as it arrives —
  and gather the pieces on the display rank (the driver's bookkeeping
  collectives, agreeing on the scene and collecting telemetry, are left out);
* ``sort-first`` (:class:`~diaphane.drivers.SortFirstDriver`): the console
  sends every worker its strip, workers render and encode it, the console
  decodes and assembles;
* ``groups`` (:class:`~diaphane.drivers.GroupsDriver`): L groups render L
  frames at once, sort-last inside each, and send them to the display rank.

Collectives are Bruck allgathers of the payload sizes the drivers send.
"""

from __future__ import annotations

import ctypes
import glob
import importlib.util
import os
from dataclasses import dataclass, field
from typing import Any

from ..errors import DiaphaneError
from .model import Costs
from .schedule import Message, Schedule, place_cost, recv_cost, send_cost


class SimulationUnavailable(DiaphaneError, ImportError):
    """SimGrid's Python module is missing or cannot load."""


def simgrid_reason() -> str | None:
    """Why SimGrid cannot be used here (None: it can)."""
    spec = importlib.util.find_spec("simgrid")
    if spec is None:
        return "the simgrid package is not installed (pip install 'diaphane[sim]')"
    return None


def load_simgrid():
    """Import SimGrid, loading its shared library first (the built module does not
    find ``libsimgrid.so`` beside it by itself)."""
    reason = simgrid_reason()
    if reason is not None:
        raise SimulationUnavailable(reason)
    spec = importlib.util.find_spec("simgrid")
    where = [os.path.dirname(spec.origin)] + list(spec.submodule_search_locations or [])
    for d in where + [os.path.dirname(d) for d in where]:
        libs = sorted(glob.glob(os.path.join(d, "libsimgrid.so*")))
        if libs:
            ctypes.CDLL(libs[0], mode=ctypes.RTLD_GLOBAL)
            break
    from .._optional import require
    try:
        simgrid = require("simgrid")
    except ImportError as exc:
        raise SimulationUnavailable(f"simgrid does not load: {exc}") from None
    return simgrid


#: pickled sizes of a rank's rectangle (allgathered each frame) and of a sort-first task
RECT_BYTES = 40
TASK_BYTES = 320


@dataclass
class SortLastPhase:
    schedule: Schedule
    #: per rank: seconds of rendering on one core (divided over the node's cores)
    render: list[float]
    name: str = ""
    #: set when the simulation starts: the barrier after rendering (composite times
    #: then measure compositing alone, as ``sync=True`` does in the benchmarks)
    sync: Any = None
    #: per rank: its own constants where its core is not as fast as the others
    #: (the schedule priced with the same, :func:`~.run.sort_last_phase`); None: the simulation's
    rank_costs: list[Costs] | None = None


@dataclass
class SortFirstPhase:
    #: per worker: (render seconds on one core, strip pixels, covered pixels)
    strips: list[tuple[float, int, int]]
    size: tuple[int, int]
    name: str = ""


@dataclass
class GroupsPhase:
    groups: list[SortLastPhase]
    image_bytes: int
    name: str = ""


@dataclass
class Result:
    """Simulated seconds of one phase, per stage (the slowest rank's)."""

    name: str
    stages: dict[str, float] = field(default_factory=dict)
    counts: list[dict] = field(default_factory=list)


def _stage(res: Result, key: str, seconds: float) -> None:
    res.stages[key] = max(res.stages.get(key, 0.0), seconds)


class Simulation:
    """Run ``phases`` on the platform file ``platform`` with ``hosts`` actors.

    ``polling``: a rank waiting for a message keeps a core busy, as MPICH's
    blocking waits poll; it matters only where ranks share a host's cores (this
    machine's platform), where the pollers slow the ranks that compute."""

    def __init__(self, platform: str, hosts: list[str], costs: Costs, cores: int, polling: bool = False) -> None:
        self.platform, self.hosts, self.costs, self.cores = platform, hosts, costs, max(1, int(cores))
        self.polling = bool(polling)

    def run(self, phases: list[Any]) -> list[Result]:
        sg = load_simgrid()
        e = sg.Engine(["diaphane-simulate", "--log=root.thres:critical"])
        e.load_platform(self.platform)
        n = max(_phase_ranks(p) for p in phases)
        if n > len(self.hosts):
            raise DiaphaneError(f"{self.platform}: {n} ranks need {n} hosts, the platform has {len(self.hosts)}")
        barrier = sg.Barrier(n)
        for p in phases:  # the barrier between rendering and compositing (the benchmarks' sync)
            for sub in (p.groups if isinstance(p, GroupsPhase) else [p] if isinstance(p, SortLastPhase) else []):
                sub.sync = sg.Barrier(sub.schedule.n)
        results = [Result(getattr(p, "name", "")) for p in phases]
        for r in range(n):
            sg.Host.by_name(self.hosts[r]).add_actor(f"rank-{r}", _Rank(self, sg, r, phases, results, barrier))
        e.run()
        return results


def _phase_ranks(p: Any) -> int:
    if isinstance(p, SortLastPhase):
        return p.schedule.n
    if isinstance(p, SortFirstPhase):
        return len(p.strips) + 1
    return sum(g.schedule.n for g in p.groups)


class _Rank:
    """One rank's actor: every phase in turn."""

    def __init__(self, sim: Simulation, sg, me: int, phases, results, barrier) -> None:
        self.sim, self.sg, self.me, self.phases, self.results, self.barrier = sim, sg, me, phases, results, barrier
        self.c = sim.costs
        self.counts = {"bytes_sent": 0, "bytes_recv": 0, "messages_sent": 0, "messages_recv": 0}

    # -- primitives ------------------------------------------------------------------
    def clock(self) -> float:
        return self.sg.Engine.clock

    def compute(self, seconds: float) -> None:
        if seconds > 0:
            self.sg.this_actor.execute(self.c.flops(seconds))

    def parallel(self, seconds: float) -> None:
        """``seconds`` of one core's work spread over the node's cores."""
        if seconds <= 0:
            return
        k = self.sim.cores
        acts = self.sg.ActivitySet([self.sg.this_actor.exec_async(self.c.flops(seconds / k)) for _ in range(k)])
        acts.wait_all()

    def wait_any(self, acts):
        """The first of the activity set ``acts`` to complete (polling: on a busy core)."""
        if not self.sim.polling:
            return acts.wait_any()
        spin = self.sg.this_actor.exec_async(1e18)
        acts.push(spin)
        done = acts.wait_any()
        acts.erase(spin)
        spin.cancel()
        return done

    def descheduled(self, ranks: int) -> None:
        """Where more polling ranks than cores share the host, a message's
        receiver waits for the operating system to give it a core back (time
        slices, not the simulator's fluid sharing): ``oversubscribed_wait``."""
        if self.sim.polling and ranks > self.sim.cores:
            self.sg.this_actor.sleep_for(self.c.oversubscribed_wait)

    def wait_all(self, acts) -> None:
        while not acts.empty():
            self.wait_any(acts)

    def wait(self, act) -> None:
        if self.sim.polling:
            self.wait_all(self.sg.ActivitySet([act]))
        else:
            act.wait()

    def box(self, tag: str, rank: int):
        return self.sg.Mailbox.by_name(f"{tag}>{rank}")

    def put(self, tag: str, dst: int, payload: Any, nbytes: int):
        self.counts["bytes_sent"] += nbytes
        self.counts["messages_sent"] += 1
        return self.box(tag, dst).put_async(payload, max(1, int(nbytes)))

    def got(self, nbytes: int) -> None:
        self.counts["bytes_recv"] += nbytes
        self.counts["messages_recv"] += 1

    def allgather(self, tag: str, members: list[int], nbytes: int, c: Costs | None = None) -> None:
        """Bruck's allgather of ``nbytes`` per member among ``members`` (this rank included)."""
        n = len(members)
        if n < 2:
            return
        p = members.index(self.me)
        k = 1
        while k < n:  # round k: send what this rank has to p - k, receive from p + k
            cnt = min(k, n - k)
            got = self.box(f"{tag}/{k}", self.me).get_async()
            sent = self.box(f"{tag}/{k}", members[(p - k) % n]).put_async(cnt, max(1, cnt * nbytes))
            self.wait(got)
            self.wait(sent)
            k *= 2
        c = c or self.c
        self.compute(c.message + n * nbytes * c.encode_pixel / 16)

    # -- phases --------------------------------------------------------------------------
    def __call__(self) -> None:
        for i, phase in enumerate(self.phases):
            self.barrier.wait()
            if isinstance(phase, SortLastPhase):
                if self.me < phase.schedule.n:
                    self.sort_last(f"p{i}", phase, self.results[i], list(range(phase.schedule.n)))
            elif isinstance(phase, SortFirstPhase):
                if self.me <= len(phase.strips):
                    self.sort_first(f"p{i}", phase, self.results[i])
            else:
                self.groups(f"p{i}", phase, self.results[i])
        self.barrier.wait()

    def sort_last(self, tag: str, ph: SortLastPhase, res: Result, ranks: list[int], deliver: int | None = None):
        """This rank's frame; ``ranks`` maps schedule ranks to actors."""
        sch = ph.schedule
        me = ranks.index(self.me)
        c = ph.rank_costs[me] if ph.rank_costs is not None else self.c
        before = dict(self.counts)
        t1 = self.clock()
        self.parallel(ph.render[me])
        t2r = self.clock()
        ph.sync.wait()
        t2 = self.clock()
        self.allgather(f"{tag}/rects", ranks, RECT_BYTES, c)
        self.compute(sch.plan_seconds + c.frame)
        for ri, st in enumerate(sch.steps[me]):
            rtag = f"{tag}/r{ri}"
            gets = [self.box(rtag, self.me).get_async() for _ in st.recvs]
            self.compute(st.before)
            puts = []
            for m in st.sends:
                self.compute(send_cost(m, c))
                puts.append(self.put(rtag, ranks[m.dst], m, m.nbytes))
            self.compute(st.prepare)
            pending = self.sg.ActivitySet(gets)
            turn = {m.src: i for i, m in enumerate(st.recvs)}
            arrived, nxt = set(), 0
            while not pending.empty():
                done = self.wait_any(pending)
                m: Message = done.get_payload()
                self.got(m.nbytes)
                self.descheduled(sch.n)
                arrived.add(turn[m.src])
                while nxt in arrived:  # blended in the merge's fixed sequence
                    self.compute(recv_cost(st.recvs[nxt], c))
                    nxt += 1
            self.wait_all(self.sg.ActivitySet(puts))
        self.compute(sch.final_cost[me])
        comp = dict(self.counts)
        t3 = self.clock()
        gtag = f"{tag}/gather"
        if me == sch.root:
            self.compute(sch.gather_root_cost)
            gets = self.sg.ActivitySet([self.box(gtag, self.me).get_async() for _ in sch.gather])
            while not gets.empty():
                m = self.wait_any(gets).get_payload()
                self.got(m.nbytes)
                self.descheduled(sch.n)
                self.compute(place_cost(m, c))
        else:
            mine = next((m for m in sch.gather if m.src == me), None)
            if mine is not None:
                self.compute(send_cost(mine, c))
                self.wait(self.put(gtag, ranks[sch.root], mine, mine.nbytes))
        t4 = self.clock()
        if deliver is not None and me == sch.root and self.me != deliver:
            self.put(f"{tag}/deliver", deliver, "frame", ph_image_bytes(sch)).wait()
        t5 = self.clock()
        _stage(res, "render", t2r - t1)
        _stage(res, "composite", t3 - t2)
        _stage(res, "gather", t4 - t3)
        _stage(res, "frame", t5 - t1)
        rec = {k: comp[k] - before[k] for k in comp}
        rec["rank"] = me
        rec["gather_recv_bytes"] = self.counts["bytes_recv"] - comp["bytes_recv"] if me == sch.root else 0
        res.counts.append(rec)
        self.frame_end(f"{tag}/end", ranks)

    def frame_end(self, tag: str, ranks: list[int]) -> None:
        """Polling: a rank done with its part of the frame waits for the others
        on a busy core, as the real ranks do in the collective that ends each
        frame (the benchmark's records, the next frame's allgather), so the
        ranks still compositing share the cores with it.  Tiny messages to and
        from the first rank, not counted as traffic."""
        if not self.sim.polling or len(ranks) < 2:
            return
        head = ranks[0]
        if self.me == head:
            self.wait_all(self.sg.ActivitySet([self.box(tag, head).get_async() for _ in ranks[1:]]))
            self.wait_all(self.sg.ActivitySet([self.box(f"{tag}/go", r).put_async(0, 1) for r in ranks[1:]]))
        else:
            self.wait(self.box(tag, head).put_async(0, 1))
            self.wait(self.box(f"{tag}/go", self.me).get_async())

    def sort_first(self, tag: str, ph: SortFirstPhase, res: Result) -> None:
        t0 = self.clock()
        if self.me == 0:
            puts = [self.put(f"{tag}/task", w + 1, w, TASK_BYTES) for w in range(len(ph.strips))]
            gets = self.sg.ActivitySet([self.box(f"{tag}/result", 0).get_async() for _ in ph.strips])
            self.compute(self.c.blend(ph.size[0] * ph.size[1]))
            while not gets.empty():
                m = gets.wait_any().get_payload()
                self.got(m.nbytes)
                self.compute(place_cost(m, self.c))
            self.sg.ActivitySet(puts).wait_all()
            _stage(res, "frame", self.clock() - t0)
            return
        w = self.box(f"{tag}/task", self.me).get()
        self.got(TASK_BYTES)
        secs, npix, covered = ph.strips[w]
        t1 = self.clock()
        self.parallel(secs)
        _stage(res, "render", self.clock() - t1)
        from ..transport.wire import RLE_BELOW, message_bytes
        m = Message(self.me, 0, message_bytes(npix, covered, 2 * max(1, npix // max(1, ph.size[0])) + 1),
                    npix, covered < RLE_BELOW * npix)
        self.compute(send_cost(m, self.c))
        self.put(f"{tag}/result", 0, m, m.nbytes).wait()

    def groups(self, tag: str, ph: GroupsPhase, res: Result) -> None:
        first = 0
        for g, sub in enumerate(ph.groups):
            ranks = list(range(first, first + sub.schedule.n))
            first += sub.schedule.n
            if self.me in ranks:
                t0 = self.clock()
                own = Result(f"group {g}")
                self.sort_last(f"{tag}/g{g}", sub, own, ranks, deliver=0)
                for k, v in own.stages.items():
                    _stage(res, k, v)
                _stage(res, "group_frame", self.clock() - t0)
        if self.me == 0:
            for g, sub in enumerate(ph.groups):
                if g > 0:
                    self.box(f"{tag}/g{g}/deliver", 0).get()
                    self.got(ph.image_bytes)


def ph_image_bytes(sch: Schedule) -> int:
    """Bytes of a finished frame sent to the display rank (8-bit RGB)."""
    return 3 * sch.size[0] * sch.size[1]
