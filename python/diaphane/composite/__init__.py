"""Sort-last compositing strategies: one module each, one signature, one registry.

Every strategy is ``plan(rects, order, size, **options) -> Plan`` (see
:mod:`.plan`): a pure function of the frame's screen rectangles, the visibility
order and the image size.  :func:`~.execute.execute` runs a plan on a rank and
:func:`~.execute.gather` collects the pieces on the display rank.  Tests
iterate :data:`STRATEGIES`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from . import binary_swap, direct_send, radix_k, serial, tree
from .execute import Scratch, execute, gather
from .plan import Plan


@dataclass(frozen=True)
class Strategy:
    name: str
    plan: Callable[..., Plan]
    description: str
    #: composites in visibility order (all of them do; the flag documents it)
    ordered: bool = True
    #: works for any number of ranks
    any_rank_count: bool = True
    #: some ranks idle during the exchange when N is not a power of two
    idles_when_not_power_of_two: bool = False
    #: leaves the whole image on one rank (no parallel pieces)
    single_piece: bool = False


STRATEGIES: dict[str, Strategy] = {s.name: s for s in (
    Strategy(serial.NAME, serial.plan, "gather every image to the display rank (reference)", single_piece=True),
    Strategy(direct_send.NAME, direct_send.plan, "each rank owns a strip; everyone sends it their part"),
    Strategy(binary_swap.NAME, binary_swap.plan, "log2 N rounds of half-region swaps, folding extra ranks",
             idles_when_not_power_of_two=True),
    Strategy(radix_k.NAME, radix_k.plan, "rounds of direct send in groups of k (k per rank count)"),
    Strategy(tree.NAME, tree.plan, "pairwise reduction to position 0", single_piece=True),
)}

NAMES = tuple(STRATEGIES) + ("auto",)


def choose(n: int, pixels: int) -> str:
    """The ``auto`` choice: nothing to exchange for one rank; direct send for two
    (one message each way); radix-k otherwise (no idle ranks at any N, few rounds),
    except for small images, where fewer, larger messages win: tree."""
    if n <= 1:
        return serial.NAME
    if n == 2:
        return direct_send.NAME
    if pixels <= 128 * 128:
        return tree.NAME
    return radix_k.NAME


def resolve(name: str, n: int, pixels: int) -> Strategy:
    from ..errors import SceneError
    key = name.strip().lower()
    if key == "auto":
        key = choose(n, pixels)
    if key not in STRATEGIES:
        raise SceneError(f"unknown compositing strategy {name!r}; choose one of {', '.join(NAMES)}")
    return STRATEGIES[key]


__all__ = ["NAMES", "STRATEGIES", "Scratch", "Strategy", "choose", "execute", "gather", "resolve"]
