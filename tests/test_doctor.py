"""``diaphane doctor``: names every component, says how to install what is missing, exits 0."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from diaphane import _native, doctor
from diaphane._optional import EXTRAS, INCLUDES, PACKAGES, SOURCE_EXTRAS
from diaphane.errors import GpuUnavailable
from diaphane.io import FORMATS


def run(*args):
    r = subprocess.run([sys.executable, "-m", "diaphane", *args], capture_output=True, text=True, timeout=300)
    return r.returncode, r.stdout, r.stderr


def by_name(checks):
    return {c.name: c for c in checks}


def test_doctor_names_every_component_and_exits_0():
    rc, out, err = run("doctor")
    assert rc == 0, err
    for title in doctor.PROBES:
        assert f"\n{title}\n" in f"\n{out}\n", title
    for word in ("instruction set", "cpu features", "threads", "mpi4py", "mpiexec", "adapter", "chromium",
                 "playwright", *FORMATS, *(f"[{e}]" for e in EXTRAS)):
        assert f"  {word} " in out, word
    assert "probe  " not in out, out  # no probe failed here


def test_doctor_json_agrees_with_the_renderer():
    rc, out, err = run("doctor", "--json")
    assert rc == 0, err
    report = json.loads(out)
    cpu = by_name(doctor.Check(**c) for c in report["CPU renderer"])
    isa = _native.isa()
    assert cpu["instruction set"].detail.startswith(isa)
    features = _native.cpu_features()
    # the dispatch rule of cpu::isa(): AVX2 needs avx2 + bmi2, AVX-512 adds f, vl, dq
    if isa in ("avx2", "avx512"):
        assert features["avx2"] and features["bmi2"]
    if isa == "avx512":
        assert features["avx512f"] and features["avx512vl"] and features["avx512dq"]
    for name, present in features.items():
        assert (f" {name} " in f" {cpu['cpu features'].detail.split(';')[0]} ") == present, name
    assert cpu["threads"].detail.startswith(f"{_native.threads_default()} ")
    readers = by_name(doctor.Check(**c) for c in report["Readers"])
    assert set(readers) == set(FORMATS)
    for name, fmt in FORMATS.items():
        assert readers[name].ok == fmt.available, name


def test_a_missing_reader_library_is_reported_with_its_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "h5py", None)
    hdf5 = by_name(doctor.readers())["hdf5"]
    assert hdf5.ok is False and "not installed" in hdf5.detail and hdf5.fix == "pip install 'diaphane[io]'"
    io = by_name(doctor.extras())["[io]"]
    assert io.ok is False and "h5py" in io.detail and io.fix == "pip install 'diaphane[io]'"


def test_every_extra_is_reported_from_the_one_table():
    got = by_name(doctor.extras())
    assert set(got) == {f"[{e}]" for e in (*EXTRAS, *SOURCE_EXTRAS)}
    for extra in (*EXTRAS, *SOURCE_EXTRAS):
        members = [p for p in PACKAGES.values() if p.extra in (extra, *INCLUDES.get(extra, ()))]
        assert members, extra
        assert got[f"[{extra}]"].ok == all(doctor._module(p.module).ok for p in members)


def test_no_gpu_adapter_is_reported_with_what_to_install(monkeypatch):
    def no_adapter():
        raise GpuUnavailable("No suitable graphics adapter found")
    monkeypatch.setattr(_native, "gpu_info", no_adapter)
    (check,) = doctor.gpu()
    assert check.name == "adapter" and check.ok is False and "No suitable graphics adapter" in check.detail
    assert "driver" in check.fix


def test_gpu_adapter_and_its_filtered_formats():
    try:
        info = _native.gpu_info()
    except GpuUnavailable as exc:
        pytest.skip(f"no GPU adapter ({exc}); apt-get install mesa-vulkan-drivers gives lavapipe")
    got = by_name(doctor.gpu())
    assert got["adapter"].ok and info["name"] in got["adapter"].detail
    formats = got["filtered formats"].detail.split(";")[0].split()
    assert formats[0] == "r8unorm"
    assert ("r16unorm" in formats) == info["norm16_filterable"]
    assert ("r32float" in formats) == info["float32_filterable"]


def test_mpi_library_and_launcher_are_classified():
    assert doctor._family("MPICH Version: 5.0.2") == "MPICH"
    assert doctor._family("HYDRA build details:") == "MPICH"
    assert doctor._family("Open MPI v4.1.4, package: Debian") == "Open MPI"
    assert doctor._family("mpiexec (OpenRTE) 4.1.4") == "Open MPI"
    assert doctor._family("something else") is None


def test_mpi_section_here():
    got = by_name(doctor.mpi())
    if not got["mpi4py"].ok:
        assert got["mpi4py"].fix == "pip install 'diaphane[mpi]'"
        pytest.skip("mpi4py is not installed (pip install 'diaphane[mpi]')")
    assert "MPI " in got["mpi4py"].detail
    if got["mpiexec"].ok:
        assert "launcher" not in got, got["launcher"].detail  # ./dev installs a matching pair


def test_a_failing_probe_is_reported_and_the_command_still_exits_0(monkeypatch, capsys):
    def broken():
        raise RuntimeError("probe exploded")
    monkeypatch.setitem(doctor.PROBES, "GPU", broken)
    sections = doctor.collect()
    assert sections["GPU"][0].ok is False and "probe exploded" in sections["GPU"][0].detail
    from diaphane.cli import main
    assert main(["doctor"]) == 0
    assert "RuntimeError: probe exploded" in capsys.readouterr().out


def test_version_flag():
    import diaphane
    rc, out, err = run("--version")
    assert rc == 0 and out.strip() == f"diaphane {diaphane.__version__}", (out, err)
