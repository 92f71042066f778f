"""Unstructured meshes: reading (meshio), splitting into tetrahedra, and cell
projection in visibility order (the Rust core's ``mesh`` module), the
``projection`` row of the backend table.

>>> mesh = diaphane.open_mesh("flow.vtu", field="p")                 # doctest: +SKIP
>>> img = diaphane.render(mesh, diaphane.Camera.fit(mesh), width=512, height=512)  # doctest: +SKIP
"""

from .io import MESH_EXTENSIONS, is_mesh_path, open_mesh, print_info
from .mesh import Mesh
from .render import kuhn_tetrahedra, project_partial, thread_profile, volume_as_mesh

__all__ = ["MESH_EXTENSIONS", "Mesh", "is_mesh_path", "kuhn_tetrahedra", "open_mesh", "print_info",
           "project_partial", "thread_profile", "volume_as_mesh"]
