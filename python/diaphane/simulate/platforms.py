"""Platforms to simulate on: SimGrid platform files (in ``platforms/``) and the
machine the calibration was measured on.

Each platform says where its hosts are (one rank per host, in order) and how
many cores a host has (the render of a rank runs on all of them; compositing
on one).  A platform file of one's own works too (``--platform FILE``): its
``<cluster>`` gives the hosts (``prefix``, ``radical``, ``suffix``) and cores.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

from ..errors import SceneError
from .model import Costs

HERE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "platforms")


@dataclass(frozen=True)
class Platform:
    name: str
    path: str
    hosts: tuple[str, ...]
    cores: int
    description: str


def _cluster_hosts(path: str, text: str) -> tuple[tuple[str, ...], int]:
    m = re.search(r"<cluster\b([^>]*)>", text, re.S) or re.search(r"<cluster\b([^>]*)/>", text, re.S)
    if m is None:
        hosts = tuple(re.findall(r'<host\s[^>]*id="([^"]+)"', text))
        cores = re.findall(r'<host\s[^>]*core="(\d+)"', text)
        if not hosts:
            raise SceneError(f"{path}: no <cluster> and no <host> in the platform file")
        return hosts, int(cores[0]) if cores else 1
    attrs = dict(re.findall(r'(\w+)="([^"]*)"', m.group(1)))
    try:
        prefix, suffix, radical = attrs.get("prefix", ""), attrs.get("suffix", ""), attrs["radical"]
    except KeyError:
        raise SceneError(f"{path}: the <cluster> has no radical (its host numbers)") from None
    names: list[str] = []
    for part in radical.split(","):
        a, _, b = part.partition("-")
        names += [f"{prefix}{i}{suffix}" for i in range(int(a), int(b or a) + 1)]
    return tuple(names), int(attrs.get("core", "1"))


def from_file(path: str, name: str | None = None) -> Platform:
    if not os.path.isfile(path):
        raise SceneError(f"{path}: platform file not found")
    with open(path) as fh:
        text = fh.read()
    hosts, cores = _cluster_hosts(path, text)
    first = re.search(r"<!--(.*?)-->", text, re.S)
    desc = " ".join(first.group(1).split()) if first else os.path.basename(path)
    return Platform(name or os.path.splitext(os.path.basename(path))[0], os.path.abspath(path), hosts, cores, desc)


#: the platforms in the repository, by name
PLATFORMS = {n: os.path.join(HERE, f"cluster-{n}.xml") for n in ("10gbe", "infiniband")}
DEFAULT = "infiniband"


def platform(name_or_path: str | None) -> Platform:
    """A platform by name (:data:`PLATFORMS`) or from a file; the default when None."""
    key = DEFAULT if name_or_path is None else str(name_or_path)
    if key in PLATFORMS:
        return from_file(PLATFORMS[key], key)
    if os.path.exists(key) or key.endswith(".xml"):
        return from_file(key)
    raise SceneError(f"unknown platform {name_or_path!r}: give one of {', '.join(PLATFORMS)} or a SimGrid "
                     "platform file")


def local(costs: Costs, cores: int, folder: str) -> Platform:
    """This machine: one host of ``cores`` cores; ranks on it talk over the
    loopback at the latency and bandwidth the calibration measured (MPI
    ping-pong)."""
    path = os.path.join(folder, "local.xml")
    with open(path, "w") as fh:
        fh.write(f"""<?xml version='1.0'?>
<!DOCTYPE platform SYSTEM "https://simgrid.org/simgrid.dtd">
<!-- This machine: {cores} cores; ranks exchange messages at the measured MPI latency and bandwidth. -->
<platform version="4.1">
  <config><prop id="network/model" value="CM02"/></config>
  <zone id="local" routing="Full">
    <host id="local" speed="1Gf" core="{cores}"/>
    <link id="loopback" bandwidth="{costs.net_bandwidth:.6g}Bps" latency="{costs.net_latency:.6g}s"
          sharing_policy="SHARED"/>
    <route src="local" dst="local"><link_ctn id="loopback"/></route>
  </zone>
</platform>
""")
    return Platform("local", path, ("local",) * 4096, cores, f"this machine, {cores} cores")
