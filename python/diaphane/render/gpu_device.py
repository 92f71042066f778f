"""Which GPU adapter a process renders on: ``--gpu-device auto|N``.

A node with several GPUs runs one rank per GPU; with ``auto`` each rank takes
the adapter of its *local rank* (its position among the ranks on the same host),
modulo the number of adapters, so ranks spread over the node's GPUs without a
host file.  ``N`` names adapter N of :func:`adapters` (the order the binding
enumerates them in: discrete GPUs first).
"""

from __future__ import annotations

import functools
import os
import socket
from typing import Any

from ..errors import GpuUnavailable, SceneError

#: environment variables launchers set to a process's rank on its node
LOCAL_RANK_VARIABLES = ("MPI_LOCALRANKID", "OMPI_COMM_WORLD_LOCAL_RANK", "PMI_LOCAL_RANK", "SLURM_LOCALID",
                        "LOCAL_RANK")


@functools.lru_cache(maxsize=1)
def _adapters() -> tuple[str, ...]:
    from .. import _native
    return tuple(_native.gpu_adapters())


def adapters() -> list[str]:
    """The GPU adapters here, in ``--gpu-device`` order (empty without a driver;
    enumerated once per process: ~40 ms on lavapipe, too much for every frame)."""
    return list(_adapters())


def local_rank(comm: Any = None) -> int:
    """This rank's position among the ranks on its host: from the communicator
    (collective: every rank of ``comm`` must call it), else from the launcher's
    environment, else 0."""
    if comm is not None and getattr(comm, "size", 1) > 1:
        hosts = comm.allgather(socket.gethostname())
        return sum(1 for h in hosts[:comm.rank] if h == hosts[comm.rank])
    for name in LOCAL_RANK_VARIABLES:
        value = os.environ.get(name, "")
        if value.isdigit():
            return int(value)
    return 0


def resolve_gpu_device(spec: Any, comm: Any = None) -> int | None:
    """The adapter index for ``spec``: None (the first adapter), ``"auto"`` (by
    local rank, see :func:`local_rank`; collective when ``comm`` has several
    ranks) or a number; an index beyond the adapters there are is an error
    naming it."""
    if spec is None or (isinstance(spec, str) and spec.strip() == ""):
        return None
    if isinstance(spec, str) and spec.strip().lower() == "auto":
        rank = local_rank(comm)
        n = len(adapters())
        return rank % n if n else None
    try:
        index = int(spec)
    except (TypeError, ValueError):
        raise SceneError(f"--gpu-device must be auto or an adapter number, got {spec!r}") from None
    names = adapters()
    if not 0 <= index < len(names):
        listed = "; ".join(f"{i}: {n}" for i, n in enumerate(names)) or "none"
        raise GpuUnavailable(f"--gpu-device {index}: there are {len(names)} GPU adapters ({listed})")
    return index
