#!/usr/bin/env python
"""Regenerate the shipped model meshes ``meshes/{name}_{coarse,fine}.obj`` (models, domains, surfaces).

Thin wrapper around :mod:`fftorch.mesh`: each mesh is :func:`fftorch.mesh.default_mesh`
(``generate_mesh`` with ``DEFAULT_EDGE_LENGTHS``, which holds the domains' too), written
with :func:`fftorch.mesh.write_obj`.
Prints, per file, the vertex and face counts, the minimum angle, the number of boundary loops
and the generation time. The output is deterministic, so rerunning it leaves the files unchanged.

The surfaces (:mod:`fftorch.mesh.surface_models`) come from trimesh and pymeshlab; their loops
column counts boundary loops too (0 on the closed ones).

Usage: python scripts/make_meshes.py [--out DIR] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir))

from fftorch import mesh  # noqa: E402
from fftorch.mesh.outlines import DOMAIN_SHAPES  # noqa: E402
from fftorch.mesh.surface_models import SURFACE_SHAPES, surface_mesh  # noqa: E402

DEFAULT_OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "meshes")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=DEFAULT_OUT, help="output directory (default: the repo's meshes/)")
    parser.add_argument("--only", nargs="+", choices=mesh.SHAPES + DOMAIN_SHAPES + SURFACE_SHAPES, help="regenerate only these shapes")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    print(f"{'file':<22}{'h':>8}{'V':>7}{'F':>7}{'min angle':>11}{'loops':>7}{'time s':>8}{'KB':>7}")
    for name in args.only or mesh.SHAPES + DOMAIN_SHAPES + SURFACE_SHAPES:
        for resolution in mesh.RESOLUTIONS:
            start = time.perf_counter()
            if name in SURFACE_SHAPES:
                h = float("nan")
                vertices, faces = surface_mesh(name, resolution)
                stats = _surface_stats(vertices, faces)
            else:
                h = mesh.DEFAULT_EDGE_LENGTHS[name][resolution]  # the domains' too
                vertices, faces = mesh.default_mesh(name, resolution)
                stats = mesh.mesh_stats(vertices, faces)
            elapsed = time.perf_counter() - start
            path = os.path.join(args.out, f"{name}_{resolution}.obj")
            mesh.write_obj(path, vertices, faces)
            print(f"{os.path.basename(path):<22}{h:>8.4g}"
                  f"{stats['n_vertices']:>7}{stats['n_faces']:>7}{stats['min_angle_deg']:>11.2f}"
                  f"{stats['n_boundary_loops']:>7}{elapsed:>8.2f}{os.path.getsize(path) / 1024:>7.0f}")
    return 0


def _surface_stats(vertices, faces) -> dict:
    import numpy as np

    m = mesh.mesh_from_arrays(vertices, faces, surface=True)
    angles = mesh.corner_angles(m.vertices, m.faces)
    return dict(n_vertices=m.n_vertices, n_faces=m.n_faces, min_angle_deg=float(np.degrees(angles.min())),
                n_boundary_loops=len(mesh.boundary_loops(m.faces, m.n_vertices, m.vertices)[2]))


if __name__ == "__main__":
    sys.exit(main())
