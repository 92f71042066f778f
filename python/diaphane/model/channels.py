"""Several channels on one grid, and label volumes (shared/DESIGN.md §6).

* :class:`MultiChannel`: several volumes on one grid (or one array with a
  channel axis, :meth:`MultiChannel.from_array`, as views), rendered with one
  transfer function per channel (:class:`ChannelTransfer`).  Per sample, the
  opacity is α = 1 − Π(1 − αc) and the colour the opacity-weighted mean of the
  channels' colours; compositing and parallel rendering are unchanged.
* :class:`Labels`: integer labels with a colour and an opacity per label (per
  voxel step), classified by the nearest voxel; label 0 is transparent unless
  given.  Alone, ``diaphane.render(labels, camera, None, ...)``; with a scalar
  volume, as one channel of a :class:`MultiChannel`.  With ``shading=True``
  the boundaries between labels are shaded.

The sampling is the Rust core's (``cpu/channels.rs``, ``cpu/labels.rs``);
these classes only hold the voxels and the colours.
"""

from __future__ import annotations

import warnings
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import DataError, SceneError
from .transfer import TransferFunction
from .volume import Volume

#: the colours given to labels when none are (a qualitative palette)
PALETTE = ((0.90, 0.10, 0.10), (0.10, 0.60, 0.90), (0.20, 0.75, 0.20), (0.95, 0.75, 0.10), (0.60, 0.30, 0.80),
           (0.95, 0.50, 0.10), (0.10, 0.80, 0.75), (0.90, 0.40, 0.70), (0.55, 0.55, 0.55), (0.60, 0.40, 0.20))

MAX_LABEL = 65535


def _label_array(array: Any, what: str) -> np.ndarray:
    a = np.asarray(array)
    if a.dtype.kind not in "ui" and a.dtype != bool:
        raise DataError(f"{what}: labels must be integers, got dtype {a.dtype}")
    if a.dtype in (np.uint8, np.uint16):
        return a
    lo, hi = (int(a.min()), int(a.max())) if a.size else (0, 0)
    if lo < 0 or hi > MAX_LABEL:
        raise DataError(f"{what}: labels must lie in 0..{MAX_LABEL}, got {lo}..{hi}")
    warnings.warn(f"{what}: converting {a.dtype} labels to uint16 (copies the array)", stacklevel=3)
    return a.astype(np.uint16)


def _color(label: Any, c: Any) -> tuple[int, tuple[float, float, float, float]]:
    try:
        key = int(label)
        vals = tuple(float(v) for v in c)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"label colours must map integers to (r, g, b, a), got {label!r}: {c!r}") from exc
    if len(vals) == 3:
        vals = vals + (1.0,)
    if len(vals) != 4 or not all(0.0 <= v <= 1.0 for v in vals):
        raise SceneError(f"label {key}: colour must be (r, g, b[, a]) in [0, 1], got {c!r}")
    if not 0 <= key <= MAX_LABEL:
        raise SceneError(f"label {key} is outside 0..{MAX_LABEL}")
    return key, vals  # type: ignore[return-value]


class Labels(Volume):
    """A label volume: an integer per voxel, each label with its colour.

    Parameters
    ----------
    array : integer array indexed ``[z, y, x]`` (uint8 and uint16 used as they are)
    colors : {label: (r, g, b, a)}, optional
        Colour and opacity per voxel step of each label; label 0 is transparent
        unless given.  Default: a palette over the labels present, opacity 0.5.
    spacing, origin, direction : as for :class:`~diaphane.Volume`

    Examples
    --------
    >>> import numpy as np, diaphane
    >>> seg = np.zeros((8, 8, 8), np.uint8); seg[2:6, 2:6, 2:6] = 1
    >>> labels = diaphane.Labels(seg, colors={1: (1, 0, 0, 0.8)})
    >>> img = diaphane.render(labels, None, None, 32, 32)
    """

    def __init__(self, array: Any, colors: Mapping[int, Sequence[float]] | None = None,
                 spacing: Sequence[float] = (1.0, 1.0, 1.0), origin: Sequence[float] = (0.0, 0.0, 0.0),
                 direction: Any = None, *, name: str | None = None, source: Any = None) -> None:
        arr = _label_array(array, name or "labels")
        super().__init__(arr, spacing, origin, direction, name=name, source=source)
        if colors is None:
            present = [int(v) for v in np.unique(arr) if v != 0]
            colors = {v: PALETTE[i % len(PALETTE)] + (0.5,) for i, v in enumerate(present)}
        self.colors: dict[int, tuple[float, float, float, float]] = dict(_color(k, c) for k, c in colors.items())

    def native_colors(self) -> list[tuple]:
        return [(k, *c) for k, c in sorted(self.colors.items())]

    @property
    def label_colors(self) -> list[tuple]:
        """``[(label, r, g, b, a), ...]`` as the renderer takes them."""
        return self.native_colors()

    def __repr__(self) -> str:
        return f"<Labels dims={self.dims} dtype={self.dtype} {len(self.colors)} coloured labels>"


