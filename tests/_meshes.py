"""Mesh files and small synthetic meshes for tests.

Files: ``SHIPPED_FILES``, the shipped models (always there: package data), and
``shared_files()``, the meshes of ``../shared/meshes`` when that folder exists and
``FFTORCH_NO_SHARED`` is not ``1`` (an extra layer; a plain clone has none). ``mesh_files()`` gives
both, as pytest parameters with the file name as id. The synthetic meshes below are built
independently of the package's own generators.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import Delaunay

import fftorch
from fftorch.data import model_path, shipped_models
from fftorch.mesh import mesh_from_arrays

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
SHIPPED_FILES = [Path(model_path(name)) for name in shipped_models()]
assert SHIPPED_FILES, "no shipped models found (fftorch/data/meshes)"


def shared_available() -> bool:
    """Whether ``../shared/meshes`` is there and not switched off by ``FFTORCH_NO_SHARED=1``."""
    return SHARED_MESHES.is_dir() and os.environ.get("FFTORCH_NO_SHARED") != "1"


def shared_files(suffixes=(".obj", ".off")) -> list[Path]:
    """The mesh files of ``../shared/meshes`` (sorted by suffix, then name), or [] without it."""
    if not shared_available():
        return []
    return [p for s in suffixes for p in sorted(SHARED_MESHES.glob(f"*{s}"))]


def mesh_files(suffixes=(".obj", ".off")) -> list:
    """pytest parameters: every shipped model, then every ../shared mesh (when present)."""
    files = [p for p in SHIPPED_FILES if p.suffix in suffixes] + shared_files(suffixes)
    return [pytest.param(p, id=("shared/" if p.parent == SHARED_MESHES else "") + p.name) for p in files]


def duck_files() -> list:
    """pytest parameters: the shipped ``duck_coarse.obj``, then ``../shared``'s ``duck.obj`` (when present)."""
    return [p for p in mesh_files((".obj",)) if p.id in ("duck_coarse.obj", "shared/duck.obj")]


def grid(nx: int = 4, ny: int = 4) -> fftorch.Mesh:
    """Unit square split into ``nx * ny`` cells, two triangles each (some clockwise on purpose)."""
    xs, ys = np.meshgrid(np.linspace(0, 1, nx + 1), np.linspace(0, 1, ny + 1), indexing="xy")
    v = np.stack([xs.ravel(), ys.ravel()], axis=1)
    idx = np.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
    faces = []
    for r in range(ny):
        for c in range(nx):
            a, b, d, e = idx[r, c], idx[r, c + 1], idx[r + 1, c], idx[r + 1, c + 1]
            faces += [[a, b, e], [a, d, e]]  # the second one is clockwise
    return mesh_from_arrays(v, np.array(faces), source="grid")


def fan(k: int = 6) -> fftorch.Mesh:
    """One interior vertex (index 0) surrounded by ``k`` triangles."""
    ang = 2 * math.pi * np.arange(k) / k
    v = np.concatenate([[[0.0, 0.0]], np.stack([np.cos(ang), np.sin(ang)], axis=1)])
    faces = [[0, 1 + t, 1 + (t + 1) % k] for t in range(k)]
    return mesh_from_arrays(v, np.array(faces), source="fan")


def _rings(radii, spacing):
    pts = []
    for r in radii:
        n = max(6, int(round(2 * math.pi * r / spacing))) if r > 0 else 1
        a = 2 * math.pi * (np.arange(n) + 0.5 * (len(pts) % 2)) / n
        pts.append(np.stack([r * np.cos(a), r * np.sin(a)], axis=1) if r > 0 else np.zeros((1, 2)))
    return np.concatenate(pts)


def disk(n_rings: int = 8) -> fftorch.Mesh:
    """Unit disk: concentric rings of points, Delaunay triangulated (convex, so the hull is the disk)."""
    h = 1.0 / n_rings
    p = _rings(np.linspace(0, 1, n_rings + 1), h)
    tri = Delaunay(p).simplices
    return mesh_from_arrays(p, tri, source="disk")


def annulus(n_rings: int = 6, r_in: float = 0.5) -> fftorch.Mesh:
    """Annulus ``r_in <= r <= 1``: Delaunay of ring points, triangles inside the hole removed."""
    h = (1 - r_in) / n_rings
    p = _rings(np.linspace(r_in, 1, n_rings + 1), h)
    tri = Delaunay(p).simplices
    c = p[tri].mean(axis=1)
    keep = np.hypot(c[:, 0], c[:, 1]) > r_in
    return mesh_from_arrays(p, tri[keep], source="annulus")


def random_graph(rng, min_nodes: int, max_nodes: int, edges_per_node: int, min_edges: int = 0):
    """A random multigraph: ``(n, i, j)`` with ``n`` in [min_nodes, max_nodes) and up to
    ``edges_per_node * n`` edges ``i - j`` (loops and repeats possible)."""
    n = int(rng.integers(min_nodes, max_nodes))
    e = int(rng.integers(min_edges, edges_per_node * n))
    return n, rng.integers(0, n, e), rng.integers(0, n, e)
