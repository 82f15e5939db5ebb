"""The shipped surfaces: generated curved triangle meshes (``meshes/{name}_{coarse,fine}.obj``).

=========  =========================================================  ========  =====
name       surface                                                     boundary  chi
=========  =========================================================  ========  =====
sphere     unit icosphere (trimesh), subdivided 2 or 3 times           none      2
torus      torus of radii 1 and 0.4 (trimesh), 24 x 10 or 48 x 20      none      0
genus2     the implicit double torus ``(x (x-1)^2 (x-2) + y^2)^2 +     none      -2
           z^2 = 0.02`` (pymeshlab's marching cubes, then its
           isotropic remeshing)
bumps      the unit disk (fftorch's own planar mesh of it) lifted by   1 loop    1
           two Gaussian bumps, one up and one down
tube       a bulging tube of height 1.5 (rings of vertices, every      2 loops   0
           other ring turned by half a step)
=========  =========================================================  ========  =====

Every construction is deterministic: ``scripts/make_meshes.py --surfaces`` rewrites the same
files. ``chi`` is the Euler characteristic, the index sum of every cross field on a closed
surface (Poincare-Hopf; ``docs/surfaces.md``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["SURFACE_SHAPES", "surface_mesh", "EULER"]

#: The shipped surfaces, in the order of the table above.
SURFACE_SHAPES = ("sphere", "torus", "genus2", "bumps", "tube")

#: Euler characteristic of each shipped surface.
EULER = {"sphere": 2, "torus": 0, "genus2": -2, "bumps": 1, "tube": 0}

_RESOLUTIONS = ("coarse", "fine")


def surface_mesh(name: str, resolution: str) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices float64 [V, 3], faces int64 [F, 3])`` of a shipped surface (consistently
    oriented, outward normals on the closed ones)."""
    if name not in SURFACE_SHAPES:
        raise ValueError(f"unknown surface {name!r}; valid surfaces: {', '.join(SURFACE_SHAPES)}")
    if resolution not in _RESOLUTIONS:
        raise ValueError(f"unknown resolution {resolution!r}; valid resolutions: {', '.join(_RESOLUTIONS)}")
    fine = resolution == "fine"
    v, f = _BUILDERS[name](fine)
    return np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64)


def _sphere(fine: bool):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3 if fine else 2)
    return s.vertices, s.faces


def _torus(fine: bool):
    import trimesh

    n = 2 if fine else 1
    t = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=24 * n, minor_sections=10 * n)
    return t.vertices, t.faces


def _genus2(fine: bool):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    expr = "(x*(x-1)*(x-1)*(x-2)+y*y)*(x*(x-1)*(x-1)*(x-2)+y*y)+z*z-0.02"
    ms.create_implicit_surface(expr=expr, voxelsize=0.03 if fine else 0.05, minx=-0.6, maxx=2.6, miny=-1.2, maxy=1.2, minz=-0.5, maxz=0.5)
    absolute = getattr(pymeshlab, "PureValue", None) or getattr(pymeshlab, "AbsoluteValue")
    percentage = getattr(pymeshlab, "PercentageValue", None) or getattr(pymeshlab, "Percentage")
    # every parameter given: pymeshlab remembers the last values used by any caller
    ms.meshing_merge_close_vertices(threshold=percentage(0.01))
    ms.meshing_isotropic_explicit_remeshing(
        iterations=10, adaptive=False, selectedonly=False, targetlen=absolute(0.06 if fine else 0.11), featuredeg=30.0,
        checksurfdist=True, maxsurfdist=percentage(1.0), splitflag=True, collapseflag=True, swapflag=True, smoothflag=True,
        reprojectflag=True)
    m = ms.current_mesh()
    v, f = np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(), dtype=np.int64)
    return _outward(v, f)


def _bumps(fine: bool):
    from fftorch.mesh.generate import generate_mesh

    xy, f = generate_mesh("disk", 0.07 if fine else 0.14)
    x, y = xy[:, 0], xy[:, 1]
    z = 0.35 * np.exp(-((x - 0.35) ** 2 + y**2) / 0.08) - 0.25 * np.exp(-((x + 0.3) ** 2 + (y - 0.25) ** 2) / 0.06)
    return np.stack([x, y, z], axis=1), f


def _tube(fine: bool):
    n, rings = (48, 31) if fine else (24, 16)
    k = np.arange(n)
    t = np.linspace(0.0, 1.0, rings)
    phi = 2 * np.pi * (k[None, :] + 0.5 * (np.arange(rings)[:, None] % 2)) / n  # [rings, n]
    radius = 0.5 + 0.15 * np.sin(np.pi * t)[:, None]
    v = np.stack([radius * np.cos(phi), radius * np.sin(phi), np.broadcast_to(1.5 * t[:, None], phi.shape)], axis=-1).reshape(-1, 3)
    r = np.arange(rings - 1)[:, None]
    a = r * n + k[None, :]
    b = r * n + (k[None, :] + 1) % n
    c = (r + 1) * n + k[None, :]
    d = (r + 1) * n + (k[None, :] + 1) % n
    even = (r % 2 == 0)
    # even rings: the upper ring sits half a step ahead; odd rings: behind
    t1 = np.where(even[..., None], np.stack([a, b, c], -1), np.stack([a, b, d], -1))
    t2 = np.where(even[..., None], np.stack([b, d, c], -1), np.stack([a, d, c], -1))
    f = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)])
    return _outward(v, f)


def _outward(v: np.ndarray, f: np.ndarray):
    """Faces turned so that the normals point away from the centroid on average (outward on the
    closed surfaces and on the tube)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    centre = (a + b + c) / 3 - v.mean(axis=0)
    centre[:, 2] = np.where(np.ptp(v[:, 2]) > 1.4, 0.0, centre[:, 2])  # the tube: radial only
    if float((n * centre).sum()) < 0:
        f = f[:, [0, 2, 1]]
    return v, f


_BUILDERS = {"sphere": _sphere, "torus": _torus, "genus2": _genus2, "bumps": _bumps, "tube": _tube}
