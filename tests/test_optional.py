"""Optional packages: a missing one is named with the extra that brings it, never a bare ImportError."""

from __future__ import annotations

import ast
import importlib.abc
import importlib.util
import os
import sys

import numpy as np
import pytest

from diaphane._optional import EXTRAS, PACKAGES, SOURCE_EXTRAS, require
from diaphane.errors import DiaphaneError, MissingDependency

PACKAGE_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "python", "diaphane")


def block(monkeypatch, module: str) -> None:
    """Make ``module`` look uninstalled: None in sys.modules halts its import (and its
    submodules', which are dropped from the cache for the test)."""
    for name in [n for n in sys.modules if n.startswith(module + ".")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, module, None)


@pytest.mark.parametrize("module", sorted(PACKAGES))
def test_require_names_the_extra_and_the_package(monkeypatch, module):
    entry = PACKAGES[module]
    block(monkeypatch, module)
    with pytest.raises(MissingDependency) as info:
        require(module)
    msg = str(info.value)
    assert f"pip install 'diaphane[{entry.extra}]'" in msg and entry.package in msg and entry.purpose in msg
    assert isinstance(info.value, ImportError) and isinstance(info.value, DiaphaneError)
    assert entry.extra in EXTRAS or entry.extra in SOURCE_EXTRAS


def test_require_of_a_submodule_names_the_root_package(monkeypatch):
    block(monkeypatch, "mpi4py")
    with pytest.raises(MissingDependency, match=r"'mpi4py' package: pip install 'diaphane\[mpi\]'"):
        require("mpi4py.MPI", "running under mpiexec")


class _Broken(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """One module is found (installed) but fails to load, as an extension module
    whose shared library is missing does."""

    def __init__(self, name: str) -> None:
        self.name = name

    def find_spec(self, fullname, path=None, target=None):
        return importlib.util.spec_from_loader(fullname, self) if fullname == self.name else None

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        raise ImportError("libfake.so.1: cannot open shared object file")


def test_an_installed_package_that_fails_to_import_is_told_apart(monkeypatch):
    for name in [n for n in sys.modules if n == "simplejpeg" or n.startswith("simplejpeg.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "meta_path", [_Broken("simplejpeg"), *sys.meta_path])
    with pytest.raises(MissingDependency) as info:
        require("simplejpeg")
    msg = str(info.value)
    assert "installed but does not import" in msg and "libfake.so.1" in msg and "diaphane[serve]" in msg


def test_cli_reader_without_its_library_is_one_line_naming_io(monkeypatch, capsys, tmp_path):
    from diaphane.cli import main
    block(monkeypatch, "nrrd")
    rc = main(["info", str(tmp_path / "head.nrrd")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert err.startswith("diaphane: error: reading NRRD files needs the 'pynrrd' package") and "diaphane[io]" in err


def test_viewer_jpeg_without_simplejpeg_names_serve(monkeypatch):
    from diaphane.view.frames import encode_rgb
    block(monkeypatch, "simplejpeg")
    with pytest.raises(MissingDependency, match=r"diaphane\[serve\]"):
        encode_rgb(np.zeros((4, 4, 3), np.uint8), "jpeg", 80)


def test_mpi_comm_without_mpi4py_names_mpi(monkeypatch):
    from diaphane.parallel.comm import MPIComm
    block(monkeypatch, "mpi4py")
    with pytest.raises(MissingDependency, match=r"diaphane\[mpi\]"):
        MPIComm()


def test_video_without_imageio_ffmpeg_names_video(monkeypatch, tmp_path):
    from diaphane.cli.animate import _video_writer
    block(monkeypatch, "imageio_ffmpeg")
    with pytest.raises(MissingDependency, match=r"a\.mp4: writing video.*'imageio-ffmpeg'.*diaphane\[video\]"):
        _video_writer(str(tmp_path / "a.mp4"), 8, 8, 24.0)


def test_no_optional_import_bypasses_require():
    """Every import of an optional package goes through require(), so each one names its extra."""
    found = []
    for root, _dirs, files in os.walk(PACKAGE_DIR):
        for name in files:
            path = os.path.join(root, name)
            if not name.endswith(".py") or path.endswith("_optional.py"):
                continue
            with open(path, encoding="utf-8") as fh:
                tree = ast.parse(fh.read(), path)
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    mods = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    mods = [node.module]
                else:
                    continue
                found += [f"{os.path.relpath(path, PACKAGE_DIR)}:{node.lineno}: {m}"
                          for m in mods if m.partition(".")[0] in PACKAGES]
    assert not found, "optional imports outside require(): " + "; ".join(found)
