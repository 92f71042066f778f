"""Reading unstructured meshes through meshio.

VTK (legacy ``.vtk`` and XML ``.vtu``), Gmsh ``.msh``, XDMF, Exodus, MED,
Abaqus and the other formats meshio reads.  Errors name the file: a missing
file, a format meshio cannot read, a mesh with no 3D cells, a missing field
(with the fields there are), non-finite points.
"""

from __future__ import annotations

import contextlib
import io
import os

from .._optional import require
from ..errors import DataError, DataFileNotFound
from .mesh import Mesh

#: File endings that hold unstructured meshes (read with meshio).
MESH_EXTENSIONS = (".vtu", ".vtk", ".msh", ".xdmf", ".xmf", ".exo", ".e", ".ex2", ".med", ".inp", ".mesh",
                   ".meshb", ".ugrid", ".su2", ".avs", ".f3grid", ".post", ".dato", ".h5m", ".tet", ".node")


def is_mesh_path(path: str | os.PathLike) -> bool:
    """Whether the file name says it is a mesh (see :data:`MESH_EXTENSIONS`)."""
    return os.fspath(path).lower().endswith(MESH_EXTENSIONS)


def open_mesh(path: str | os.PathLike, field: str | None = None, file_format: str | None = None) -> Mesh:
    """Read an unstructured mesh.

    Parameters
    ----------
    path : str
        The file (any format meshio reads).
    field : str, optional
        The point or cell field to render (default: the first point field,
        else the first cell field); ``"name:0"`` picks a component of a
        vector field, which otherwise renders its magnitude.
    file_format : str, optional
        meshio's format name when the extension does not tell.

    Examples
    --------
    >>> mesh = diaphane.open_mesh("flow.vtu", field="p")   # doctest: +SKIP
    >>> img = diaphane.render(mesh, width=512, height=512)  # doctest: +SKIP
    """
    p = os.fspath(path)
    if not os.path.exists(p):
        raise DataFileNotFound(f"{p}: no such file")
    if os.path.isdir(p):
        raise DataError(f"{p}: is a folder, not a mesh file")
    meshio = require("meshio", f"{p}: reading a mesh")
    said = io.StringIO()
    try:
        # meshio prints its complaints and may even exit: keep both in hand
        with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
            m = meshio.read(p, file_format=file_format)
    except SystemExit:
        lines = [ln.strip() for ln in said.getvalue().splitlines() if ln.strip()]
        why = lines[-1].replace("Error: ", "") if lines else "unknown format"
        raise DataError(f"{p}: cannot read as a mesh ({why.replace(p, 'the file')})") from None
    except meshio.ReadError as exc:
        raise DataError(f"{p}: cannot read as a mesh: {str(exc).strip().splitlines()[0] if str(exc).strip() else exc}") from None
    except (ValueError, KeyError, IndexError, EOFError, OSError, TypeError, AttributeError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DataError(f"{p}: cannot read as a mesh ({type(exc).__name__}: {msg})") from None
    return Mesh(m.points[:, :3] if m.points.ndim == 2 and m.points.shape[1] > 3 else m.points,
                [(b.type, b.data) for b in m.cells], point_data=dict(m.point_data),
                cell_data={k: list(v) for k, v in m.cell_data.items()}, field=field, name=p)


def print_info(mesh: Mesh, as_json: bool = False) -> int:
    """``diaphane info`` for a mesh: cells by type, fields with their ranges, bounds."""
    import json
    d = mesh.describe()
    if as_json:
        print(json.dumps(d, indent=2))
        return 0
    print(mesh.name or "mesh")
    print(f"  points           {d['points']}")
    for kind, n in d["cells"].items():
        print(f"  {kind:<16} {n}")
    lo, hi = d["bounds"]
    print(f"  bounds           {', '.join(f'{a:g}..{b:g}' for a, b in zip(lo, hi))}")
    print("  fields")
    for name, f in d["fields"].items():
        comps = f", {f['components']} components (magnitude)" if f["components"] > 1 else ""
        rng = f"{f['range'][0]:g} .. {f['range'][1]:g}" if f["range"] else "no finite value"
        bad = f", {f['non_finite']} non-finite" if f["non_finite"] else ""
        mark = "  <- rendered" if name == d["field"] else ""
        print(f"    {name} ({f['where']}{comps}): {rng}{bad}{mark}")
    return 0
