"""Frames of every compositing strategy and driver mode simulated on a cluster
(SimGrid), to thousands of ranks: the real plans, the wire format's message
sizes, the drivers' frame structures as S4U actors, costs calibrated on this
machine.  See docs/simulation.md.

>>> from diaphane.simulate import model, platforms, run          # doctest: +SKIP
>>> rows = run.simulate(platforms.platform("infiniband"), [1024], [(2048, 2048)],
...                     run.strategies("all"), model.load())     # doctest: +SKIP

SimGrid is optional (``pip install 'diaphane[sim]'``); everything but running
an engine (geometry, schedules, counts) works without it.
"""

from .actors import SimulationUnavailable, load_simgrid, simgrid_reason

__all__ = ["SimulationUnavailable", "load_simgrid", "simgrid_reason"]
