"""``diaphane.Viewer``: the browser viewer in a notebook cell, steerable from Python.

>>> v = diaphane.Viewer(vol)                          # doctest: +SKIP
>>> v                                                 # the cell shows the viewer  # doctest: +SKIP
>>> v.camera = diaphane.Camera.fit(vol, azimuth=60)   # every open viewer follows  # doctest: +SKIP
>>> img = v.snapshot(1024, 768)                       # full quality, what diaphane.render gives  # doctest: +SKIP

How: the same server ``diaphane serve`` runs (:class:`~.server.Server` over a
single-process driver) in a background thread of the kernel, and the cell
shows its page in an iframe.  Chosen over jupyter-rfb and anywidget because
it is *the same viewer*: every control of the page (clip planes, presets,
orientation, time, keyboard, files) works in the notebook without a second
implementation, frames travel as in ``serve`` (JPEG while moving, PNG when
still) instead of through the kernel's message channel, and it needs no
notebook extension, so it works in Jupyter Notebook, JupyterLab and VS Code
alike.  The cost: the browser must reach the kernel's machine on the viewer's
port (true for a local kernel; a remote one needs that port forwarded, or
jupyter-server-proxy).  The Python side reads and sets the one shared state,
so a camera set in a cell shows in the page and a camera turned in the page
is what ``v.camera`` returns.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import html
import os
import threading
from typing import Any

from ..errors import SceneError
from ..model.camera import Camera
from ..model.scene import Scene
from ..model.transfer import TransferFunction

#: Scene fields a Viewer takes as keyword options
_SCENE_FIELDS = {f.name for f in dataclasses.fields(Scene)} - {"camera", "transfer_function", "width", "height"}


def _source_of(volume_or_path: Any) -> Any:
    if isinstance(volume_or_path, (str, os.PathLike)):
        from ..io import open_source
        from ..io.series import Series
        src = open_source(os.fspath(volume_or_path))
        return Series([src], src.path) if src.n_steps > 1 else src
    return volume_or_path


class Viewer:
    """The interactive viewer of a volume (or a file, or a series) in a notebook.

    Parameters
    ----------
    volume_or_path : Volume, a path to a volume file, or a series
    transfer_function : TransferFunction, optional
        Default: the viewer's (a viridis ramp over the value range).
    camera : Camera, optional
        Default: the fitted view.
    height : int
        Height of the cell's iframe in CSS pixels; frames follow the page's size.
    threads : int, optional
        Render threads (default: all cores).
    **render_options
        Scene settings: ``step``, ``method``, ``shading``, ``early_termination``,
        ``crop``, ``crop_space``, ``clip_planes``, ``background``, ``time_step``, ...
    """

    def __init__(self, volume_or_path: Any, transfer_function: TransferFunction | None = None, *,
                 camera: Camera | None = None, height: int = 600, threads: int | None = None,
                 host: str = "127.0.0.1", port: int = 0, **render_options: Any) -> None:
        from .._optional import require
        from ..drivers import open_driver
        from ..transport import SelfComm
        from .server import Server, make_token
        from .state import default_view, domain_info, initial_state
        unknown = set(render_options) - _SCENE_FIELDS
        if unknown:
            raise SceneError(f"Viewer: unknown option(s) {', '.join(sorted(unknown))}; scene settings are "
                             f"{', '.join(sorted(_SCENE_FIELDS))}")
        require("aiohttp", "the notebook viewer")
        source = _source_of(volume_or_path)
        self._driver = open_driver(SelfComm(), source, "single", threads=threads)
        domain = self._driver.domain
        base = default_view(domain)
        opts = dict(render_options)
        opts.setdefault("background", base.background)
        scene = Scene(camera, transfer_function or base.transfer_function, base.width, base.height, **opts)
        state = initial_state(domain, base.size, scene)
        self.height = int(height)
        self._server = Server(self._driver, state, domain_info(domain, self._driver.histogram(64), source),
                              host=host, port=port, token=make_token())
        ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._serve, args=(ready,), name="diaphane-viewer", daemon=True)
        self._thread.start()
        if not ready.wait(30):
            raise SceneError("the viewer's server did not start within 30 s")
        if self._error is not None:
            self._driver.close()
            raise self._error

    def _serve(self, ready: threading.Event) -> None:
        try:
            asyncio.run(self._server.run(ready, announce=lambda m: None))
        except BaseException as exc:  # told to the caller waiting for the start
            self._error = exc
        finally:
            ready.set()

    # -- the state, read and set from Python ---------------------------------------------
    @property
    def scene(self) -> Scene:
        """The scene the viewer shows now (its size is the page's)."""
        with self._server.lock:
            return self._server.state.scene

    @property
    def camera(self) -> Camera:
        return self.scene.camera

    @camera.setter
    def camera(self, camera: Camera) -> None:
        if not isinstance(camera, Camera):
            raise SceneError(f"camera must be a diaphane.Camera, got {type(camera).__name__}")
        self._server.set_scene(camera=camera)

    @property
    def transfer_function(self) -> TransferFunction:
        return self.scene.transfer_function

    @transfer_function.setter
    def transfer_function(self, tf: TransferFunction) -> None:
        if not isinstance(tf, TransferFunction):
            raise SceneError(f"transfer_function must be a diaphane.TransferFunction, got {type(tf).__name__}")
        self._server.set_scene(transfer_function=tf)

    @property
    def clip_planes(self) -> tuple:
        """``((point, normal), ...)`` in world space; set a list of pairs (at most six)."""
        return self.scene.clip_planes

    @clip_planes.setter
    def clip_planes(self, planes: Any) -> None:
        self._server.set_scene(clip_planes=planes)

    @property
    def time(self) -> int:
        """The time step shown (a series)."""
        return self.scene.time_step

    @time.setter
    def time(self, t: int) -> None:
        n = self._server.n_steps
        if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < n:
            raise SceneError(f"time step must be an integer in 0..{n - 1}, got {t!r}")
        self._server.set_scene(time_step=t)

    @property
    def n_steps(self) -> int:
        return self._server.n_steps

    @property
    def url(self) -> str:
        return self._server.url()

    # -- pictures ----------------------------------------------------------------------------
    def snapshot(self, width: int | None = None, height: int | None = None, timeout: float = 300.0):
        """The current scene rendered once at full quality (``width`` x ``height``,
        default the page's frame size): a :class:`~diaphane.Image` with
        premultiplied RGBA and no background, the pixels :func:`diaphane.render`
        gives for the same scene."""
        if self._server.stop.is_set():
            raise SceneError("this viewer is closed")
        scene = self.scene
        w, h = int(width or scene.width), int(height or scene.height)
        Scene(scene.camera, scene.transfer_function, w, h)  # the size is checked like a scene's
        done: concurrent.futures.Future = concurrent.futures.Future()
        self._server.request_snapshot(w, h, done)
        try:
            return done.result(timeout)
        except concurrent.futures.TimeoutError:
            done.cancel()
            raise SceneError(f"the snapshot took longer than {timeout:g} s") from None

    def _repr_html_(self) -> str:
        src = html.escape(self.url, quote=True)
        return (f'<iframe src="{src}" width="100%" height="{self.height}" style="border:0" '
                f'allow="fullscreen" title="diaphane viewer"></iframe>')

    def __repr__(self) -> str:
        state = "closed" if self._server.stop.is_set() else self.url
        return f"<diaphane.Viewer {self._driver.domain.name or 'volume'} at {state}>"

    # -- life --------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the server and its render thread."""
        self._server.stop.set()
        self._thread.join(timeout=15)
        self._driver.close()

    def __enter__(self) -> "Viewer":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
