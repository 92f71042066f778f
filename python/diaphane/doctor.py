"""``diaphane doctor``: what this installation can do, and how to add what it cannot.

Each probe returns a list of :class:`Check` (a component, whether it is there,
what was found, and the command that installs it when it is not); :func:`collect`
runs every probe, :func:`format_report` prints them.  A probe that fails is
itself reported, so the command always exits 0: it is a report, not a test.

>>> from diaphane import doctor
>>> sections = doctor.collect()          # doctest: +SKIP
>>> print(doctor.format_report(sections))  # doctest: +SKIP
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import json
import os
import platform
import shutil
import subprocess
import sys
from dataclasses import asdict, dataclass
from typing import Callable

from ._optional import EXTRAS, INCLUDES, PACKAGES, SOURCE_EXTRAS, installed

#: how long a probe may wait for a helper program (mpiexec --version, chromium --version)
TIMEOUT = 20.0


@dataclass
class Check:
    """One line of the report.

    ``ok`` is True when the component is there, False when it is missing or
    broken (``fix`` then says what to run), None for plain information.
    """

    name: str
    ok: bool | None
    detail: str
    fix: str | None = None


def _version(package: str, module=None) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return str(getattr(module, "__version__", "?"))


def _run(cmd: list[str]) -> str:
    """First non-empty line of a helper program's output ('' when it prints nothing)."""
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT, stdin=subprocess.DEVNULL)
    lines = [ln.strip() for ln in (out.stdout + out.stderr).splitlines() if ln.strip()]
    return lines[0] if lines else ""


def _module(module: str) -> Check:
    """Import an optional package of :data:`PACKAGES` and say which version it is."""
    entry = PACKAGES[module]
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        detail = f"installed but does not import: {exc}" if installed(module) else "not installed"
        return Check(entry.package, False, f"{detail} (needed for {entry.purpose})", entry.install)
    return Check(entry.package, True, f"{_version(entry.package, mod)} ({entry.purpose})")


# -- probes ----------------------------------------------------------------------------

def about() -> list[Check]:
    """diaphane's version, how it was installed, the interpreter and platform."""
    import numpy

    from . import __version__, _native
    checks = [Check("diaphane", None, __version__),
              Check("python", None, f"{platform.python_version()} ({sys.executable})"),
              Check("platform", None, f"{platform.platform()} ({platform.machine()})"),
              Check("numpy", None, numpy.__version__),
              Check("native module", None, _native.__file__)]
    try:
        dist = importlib.metadata.distribution("diaphane")
    except importlib.metadata.PackageNotFoundError:
        return checks + [Check("installed", None, "not installed: running from a source tree on sys.path")]
    tags = [ln.split(":", 1)[1].strip() for ln in (dist.read_text("WHEEL") or "").splitlines()
            if ln.startswith("Tag:")]
    editable = json.loads(dist.read_text("direct_url.json") or "{}").get("dir_info", {}).get("editable", False)
    how = "editable, from a source checkout" if editable else "from a wheel"
    return checks + [Check("installed", None, f"{how} ({', '.join(tags) or 'no tag'})")]


def cpu() -> list[Check]:
    """The instruction set the ray caster chose at run time, the CPU's features, threads."""
    from . import _native
    isa = _native.isa()
    features = _native.cpu_features()
    forced = os.environ.get("DIAPHANE_ISA")
    why = f"forced by DIAPHANE_ISA={forced}" if forced else "the widest this CPU has, chosen at run time"
    checks = [Check("instruction set", True, f"{isa} ({why})")]
    if features:
        have = " ".join(k for k, v in features.items() if v) or "none"
        lack = " ".join(k for k, v in features.items() if not v)
        checks.append(Check("cpu features", None, have + (f"; lacks {lack}" if lack else "")))
    else:
        checks.append(Check("cpu features", None, f"{platform.machine()}: the portable loop (no x86 extensions)"))
    cores = os.cpu_count() or 0
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else cores
    rayon = os.environ.get("RAYON_NUM_THREADS")
    note = f"RAYON_NUM_THREADS={rayon}" if rayon else "one per usable core; RAYON_NUM_THREADS or --threads sets it"
    checks.append(Check("threads", None, f"{_native.threads_default()} ({note}; {usable} of {cores} cores usable)"))
    return checks


