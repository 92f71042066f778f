"""The communicators (public name kept; they live in :mod:`diaphane.transport`)."""

from ..transport import *  # noqa: F401,F403
from ..transport import __all__  # noqa: F401
from ..transport.mpi import MPIComm  # noqa: F401