class MultiChannel(Volume):
    """Several volumes (scalar or :class:`Labels`) on one grid, rendered together.

    The grid (dims, spacing, origin, direction) is the first channel's; every
    channel must have the same dims.  Scalar channels take one transfer
    function each (:class:`ChannelTransfer`); label channels their colours.
    """

    def __init__(self, channels: Sequence[Any], *, name: str | None = None) -> None:
        vols = [c if isinstance(c, Volume) else Volume(c) for c in channels]
        if not vols:
            raise DataError(f"{name or 'channels'}: need at least one channel")
        first = vols[0]
        for i, v in enumerate(vols):
            if isinstance(v, MultiChannel):
                raise DataError(f"{name or 'channels'}: channel {i} is itself a MultiChannel")
            if v.dims != first.dims:
                raise DataError(f"{name or 'channels'}: channel {i} has dims {v.dims}, channel 0 {first.dims}")
        super().__init__(first.array, first.spacing, first.origin, first.direction, name=name or first.name,
                         source=first.source)
        self.channels: list[Volume] = vols

    @classmethod
    def from_array(cls, array: Any, channel_axis: int = 0, spacing: Sequence[float] = (1.0, 1.0, 1.0),
                   origin: Sequence[float] = (0.0, 0.0, 0.0), direction: Any = None, *,
                   name: str | None = None) -> "MultiChannel":
        """The channels of a 4D array (views along ``channel_axis``, never copies)."""
        a = np.asarray(array)
        if a.ndim != 4:
            raise DataError(f"{name or 'channels'}: expected a 4D array with a channel axis, got shape {a.shape}")
        a = np.moveaxis(a, channel_axis, 0)
        return cls([Volume(a[c], spacing, origin, direction, name=f"channel {c}") for c in range(a.shape[0])],
                   name=name)

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    def __repr__(self) -> str:
        return f"<MultiChannel {self.n_channels} channels dims={self.dims}>"


class ChannelTransfer:
    """One transfer function per channel (None for label channels, which use
    their colours, or for a scalar channel left to its data-aware default)."""

    def __init__(self, tfs: Sequence[TransferFunction | None]) -> None:
        self.tfs = list(tfs)
        for i, tf in enumerate(self.tfs):
            if tf is not None and not isinstance(tf, TransferFunction):
                raise SceneError(f"channel {i}: transfer function must be a diaphane.TransferFunction or None, "
                                 f"got {type(tf).__name__}")
        if not self.tfs:
            raise SceneError("a ChannelTransfer needs one transfer function per channel")

    @classmethod
    def default_for(cls, volume: MultiChannel) -> "ChannelTransfer":
        return cls([None if isinstance(c, Labels) else TransferFunction.default_for(c) for c in volume.channels])

    def filled(self, volume: Any) -> "ChannelTransfer":
        """Defaults for the scalar channels left None."""
        chans = getattr(volume, "channels", None) or []
        if len(chans) != len(self.tfs):
            raise SceneError(f"{len(self.tfs)} transfer functions for {len(chans)} channels")
        out = [tf if tf is not None or isinstance(c, Labels) else TransferFunction.default_for(c)
               for tf, c in zip(self.tfs, chans)]
        return self if out == self.tfs else ChannelTransfer(out)

    def to_dict(self) -> dict:
        return {"channels": [None if tf is None else tf.to_dict() for tf in self.tfs]}

    @classmethod
    def from_dict(cls, d: Any) -> "ChannelTransfer":
        if not isinstance(d, dict) or set(d) != {"channels"} or not isinstance(d["channels"], list):
            raise SceneError("channel transfer functions must be {\"channels\": [transfer function or null, ...]}")
        return cls([None if t is None else TransferFunction.from_dict(t) for t in d["channels"]])

    def native(self):
        raise SceneError("several channels render with the composite method only (no projection colour map)")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ChannelTransfer) and self.tfs == other.tfs

    def __repr__(self) -> str:
        return f"<ChannelTransfer {len(self.tfs)} channels>"


def channel_args(target: Any, tf: Any) -> list | None:
    """The binding's ``channels=`` for a target (a volume or a brick of one):
    None for a plain scalar volume."""
    members = getattr(target, "channels", None)
    colors = getattr(target, "label_colors", None)
    if members is None and colors is None:
        return None
    if members is None:
        return [("labels", target.native(), colors)]
    if not isinstance(tf, ChannelTransfer) or len(tf.tfs) != len(members):
        raise SceneError(f"{len(members)} channels need a ChannelTransfer with one transfer function per channel, "
                         f"got {tf!r}")
    out = []
    for i, (m, t) in enumerate(zip(members, tf.tfs)):
        lc = getattr(m, "label_colors", None)
        if lc is not None:
            out.append(("labels", m.native(), lc))
        elif t is None:
            raise SceneError(f"channel {i} is scalar and has no transfer function")
        else:
            out.append(("scalar", m.native(), t.native()))
    return out
