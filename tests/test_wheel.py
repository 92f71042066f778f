"""The release wheel: built once per session by ``./dev wheel``, checked by auditwheel,
installed into fresh virtual environments with no Rust and no source tree in sight.

Each extra is installed for real, on its own, into its own environment (pip's cache
makes that seconds each once warm), with ``--only-binary :all:`` so that nothing is
compiled on the way: a dry-run resolve would not show that the packages install and
import, and the environment's own ``diaphane doctor`` then says what the extra brought.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import subprocess
import sys
import zipfile

import pytest

import diaphane
from diaphane._optional import EXTRAS, INCLUDES, PACKAGES, SOURCE_EXTRAS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CARGO = shutil.which("cargo") or shutil.which(os.path.expanduser("~/.cargo/bin/cargo"))

pytestmark = pytest.mark.slow

if not (sys.platform.startswith("linux") and platform.machine() == "x86_64"):
    pytest.skip("the wheel is built and checked on x86-64 Linux", allow_module_level=True)
if CARGO is None:
    pytest.skip("building the wheel needs Rust (cargo)", allow_module_level=True)
if sys.prefix == sys.base_prefix:
    pytest.skip("./dev wheel runs from a virtual environment (./dev test makes .venv)", allow_module_level=True)
pytest.importorskip("ziglang", reason="./dev wheel links with zig: pip install ziglang (requirements-dev.txt)")


def sh(cmd, *, env=None, cwd=None, timeout=900):
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env, cwd=cwd, timeout=timeout,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


@pytest.fixture(scope="session")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    env = dict(os.environ, DIAPHANE_VENV=sys.prefix)
    sh([os.path.join(ROOT, "dev"), "wheel", "-o", out], env=env, cwd=ROOT, timeout=1800)
    (whl,) = [p for p in out.iterdir() if p.suffix == ".whl"]
    return whl


def bare_env(venv):
    """The environment of a user who has the wheel and nothing else: the venv's bin
    first, no folder that holds cargo or rustc, nothing of the source tree or of the
    development environment, no PYTHONPATH."""
    mine = (os.path.realpath(ROOT), os.path.realpath(sys.prefix))
    keep = [d for d in os.environ.get("PATH", "").split(os.pathsep)
            if d and not any(os.path.exists(os.path.join(d, t)) for t in ("cargo", "rustc"))
            and not os.path.realpath(d).startswith(mine)]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PATH"] = os.pathsep.join([str(venv / "bin"), *keep])
    env["VIRTUAL_ENV"] = str(venv)
    for tool in ("cargo", "rustc"):
        assert shutil.which(tool, path=env["PATH"]) is None, tool
    return env


def make_venv(path, wheel, extra=None):
    sh([sys.executable, "-m", "venv", path])
    target = f"{wheel}[{extra}]" if extra else str(wheel)
    sh([path / "bin" / "python", "-m", "pip", "install", "-q", "--disable-pip-version-check",
        "--only-binary", ":all:", target], env=bare_env(path))
    return path


@pytest.fixture(scope="session")
def fresh(tmp_path_factory, wheel):
    """A fresh environment holding the wheel alone (and numpy), with a working folder away from the tree."""
    base = tmp_path_factory.mktemp("fresh")
    venv = make_venv(base / "venv", wheel)
    work = base / "work"
    work.mkdir()
    return venv, work


def test_wheel_is_abi3_manylinux_and_holds_the_viewer(wheel):
    name = wheel.name
    assert name.startswith(f"diaphane-{diaphane.__version__}-cp310-abi3-") and "manylinux_2_17_x86_64" in name, name
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        meta = z.read(f"diaphane-{diaphane.__version__}.dist-info/METADATA").decode()
        native = z.read("diaphane/_native.abi3.so")
    src = os.path.join(ROOT, "python")
    for folder, _dirs, files in os.walk(os.path.join(src, "diaphane")):
        for f in files:
            if f.endswith((".py", ".js", ".html", ".css", ".svg")):
                assert os.path.relpath(os.path.join(folder, f), src) in names, f
    assert {f"diaphane/view/web/{f}" for f in os.listdir(os.path.join(src, "diaphane", "view", "web"))} <= names
    dev_native = os.path.join(src, "diaphane", "_native.abi3.so")
    if os.path.exists(dev_native):  # the wheel links its own module, never packs the development one
        with open(dev_native, "rb") as fh:
            assert fh.read() != native
    assert not [n for n in names if "__pycache__" in n or n.startswith("tests/")]
    assert "Requires-Python: >=3.10" in meta


def test_wheel_metadata_extras_match_the_table(wheel):
    with zipfile.ZipFile(wheel) as z:
        meta = z.read(f"diaphane-{diaphane.__version__}.dist-info/METADATA").decode()
    provides = set(re.findall(r"^Provides-Extra: (\S+)$", meta, re.M))
    assert set(EXTRAS) | set(SOURCE_EXTRAS) | {"all"} <= provides
    reqs = re.findall(r"^Requires-Dist: (.+)$", meta, re.M)

    def of(extra):
        return {re.split(r"[<>=;\[ ]", r, maxsplit=1)[0].lower() for r in reqs if f"extra == '{extra}'" in r}
    for entry in PACKAGES.values():
        assert entry.package in of(entry.extra), entry
    assert "mpich" in of("mpi")
    assert of("all") == {"diaphane"}
    # [all] is exactly the extras of the table: one that builds from source ([sim]) stays out
    (self_ref,) = [r for r in reqs if "extra == 'all'" in r]
    assert set(re.search(r"\[(.*?)\]", self_ref).group(1).split(",")) == set(EXTRAS)
    for extra, inner in INCLUDES.items():  # an extra that brings another one names it
        (ref,) = [r for r in reqs if f"extra == '{extra}'" in r and r.startswith("diaphane[")]
        assert set(re.search(r"\[(.*?)\]", ref).group(1).split(",")) == set(inner)


def test_auditwheel_confirms_the_manylinux_tag(wheel):
    exe = shutil.which("auditwheel", path=os.path.join(sys.prefix, "bin")) or shutil.which("auditwheel")
    if exe is None:
        pytest.skip("pip install auditwheel (requirements-dev.txt)")
    out = " ".join(sh([exe, "show", wheel]).split())
    assert 'is consistent with the following platform tag: "manylinux_2_17_x86_64"' in out, out
    # Vulkan is opened at run time (dlopen), never a link-time dependency of the wheel
    assert "vulkan" not in out.lower(), out


def test_wheel_runs_without_rust_or_the_source_tree(fresh, tmp_path):
    venv, work = fresh
    env = bare_env(venv)
    where = sh([venv / "bin" / "python", "-c", "import diaphane, sys; print(diaphane.__file__); print(sys.path)"],
               env=env, cwd=work)
    assert where.splitlines()[0].startswith(str(venv)), where
    assert ROOT not in where, where
    sh([venv / "bin" / "diaphane", "render", "--demo", "marschner-lobb", "-o", work / "out.png"], env=env, cwd=work)
    sh([sys.executable, "-m", "diaphane", "render", "--demo", "marschner-lobb", "-o", tmp_path / "dev.png"])
    wheel_png, dev_png = (work / "out.png").read_bytes(), (tmp_path / "dev.png").read_bytes()
    assert wheel_png == dev_png, f"the wheel's image differs from the development build's: {work / 'out.png'}"
    assert sh([venv / "bin" / "diaphane", "--version"], env=env, cwd=work).strip() == f"diaphane {diaphane.__version__}"


def test_wheel_doctor_reports_a_wheel_install(fresh):
    venv, work = fresh
    report = json.loads(sh([venv / "bin" / "diaphane", "doctor", "--json"], env=bare_env(venv), cwd=work))
    about = {c["name"]: c for c in report["diaphane"]}
    assert about["installed"]["detail"].startswith("from a wheel") and "manylinux_2_17_x86_64" in about["installed"]["detail"]
    assert about["native module"]["detail"].startswith(str(venv))
    from diaphane import _native
    cpu = {c["name"]: c for c in report["CPU renderer"]}
    assert cpu["instruction set"]["detail"].split()[0] == _native.isa()  # run-time dispatch survived the build
    extras = {c["name"]: c for c in report["Extras"]}
    assert not any(c["ok"] for c in extras.values()), extras  # the wheel alone brings no extra
    assert all(c["fix"] == f"pip install 'diaphane{name}'" for name, c in extras.items())


def test_wheel_gpu_backend_equals_the_development_build(fresh, tmp_path):
    from diaphane.render import gpu_unavailable_reason
    reason = gpu_unavailable_reason()
    if reason is not None:
        pytest.skip(f"no GPU adapter ({reason}); apt-get install mesa-vulkan-drivers gives lavapipe")
    venv, work = fresh
    args = ["render", "--demo", "marschner-lobb", "--demo-size", "48", "--size", "96x96", "--renderer", "gpu"]
    sh([venv / "bin" / "diaphane", *args, "-o", work / "gpu.png"], env=bare_env(venv), cwd=work)
    sh([sys.executable, "-m", "diaphane", *args, "-o", tmp_path / "gpu.png"])
    assert (work / "gpu.png").read_bytes() == (tmp_path / "gpu.png").read_bytes()


@pytest.mark.parametrize("extra", [*EXTRAS, "all"])
def test_each_extra_installs_on_its_own(tmp_path, wheel, extra):
    venv = make_venv(tmp_path / "venv", wheel, extra)
    report = json.loads(sh([venv / "bin" / "diaphane", "doctor", "--json"], env=bare_env(venv), cwd=tmp_path))
    got = {c["name"].strip("[]"): c["ok"] for c in report["Extras"]}
    want = {e: extra in (e, "all") or e in INCLUDES.get(extra, ()) for e in EXTRAS} | {e: False for e in SOURCE_EXTRAS}  # [sim]: not in [all]
    assert got == want, report["Extras"]
    mpi = {c["name"]: c for c in report["MPI"]}
    if extra in ("mpi", "all"):
        assert mpi["mpi4py"]["ok"] and "MPICH" in mpi["mpi4py"]["detail"], mpi
        assert mpi["mpiexec"]["detail"].startswith(str(venv / "bin" / "mpiexec")), mpi
        assert "launcher" not in mpi, mpi
    else:
        assert mpi["mpi4py"]["ok"] is False
