"""One PNG from strips compressed on different ranks, without compressing twice.

A PNG's pixels are one zlib stream over the filtered rows.  Each rank that
owns a band of rows (the full width, whole rows) deflates its band with zlib
on its own — a raw deflate stream ended by a sync flush, so that the streams
of consecutive bands concatenate into one valid deflate stream, as parallel
gzip does — and sends those bytes with the band's Adler-32 and length.  The
display rank joins them: a zlib header, the bands in order, a final empty
block, and the whole stream's Adler-32 combined from the bands' (zlib's
``adler32_combine`` formula); then the PNG chunks around it.  Nothing is
inflated or deflated again there: the display rank only copies bytes and
computes the chunk CRC.

Rows are filtered "Up" (the difference to the row above) except the first row
of each band, filtered "Sub" (the difference to the pixel on its left), so a
band never needs its neighbour's rows.

>>> piece = encode_band(rgb_rows)                           # doctest: +SKIP
>>> png = assemble(width, height, [(y0, piece0), (y1, piece1)], background)   # doctest: +SKIP
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from ..errors import SceneError

MAGIC = b"DPNB"
_HEAD = struct.Struct("<4sIIII")  # magic, width, rows, adler32 of the filtered rows, their length
_BASE = 65521  # Adler-32's modulus
SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: a final, empty fixed-Huffman deflate block: it ends the joined stream
_FINAL_BLOCK = b"\x03\x00"


def _filtered(rgb: np.ndarray) -> np.ndarray:
    """The band's rows as PNG filters them: a filter byte, then the row bytes."""
    h, w, _ = rgb.shape
    rows = rgb.reshape(h, w * 3)
    out = np.empty((h, 1 + w * 3), np.uint8)
    out[0, 0] = 1  # Sub
    out[0, 1:4] = rows[0, :3]
    out[0, 4:] = rows[0, 3:] - rows[0, :-3]
    if h > 1:
        out[1:, 0] = 2  # Up
        out[1:, 1:] = rows[1:] - rows[:-1]
    return out


def encode_band(rgb: np.ndarray, level: int = 1) -> bytes:
    """A band of whole rows (H×W×3 uint8), deflated on its own, ready to be joined."""
    a = np.ascontiguousarray(rgb)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or a.shape[0] == 0:
        raise SceneError(f"a PNG band is H×W×3 uint8 rows, got {a.dtype} {a.shape}")
    data = _filtered(a)
    c = zlib.compressobj(level, zlib.DEFLATED, -15)
    body = c.compress(data) + c.flush(zlib.Z_SYNC_FLUSH)
    return _HEAD.pack(MAGIC, a.shape[1], a.shape[0], zlib.adler32(data), data.nbytes) + body


def _adler_combine(a1: int, a2: int, len2: int) -> int:
    """Adler-32 of the concatenation of two byte strings from theirs (zlib's formula)."""
    s1 = ((a1 & 0xFFFF) + (a2 & 0xFFFF) - 1) % _BASE
    s2 = ((a1 >> 16) + (a2 >> 16) + (len2 % _BASE) * ((a1 & 0xFFFF) - 1)) % _BASE
    return (s2 << 16) | s1


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)))


def assemble(width: int, height: int, bands: list[tuple[int, bytes]], background=(0, 0, 0)) -> bytes:
    """The PNG of a ``width``×``height`` frame from its bands ``(first row, band)``;
    rows no band covers are filled with ``background`` (8-bit RGB)."""
    streams, adler, total = [b"\x78\x01"], 1, 0
    y = 0
    for y0, band in sorted(bands, key=lambda b: b[0]):
        magic, w, rows, a, n = _HEAD.unpack_from(band)
        if magic != MAGIC or w != width:
            raise SceneError(f"PNG band at row {y0}: not a band of a {width}-pixel-wide frame")
        if y0 < y:
            raise SceneError(f"PNG bands overlap at row {y0}")
        if y0 > y:  # a gap: background rows
            gap = encode_band(np.broadcast_to(np.asarray(background, np.uint8), (y0 - y, width, 3)))
            streams.append(gap[_HEAD.size:])
            _, _, _, ga, gn = _HEAD.unpack_from(gap)
            adler, total = _adler_combine(adler, ga, gn), total + gn
        streams.append(band[_HEAD.size:])
        adler, total = _adler_combine(adler, a, n), total + n
        y = y0 + rows
    if y > height:
        raise SceneError(f"PNG bands reach row {y}, beyond the frame's {height}")
    if y < height:
        return assemble(width, height, list(bands) + [(y, encode_band(
            np.broadcast_to(np.asarray(background, np.uint8), (height - y, width, 3))))], background)
    streams += [_FINAL_BLOCK, struct.pack(">I", adler)]
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", b"".join(streams)) + _chunk(b"IEND", b"")


__all__ = ["assemble", "encode_band"]