_MPI_PROBE = """
import json, mpi4py
mpi4py.rc.initialize = False
mpi4py.rc.finalize = False
from mpi4py import MPI
print(json.dumps({"mpi4py": mpi4py.__version__, "library": MPI.Get_library_version(),
                  "standard": "%d.%d" % MPI.Get_version()}))
"""


def _family(text: str) -> str | None:
    """Which launcher family a library or mpiexec banner belongs to (they must match)."""
    t = text.lower()
    if "open mpi" in t or "openrte" in t:
        return "Open MPI"
    if any(k in t for k in ("mpich", "hydra", "intel", "mvapich")):
        return "MPICH"
    return None


def mpi() -> list[Check]:
    """mpi4py and its MPI library (probed in a child process: no MPI_Init here), and mpiexec."""
    entry = PACKAGES["mpi4py"]
    checks: list[Check] = []
    library = None
    if not installed("mpi4py"):
        checks.append(Check("mpi4py", False, "not installed: one process with threads only", entry.install))
    else:
        out = subprocess.run([sys.executable, "-c", _MPI_PROBE], capture_output=True, text=True,
                             timeout=TIMEOUT, stdin=subprocess.DEVNULL)
        if out.returncode != 0:
            last = (out.stderr.strip().splitlines() or ["no message"])[-1]
            checks.append(Check("mpi4py", False, f"installed but does not load its MPI library: {last}",
                                entry.install))
        else:
            info = json.loads(out.stdout.strip().splitlines()[-1])
            library = " ".join(info["library"].strip().splitlines()[0].split())
            checks.append(Check("mpi4py", True, f"{info['mpi4py']}, MPI {info['standard']}: {library}"))
    beside = os.path.join(os.path.dirname(sys.executable), "mpiexec")
    exe = beside if os.access(beside, os.X_OK) else shutil.which("mpiexec")
    if exe is None:
        checks.append(Check("mpiexec", False, "not found next to the interpreter or on PATH",
                            "pip install 'diaphane[mpi]' (the mpich wheel puts mpiexec next to python)"))
        return checks
    banner = _run([exe, "--version"])
    launcher = _family(banner)
    where = "next to the interpreter" if exe == beside else "from PATH"
    checks.append(Check("mpiexec", True, f"{exe} ({where}; {launcher or banner or 'unknown launcher'})"))
    if library is not None and launcher is not None and _family(library) not in (None, launcher):
        checks.append(Check("launcher", False, f"mpi4py uses {_family(library)} but this mpiexec is {launcher}: "
                            "ranks would abort with a PMI error", f"launch with the mpiexec of {_family(library)}"))
    return checks


def _vulkan_loader() -> bool:
    import ctypes.util
    return ctypes.util.find_library("vulkan") is not None


def gpu() -> list[Check]:
    """The GPU adapter the wgpu backend opens, and the 3D texture formats it filters."""
    from . import _native
    from .errors import GpuUnavailable
    try:
        info = _native.gpu_info()
    except GpuUnavailable as exc:
        if sys.platform.startswith("linux") and not _vulkan_loader():
            fix = ("install the Vulkan loader and a driver: apt-get install libvulkan1 mesa-vulkan-drivers "
                   "(Mesa's lavapipe runs on the CPU), or your GPU vendor's driver")
        else:
            fix = "install a Vulkan, Metal or DX12 driver (on Linux without a GPU: apt-get install mesa-vulkan-drivers)"
        return [Check("adapter", False, f"none: {str(exc).splitlines()[0]}; --renderer cpu still works", fix)]
    kind = info["device_type"] + (", software" if info["is_cpu"] else "")
    # r8unorm always filters (WebGPU core); 16-bit norms and r32float need the features reported
    hardware = ["r8unorm"] + (["r16unorm", "r16snorm"] if info["norm16_filterable"] else [])
    hardware += ["r32float"] if info["float32_filterable"] else []
    by_hand = "" if info["float32_filterable"] else "; r32float filtered in the shader"
    checks = [Check("adapter", True, f"{info['name']} ({kind}, {info['backend']})"),
              Check("filtered formats", None, " ".join(hardware) + by_hand
                    + f"; 3D textures up to {info['max_texture_3d']}³")]
    if sys.platform.startswith("linux") and not os.environ.get("XDG_RUNTIME_DIR"):
        checks.append(Check("XDG_RUNTIME_DIR", None, "unset: Mesa's drivers print warnings about it; "
                            "point it at a private (0700) folder to silence them"))
    return checks


