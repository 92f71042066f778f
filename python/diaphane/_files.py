"""Writing a file whole or not at all: the bytes go to ``PATH.part`` beside it
and replace ``PATH`` in one rename, so a reader never sees half a file and a
failed write leaves what was there.  Errors name the path the caller gave."""

from __future__ import annotations

import os


def write_atomic(path: str | os.PathLike, data: bytes | str) -> str:
    p = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(p))
    if os.path.isdir(p):
        raise IsADirectoryError(f"{p}: is a folder, not a file")
    if not os.path.isdir(parent):
        raise FileNotFoundError(f"{p}: folder {parent} does not exist")
    tmp = p + ".part"
    try:
        with open(tmp, "wb" if isinstance(data, bytes) else "w") as fh:
            fh.write(data)
        os.replace(tmp, p)
    except OSError as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise type(exc)(f"{p}: cannot write it ({exc.strerror or exc})") from exc
    return p
