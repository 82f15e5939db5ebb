"""Triangle meshes, planar or curved, one job per module (``docs/conventions.md`` and
``docs/surfaces.md`` have the conventions).

* :mod:`fftorch.mesh.validate`: the :class:`Mesh` record and its one validator,
  :func:`mesh_from_arrays`, with the primitives it uses (areas, angles, boundary loops, components,
  boundary crossings).
* :mod:`fftorch.mesh.surface`: curved surfaces: their checks, and the frames, transport and
  curvature of both graphs.
* :mod:`fftorch.mesh.surface_models`: the shipped surfaces (sphere, torus, genus 2, bumps, tube).
* :mod:`fftorch.mesh.io`: reading files (:func:`load_mesh`, :func:`read_obj`) and writing OBJ.
* :mod:`fftorch.mesh.outlines`: the outlines of the shipped models (ring, rocker, duck, disk).
* :mod:`fftorch.mesh.generate`: meshing an outline (:func:`generate_mesh`), and :func:`subdivide`.
"""

from fftorch.mesh.generate import (
    DEFAULT_EDGE_LENGTHS,
    RESOLUTIONS,
    MeshGenerationError,
    default_mesh,
    generate_mesh,
    mesh_outline,
    mesh_stats,
    subdivide,
)
from fftorch.mesh.io import load_mesh, read_obj, write_obj
from fftorch.mesh.outlines import DOMAIN_SHAPES, EXTRA_SHAPES, SHAPES, outline, sharp_corners
from fftorch.mesh.validate import (
    Mesh,
    MeshError,
    boundary_loops,
    corner_angles,
    mesh_from_arrays,
    signed_areas,
)

__all__ = [
    "Mesh",
    "MeshError",
    "load_mesh",
    "read_obj",
    "write_obj",
    "mesh_from_arrays",
    "signed_areas",
    "corner_angles",
    "boundary_loops",
    "subdivide",
    "SHAPES",
    "EXTRA_SHAPES",
    "DOMAIN_SHAPES",
    "RESOLUTIONS",
    "DEFAULT_EDGE_LENGTHS",
    "outline",
    "sharp_corners",
    "generate_mesh",
    "default_mesh",
    "mesh_outline",
    "mesh_stats",
    "MeshGenerationError",
]