def browser() -> list[Check]:
    """Chromium and Playwright, which the viewer's browser tests drive."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    checks = []
    if exe is None:
        checks.append(Check("chromium", False, "not on PATH (only the viewer's tests need it)",
                            "apt-get install chromium"))
    else:
        checks.append(Check("chromium", True, f"{exe} ({_run([exe, '--version']) or 'version unknown'})"))
    if not installed("playwright"):
        checks.append(Check("playwright", False, "not installed (only the viewer's tests need it)",
                            "pip install playwright (it drives the system chromium; no browser download)"))
    else:
        checks.append(Check("playwright", True, _version("playwright")))
    return checks


def readers() -> list[Check]:
    """Every input format, with the library it reads through."""
    from .io import FORMATS
    checks = []
    for fmt in FORMATS.values():
        if fmt.requires is None:
            checks.append(Check(fmt.name, True, f"built in ({fmt.description})"))
            continue
        lib = _module(fmt.requires)
        checks.append(Check(fmt.name, lib.ok, f"{PACKAGES[fmt.requires].package} {lib.detail}", lib.fix))
    return checks


def extras() -> list[Check]:
    """Each extra: installed when every package it brings imports."""
    checks = []
    for extra, brings in {**EXTRAS, **SOURCE_EXTRAS}.items():
        found = [_module(p.module) for p in PACKAGES.values() if p.extra in (extra, *INCLUDES.get(extra, ()))]
        missing = [c.name for c in found if not c.ok]
        detail = brings if not missing else f"{brings}; missing {', '.join(missing)}"
        checks.append(Check(f"[{extra}]", not missing, detail, f"pip install 'diaphane[{extra}]'" if missing else None))
    return checks


#: the report's sections, in order
PROBES: dict[str, Callable[[], list[Check]]] = {
    "diaphane": about,
    "CPU renderer": cpu,
    "MPI": mpi,
    "GPU": gpu,
    "Viewer tests (browser)": browser,
    "Readers": readers,
    "Extras": extras,
}


def collect() -> dict[str, list[Check]]:
    """Run every probe; one that raises is reported as a failed check of its section."""
    out = {}
    for title, probe in PROBES.items():
        try:
            out[title] = probe()
        except Exception as exc:  # noqa: BLE001 - the report must go on, naming what failed
            out[title] = [Check("probe", False, f"failed: {type(exc).__name__}: {exc}")]
    return out


def format_report(sections: dict[str, list[Check]]) -> str:
    mark = {True: "ok", False: "--", None: "  "}
    width = max(len(c.name) for checks in sections.values() for c in checks)
    lines = []
    for title, checks in sections.items():
        lines.append(title)
        for c in checks:
            lines.append(f"  {mark[c.ok]}  {c.name:<{width}}  {c.detail}")
            if c.fix:
                lines.append(f"      {'':<{width}}  -> {c.fix}")
    return "\n".join(lines)


def add_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="machine-readable output")


def cmd_doctor(args: argparse.Namespace) -> int:
    sections = collect()
    if getattr(args, "json", False):
        print(json.dumps({t: [asdict(c) for c in cs] for t, cs in sections.items()}, indent=2))
    else:
        print(format_report(sections))
    return 0
