"""The image codecs: one table, like the compositing strategies.

A frame's piece leaves the rank that owns it as 8-bit RGB rows encoded by one
of :data:`CODECS`; the frame header (:mod:`diaphane.view.protocol`) carries the
codec's ``id``.  The codecs come from maintained libraries: JPEG from
simplejpeg (libjpeg-turbo), PNG from the ``png`` crate through the binding,
LZ4 from ``lz4``, Zstandard from ``zstandard``; the two-phase codecs
(``jpeg+lz4``, ``jpeg+zstd``) run a lossless byte compressor over the JPEG
stream, as the classic display-daemon study did with JPEG+LZO and JPEG+BZIP.

A browser draws only ``jpeg``, ``png`` and ``raw``: :func:`for_browser` turns
any other piece into one of those (a second phase is undone, an lz4 or zstd
piece becomes raw RGB), once per frame, where the frame reaches the viewers.

>>> from diaphane.transport.codecs import encode, decode
>>> data = encode("zstd", rgb, level=3)                      # doctest: +SKIP
>>> assert (decode("zstd", data, width, height) == rgb).all() # doctest: +SKIP
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .._optional import require
from ..errors import SceneError

#: the default JPEG quality and byte-compressor levels
DEFAULT_QUALITY = 85
DEFAULT_LEVEL = {"lz4": 0, "zstd": 1}


@dataclass(frozen=True)
class ByteCodec:
    """A lossless byte compressor (the second phase, and the compositing wire's)."""

    name: str
    compress: Callable[[object, int], bytes]
    decompress: Callable[[object, int], bytes]
    levels: tuple[int, int]


_local = threading.local()


def _zstd_compress(data, level: int) -> bytes:
    cache = _local.__dict__.setdefault("zstd_c", {})
    c = cache.get(level)
    if c is None:  # a compressor per thread and level: zstandard's are not shared between threads
        c = cache[level] = require("zstandard", "zstd compression").ZstdCompressor(level=level)
    return c.compress(data)


def _zstd_decompress(data, size: int) -> bytes:
    d = _local.__dict__.get("zstd_d")
    if d is None:
        d = _local.zstd_d = require("zstandard", "zstd compression").ZstdDecompressor()
    return d.decompress(data, max_output_size=size)


def _lz4_compress(data, level: int) -> bytes:
    block = require("lz4.block", "lz4 compression")
    if level > 0:
        return block.compress(data, mode="high_compression", compression=level)
    return block.compress(data, mode="fast", acceleration=1)


def _lz4_decompress(data, size: int) -> bytes:
    return require("lz4.block", "lz4 compression").decompress(data)


BYTE_CODECS: dict[str, ByteCodec] = {b.name: b for b in (
    # lz4: 0 is the fast mode; 1..12 the high-compression mode at that level
    ByteCodec("lz4", _lz4_compress, _lz4_decompress, (0, 12)),
    ByteCodec("zstd", _zstd_compress, _zstd_decompress, (-7, 22)),
)}


@dataclass(frozen=True)
class Codec:
    """One image codec of the table.

    Attributes
    ----------
    name : what options and the viewer's settings call it
    id : its number in the frame header (0, 1, 2 are the ones a browser draws)
    lossless : whether decoding gives the 8-bit RGB rows back bit for bit
    image : the first phase: ``raw``, ``png`` or ``jpeg``
    bytes : the second phase (a :data:`BYTE_CODECS` name), or None
    """

    name: str
    id: int
    lossless: bool
    image: str
    bytes: str | None
    description: str

    @property
    def browser(self) -> bool:
        """Whether a browser draws it as it is."""
        return self.bytes is None

    @property
    def uses_quality(self) -> bool:
        return self.image == "jpeg"

    @property
    def uses_level(self) -> bool:
        return self.bytes is not None


CODECS: dict[str, Codec] = {c.name: c for c in (
    Codec("jpeg", 0, False, "jpeg", None, "JPEG (simplejpeg, 4:2:0), quality 10..100"),
    Codec("png", 1, True, "png", None, "PNG (fast deflate)"),
    Codec("raw", 2, True, "raw", None, "8-bit RGB rows as they are"),
    Codec("lz4", 3, True, "raw", "lz4", "RGB rows through LZ4"),
    Codec("zstd", 4, True, "raw", "zstd", "RGB rows through Zstandard (level)"),
    Codec("jpeg+lz4", 5, False, "jpeg", "lz4", "JPEG, then LZ4 over its bytes (two-phase)"),
    Codec("jpeg+zstd", 6, False, "jpeg", "zstd", "JPEG, then Zstandard over its bytes (two-phase)"),
)}
BY_ID: dict[int, Codec] = {c.id: c for c in CODECS.values()}


def codec(name: str) -> Codec:
    """The table's entry for ``name`` (a clear error naming the choices otherwise)."""
    c = CODECS.get(str(name).strip().lower())
    if c is None:
        raise SceneError(f"unknown codec {name!r}; choose one of {', '.join(CODECS)}")
    return c


def _rgb(rgb: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(rgb)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise SceneError(f"codecs take 8-bit RGB rows (H×W×3 uint8), got {a.dtype} {a.shape}")
    return a


def _encode_image(kind: str, rgb: np.ndarray, quality: int) -> bytes:
    if kind == "jpeg":
        if not 1 <= int(quality) <= 100:
            raise SceneError(f"JPEG quality must be in 1..100, got {quality}")
        simplejpeg = require("simplejpeg", "JPEG encoding")
        return simplejpeg.encode_jpeg(rgb, quality=int(quality), colorspace="RGB", colorsubsampling="420",
                                      fastdct=True)
    if kind == "png":
        from .. import _native
        return _native.encode_png(rgb, True)
    return rgb.tobytes()


def _decode_image(kind: str, data: bytes, width: int, height: int) -> np.ndarray:
    if kind == "jpeg":
        out = require("simplejpeg", "JPEG decoding").decode_jpeg(data, colorspace="RGB", fastdct=True,
                                                                 fastupsample=True)
    elif kind == "png":
        from .. import _native
        out = _native.decode_png(data)
    else:
        out = np.frombuffer(data, np.uint8)
        if out.size != width * height * 3:
            raise SceneError(f"raw piece of {out.size} bytes is not {width}×{height} RGB")
        out = out.reshape(height, width, 3)
    if out.shape != (height, width, 3):
        raise SceneError(f"{kind} piece decodes to {out.shape[1]}×{out.shape[0]}, expected {width}×{height}")
    return out


def level_for(c: Codec, level: int | None) -> int:
    if c.bytes is None:
        return 0
    lo, hi = BYTE_CODECS[c.bytes].levels
    lv = DEFAULT_LEVEL[c.bytes] if level is None else int(level)
    if not lo <= lv <= hi:
        raise SceneError(f"{c.name} level must be in {lo}..{hi}, got {level}")
    return lv


def encode(name: str, rgb: np.ndarray, *, quality: int = DEFAULT_QUALITY, level: int | None = None) -> bytes:
    """Encode 8-bit RGB rows (H×W×3) with codec ``name``."""
    c = codec(name)
    data = _encode_image(c.image, _rgb(rgb), quality)
    if c.bytes is not None:
        data = BYTE_CODECS[c.bytes].compress(data, level_for(c, level))
    return data


def decode(name: str, data: bytes, width: int, height: int) -> np.ndarray:
    """The RGB rows (``height``×``width``×3 uint8) of a piece encoded with ``name``."""
    c = codec(name)
    if c.bytes is not None:
        data = unwrap(c, data, width, height)
    return _decode_image(c.image, data, width, height)


def unwrap(c: Codec, data: bytes, width: int, height: int) -> bytes:
    """Undo a codec's second phase (the first phase's bytes)."""
    bound = width * height * 3 + (1 << 16)  # raw RGB, or a JPEG (never larger than that at q100 + headers)
    return BYTE_CODECS[c.bytes].decompress(data, bound)


def for_browser(name: str, data: bytes, width: int, height: int) -> tuple[str, bytes]:
    """A piece a browser can draw: ``(codec name, bytes)``; jpeg/png/raw pass as
    they are, a second phase is undone (jpeg+lz4 → jpeg, lz4 → raw)."""
    c = codec(name)
    if c.browser:
        return c.name, data
    return c.image, unwrap(c, data, width, height)


__all__ = ["BYTE_CODECS", "BY_ID", "CODECS", "ByteCodec", "Codec", "codec", "decode", "encode", "for_browser",
           "unwrap"]
