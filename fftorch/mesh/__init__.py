"""Triangle meshes: reading, validation, generation of the shipped models."""

from fftorch.mesh.validate import Mesh, MeshError, load_mesh, mesh_from_arrays, subdivide

__all__ = ["Mesh", "MeshError", "load_mesh", "mesh_from_arrays", "subdivide"]
