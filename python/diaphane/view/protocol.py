"""The viewer protocol: JSON control messages, validated against a declared
schema, and binary frames with a small header.

Control messages (client → server) are JSON objects with a ``type``; every
field is declared below with its type and range, unknown fields are refused,
and a message larger than :data:`MAX_MESSAGE` bytes is refused before parsing.
An invalid message gets ``{"type": "error", ...}`` back and changes nothing.
No message can name a file or make the server read anything.

Frames (server → client) are binary: a 64-byte little-endian header
(:data:`FRAME_HEADER`) followed by the encoded pixels of one piece of a frame;
a frame may come in several pieces (parallel compression), each drawn at its
offset.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

from ..transport import codecs as _codecs

MAX_MESSAGE = 64 * 1024
MAX_POINTS = 64

#: codec ids in the frame header (the table of :mod:`diaphane.transport.codecs`; a
#: browser draws 0..2, the others are turned into those before they reach it)
CODECS = {c.name: c.id for c in _codecs.CODECS.values()}

# magic, version, codec, frame id, seq, full w, full h, x, y, w, h, pieces, piece, level, data level,
# render ms, composite ms, encode ms, time step, bytes of payload
FRAME_HEADER = struct.Struct("<4sHHIIHHHHHHHHBBfffII")
HEADER_BYTES = 64
MAGIC = b"DPHF"
VERSION = 1


class ProtocolError(ValueError):
    """A control message that does not follow the schema."""


def _number(lo: float | None = None, hi: float | None = None, integer: bool = False):
    def check(v: Any, name: str):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ProtocolError(f"{name} must be a number, got {type(v).__name__}")
        if not math.isfinite(v):
            raise ProtocolError(f"{name} must be finite")
        if integer and int(v) != v:
            raise ProtocolError(f"{name} must be an integer, got {v!r}")
        if lo is not None and v < lo or hi is not None and v > hi:
            raise ProtocolError(f"{name} must be in [{lo}, {hi}], got {v!r}")
        return int(v) if integer else float(v)
    return check


def _vector(n: int, lo: float = -1e9, hi: float = 1e9):
    num = _number(lo, hi)

    def check(v: Any, name: str):
        if not isinstance(v, list) or len(v) != n:
            raise ProtocolError(f"{name} must be a list of {n} numbers")
        return [num(x, f"{name}[{i}]") for i, x in enumerate(v)]
    return check


def _choice(*options: str):
    def check(v: Any, name: str):
        if not isinstance(v, str) or v not in options:
            raise ProtocolError(f"{name} must be one of {', '.join(options)}, got {v!r}")
        return v
    return check


def _boolean(v: Any, name: str):
    if not isinstance(v, bool):
        raise ProtocolError(f"{name} must be true or false")
    return v


def _points(width: int):
    num = _number(-1e30, 1e30)

    def check(v: Any, name: str):
        if not isinstance(v, list) or not 1 <= len(v) <= MAX_POINTS:
            raise ProtocolError(f"{name} must be a list of 1..{MAX_POINTS} points")
        out = []
        for i, p in enumerate(v):
            if not isinstance(p, list) or len(p) != width:
                raise ProtocolError(f"{name}[{i}] must be a list of {width} numbers")
            q = [num(x, f"{name}[{i}][{j}]") for j, x in enumerate(p)]
            if any(not 0.0 <= x <= 1.0 for x in q[1:]):
                raise ProtocolError(f"{name}[{i}]: colour and opacity must lie in [0, 1]")
            out.append(q)
        return out
    return check


def _string(maxlen: int):
    def check(v: Any, name: str):
        if not isinstance(v, str) or not 0 < len(v) <= maxlen:
            raise ProtocolError(f"{name} must be a string of 1..{maxlen} characters")
        return v
    return check


def _planes(v: Any, name: str):
    num = _number(-1e9, 1e9)
    if not isinstance(v, list) or len(v) > 6:
        raise ProtocolError(f"{name} must be a list of at most 6 planes")
    out = []
    for i, p in enumerate(v):
        if not isinstance(p, list) or len(p) != 6:
            raise ProtocolError(f"{name}[{i}] must be [x, y, z, nx, ny, nz]")
        out.append([num(x, f"{name}[{i}][{j}]") for j, x in enumerate(p)])
    return out


def _object(v: Any, name: str):
    if not isinstance(v, dict):
        raise ProtocolError(f"{name} must be a JSON object")
    return v


SEQ = _number(0, 2**31 - 1, integer=True)
SIDE = _number(16, 8192, integer=True)

#: the declared schema: type -> {field: (checker, required)}
SCHEMA: dict[str, dict[str, tuple]] = {
    "camera": {"seq": (SEQ, False), "position": (_vector(3), True), "focal_point": (_vector(3), True),
               "view_up": (_vector(3), True), "projection": (_choice("perspective", "orthographic"), False),
               "fov": (_number(1, 179), False), "view_height": (_number(1e-9, 1e9), False),
               "interacting": (_boolean, False)},
    "tf": {"seq": (SEQ, False), "colormap": (_string(40), False), "opacities": (_points(2), True),
           "domain": (_vector(2, -1e30, 1e30), True), "colors": (_points(4), False), "name": (_string(40), False)},
    "settings": {"seq": (SEQ, False), "method": (_string(20), False), "shading": (_boolean, False),
                 "jitter": (_boolean, False), "preintegrated": (_boolean, False),
                 "step": (_number(0.05, 4.0), False), "jpeg_quality": (_number(10, 100, True), False),
                 "interaction_scale": (_number(0.1, 1.0), False), "codec": (_choice("auto", *CODECS), False),
                 "size": (_vector(2, 16, 8192), False), "background": (_vector(3, 0, 1), False),
                 "refine": (_boolean, False), "interaction_fps": (_number(1, 240), False)},
    "time": {"seq": (SEQ, False), "step": (_number(0, 10**7, True), True)},
    "play": {"seq": (SEQ, False), "playing": (_boolean, True), "fps": (_number(0.1, 120), False),
             "loop": (_boolean, False)},
    "clip": {"seq": (SEQ, False), "planes": (_planes, True), "interacting": (_boolean, False)},
    "preset": {"seq": (SEQ, False), "name": (_string(40), False), "colormap": (_string(40), False),
               "file": (_object, False)},
    "scene": {"seq": (SEQ, False), "scene": (_object, True)},
    "export": {"seq": (SEQ, False), "what": (_choice("scene", "transfer_function"), True)},
    "snapshot": {"seq": (SEQ, False), "width": (SIDE, True), "height": (SIDE, True)},
    "ping": {"seq": (SEQ, False), "t": (_number(-1e15, 1e15), False)},
}


def parse(raw: str | bytes) -> dict:
    """Parse and validate one control message; raises :class:`ProtocolError`."""
    if isinstance(raw, (bytes, bytearray)):
        raise ProtocolError("control messages are JSON text, not binary")
    if len(raw) > MAX_MESSAGE:
        raise ProtocolError(f"message of {len(raw)} characters exceeds {MAX_MESSAGE}")
    try:
        msg = json.loads(raw)
    except (ValueError, RecursionError) as exc:
        raise ProtocolError(f"not valid JSON: {exc}") from None
    if not isinstance(msg, dict):
        raise ProtocolError("a control message must be a JSON object")
    kind = msg.get("type")
    if kind not in SCHEMA:
        raise ProtocolError(f"unknown message type {kind!r}; expected one of {', '.join(SCHEMA)}")
    fields = SCHEMA[kind]
    unknown = set(msg) - set(fields) - {"type"}
    if unknown:
        raise ProtocolError(f"{kind}: unknown field(s) {', '.join(sorted(unknown))}")
    out = {"type": kind}
    for name, (check, required) in fields.items():
        if name not in msg:
            if required:
                raise ProtocolError(f"{kind}: missing field {name!r}")
            continue
        out[name] = check(msg[name], f"{kind}.{name}")
    if kind == "tf" and not out["domain"][0] < out["domain"][1]:
        raise ProtocolError("tf.domain needs low < high")
    if kind == "tf" and "colormap" not in out and "colors" not in out:
        raise ProtocolError("tf: give colormap or colors")
    if kind == "preset" and ("name" in out) == ("file" in out):
        raise ProtocolError("preset: give a name or a file")
    return out


def pack_frame(*, codec: str, frame: int, seq: int, full: tuple[int, int], rect: tuple[int, int, int, int],
               pieces: int, piece: int, level: int, render_ms: float, composite_ms: float, encode_ms: float,
               time_step: int, payload: bytes, data_level: int = 0) -> bytes:
    """``level``: 0 coarse (moving), 1 full resolution; ``data_level``: the pyramid
    level the frame sampled (0: full resolution)."""
    x0, y0, x1, y1 = rect
    head = FRAME_HEADER.pack(MAGIC, VERSION, CODECS[codec], frame & 0xFFFFFFFF, seq & 0xFFFFFFFF, full[0],
                             full[1], x0, y0, x1 - x0, y1 - y0, pieces, piece, level, data_level, render_ms, composite_ms,
                             encode_ms, time_step, len(payload))
    return head.ljust(HEADER_BYTES, b"\0") + payload


def camera_message(camera, seq: int, interacting: bool = True) -> str:
    """The ``camera`` control message a viewer sends for ``camera`` (a perspective view)."""
    return json.dumps({"type": "camera", "seq": seq, "position": list(camera.position),
                       "focal_point": list(camera.focal_point), "view_up": list(camera.view_up), "fov": camera.fov,
                       "interacting": interacting})


def check_piece(data: bytes) -> dict:
    """A frame piece's header, checked as the relay checks what a job sends: the
    piece lies inside its frame, its index inside the frame's count, and its
    payload is exactly as long as the header says."""
    if len(data) < HEADER_BYTES:
        raise ProtocolError(f"frame piece of {len(data)} bytes is shorter than its header")
    d = unpack_frame(data)
    if d["version"] != VERSION:
        raise ProtocolError(f"frame version {d['version']}, expected {VERSION}")
    if not 0 <= d["piece"] < d["pieces"]:
        raise ProtocolError(f"piece {d['piece']} of a frame of {d['pieces']} pieces")
    if d["x"] + d["w"] > d["full_w"] or d["y"] + d["h"] > d["full_h"] or d["w"] == 0 or d["h"] == 0:
        raise ProtocolError(f"piece {d['x']},{d['y']} {d['w']}×{d['h']} outside its {d['full_w']}×{d['full_h']} frame")
    if len(data) != HEADER_BYTES + d["nbytes"]:
        raise ProtocolError(f"piece payload of {len(data) - HEADER_BYTES} bytes, header says {d['nbytes']}")
    return d


def repack_frame(data: bytes, codec: str, payload: bytes) -> bytes:
    """The same frame piece with another codec and payload (the header's other fields kept)."""
    f = list(FRAME_HEADER.unpack_from(data))
    f[2], f[-1] = CODECS[codec], len(payload)
    return FRAME_HEADER.pack(*f).ljust(HEADER_BYTES, b"\0") + payload


def unpack_frame(data: bytes) -> dict:
    f = FRAME_HEADER.unpack_from(data)
    if f[0] != MAGIC:
        raise ProtocolError("not a diaphane frame")
    keys = ("magic", "version", "codec", "frame", "seq", "full_w", "full_h", "x", "y", "w", "h", "pieces", "piece",
            "level", "data_level", "render_ms", "composite_ms", "encode_ms", "time_step", "nbytes")
    d = dict(zip(keys, f))
    if d["codec"] not in _codecs.BY_ID:
        raise ProtocolError(f"frame with unknown codec id {d['codec']}")
    d["codec"] = _codecs.BY_ID[d["codec"]].name
    d["payload"] = data[HEADER_BYTES:HEADER_BYTES + d["nbytes"]]
    return d
