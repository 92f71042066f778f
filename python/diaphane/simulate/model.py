"""The cost model of a simulated frame: compute costs per sample and per pixel,
calibrated by measuring the real kernels on this machine (``diaphane bench
--calibrate``), and the network of the machine the calibration ran on.

Every cost is seconds on one core of the calibrating machine; a simulated host
of speed ``1 Gf`` per core runs ``seconds × 1e9`` flops of it, so a cluster
node is assumed to have cores as fast as this machine's (say otherwise with
``core_speed``).  What each constant stands for:

* ``render_sample``: ray casting, per interpolated and composited sample;
* ``blend_pixel`` / ``blend_large_pixel``: ``over`` of one premultiplied RGBA
  pixel into another (the Rust blend kernel), timed on 512² and on 1024²
  images: the kernel streams memory, and twice as fast while the images stay
  near the caches (:meth:`Costs.blend` goes from one to the other between the
  two sizes);
* ``clear_pixel``: a pixel of a new region of identities (transparent),
  including the first touch of its fresh memory by the blend that fills it;
* ``encode_pixel`` / ``decode_pixel``: the wire format's dense copy, per pixel;
* ``encode_sparse_pixel`` / ``decode_sparse_pixel``: the run-length path, per
  pixel of the rectangle scanned;
* ``place_pixel`` / ``place_sparse_pixel``: an image written into a region
  that is still transparent, per pixel (a rank's own partial into its first
  region, what it keeps of its image into the next round's, a gathered piece
  into the display rank's frame: :func:`~diaphane.composite.blend.copy_into`
  and :func:`~diaphane.transport.wire.place`, the dense message copied, the
  run-coded one scattered); there "over" is a copy, so nothing is blended;
* ``message``: the fixed software cost of one message on each side (Python,
  the wire header, the transport's request), measured with one-pixel pieces;
* ``bbox_pixel`` / ``bbox_covered_pixel``: finding the bounding box of the
  final image, per pixel scanned and per non-empty pixel found (the native
  scan reads an empty row's alphas once and stops at a full row's first and
  last non-empty pixel, so the second is next to nothing);
* ``frame``: the fixed software cost of one frame's compositing on each rank
  beyond the model's messages (the rectangles' allgather in Python, the set-up
  of ``execute`` and ``gather``), timed on tiny images under ``mpiexec``;
* ``round``: the fixed software cost of one compositing round on each rank
  (its requests, the ordered merge, the checks), timed likewise;
* ``oversubscribed_wait``: what a received message costs its receiver beyond
  that where more polling ranks than cores share a host (this machine's
  platform at N > 2): the operating system hands the cores round in time
  slices; timed as the tiny exchange at 4 ranks beyond 2, per message received
  on the display rank's path;
* ``net_latency`` / ``net_bandwidth``: a message between two ranks of this
  machine (MPI ping-pong), used by the platform of this machine.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, fields

from ..errors import SceneError

#: flops per second of one core of a simulated host
CORE_FLOPS = 1e9

CALIBRATION_ENV = "DIAPHANE_CALIBRATION"

#: the pixels of the two images the blend is timed on
BLEND_SIZES = (512 * 512, 1024 * 1024)


@dataclass(frozen=True)
class Costs:
    render_sample: float = 1.53e-8
    blend_pixel: float = 3.1e-9
    blend_large_pixel: float = 3.1e-9
    clear_pixel: float = 6.2e-10
    encode_pixel: float = 1.9e-9
    decode_pixel: float = 4.4e-12
    encode_sparse_pixel: float = 1.59e-8
    decode_sparse_pixel: float = 1.34e-8
    place_pixel: float = 7.9e-10
    place_sparse_pixel: float = 1.1e-8
    message: float = 5.8e-6
    frame: float = 3.0e-4
    round: float = 2.5e-6
    oversubscribed_wait: float = 1.6e-3
    bbox_pixel: float = 4.9e-10
    bbox_covered_pixel: float = 1e-12
    net_latency: float = 7.0e-6
    net_bandwidth: float = 2.06e9
    #: where the numbers come from (a machine, a date), for the reports
    source: str = ("the development machine's calibration (2 cores, x86_64, cpu clock, 2026-12-15; "
                   "the bounding box's native scan 2026-12-24; the sort-last driver's fixed cost per frame "
                   "and the gather's placing of pieces 2026-12-25); "
                   "run `diaphane bench --calibrate` for this one's")

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "source":
                continue
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and v > 0):
                raise SceneError(f"calibration {f.name} must be a positive number, got {v!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "calibration") -> "Costs":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known - {"diaphane_calibration", "measured"})
        if unknown:
            raise SceneError(f"{where}: unknown calibration field(s) {', '.join(unknown)}")
        return cls(**{k: (v if k == "source" else float(v)) for k, v in d.items() if k in known})

    def blend(self, npix: float) -> float:
        """Seconds to blend ``npix`` pixels: ``blend_pixel`` each up to 512²
        pixels, ``blend_large_pixel`` from 1024², linear in between."""
        lo, hi = BLEND_SIZES
        f = min(1.0, max(0.0, (npix - lo) / (hi - lo)))
        return npix * (self.blend_pixel + f * (self.blend_large_pixel - self.blend_pixel))

    def flops(self, seconds: float) -> float:
        """Flops of a simulated core for ``seconds`` of this machine."""
        return max(0.0, seconds) * CORE_FLOPS


def default_path() -> str:
    """Where ``bench --calibrate`` writes and ``simulate`` reads the calibration."""
    env = os.environ.get(CALIBRATION_ENV)
    if env:
        return env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "diaphane", "calibration.json")


def load(path: str | None = None) -> Costs:
    """The calibration at ``path`` (default :func:`default_path`); the package
    defaults when no file was written yet and none was asked for."""
    p = path or default_path()
    if not os.path.exists(p):
        if path is not None:
            raise SceneError(f"{path}: calibration file not found (write one with `diaphane bench --calibrate`)")
        return Costs()
    try:
        with open(p) as fh:
            d = json.load(fh)
    except (OSError, json.JSONDecodeError) as exc:
        raise SceneError(f"{p}: cannot read the calibration ({exc})") from None
    if not isinstance(d, dict):
        raise SceneError(f"{p}: a calibration is a JSON object")
    return Costs.from_dict(d, p)


def save(costs: Costs, path: str | None = None, measured: dict | None = None) -> str:
    p = path or default_path()
    os.makedirs(os.path.dirname(os.path.abspath(p)), exist_ok=True)
    d = {"diaphane_calibration": 1, **costs.to_dict()}
    if measured:
        d["measured"] = measured
    with open(p, "w") as fh:
        json.dump(d, fh, indent=2)
        fh.write("\n")
    return p
