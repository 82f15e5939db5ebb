"""A sweep cut into independent work units, in a fixed order (:func:`plan`), and the row keys
that say which rows are done (:func:`row_key`, :func:`pending`).

A run that does not apply to a mesh is not planned: the advancing fronts (``front``,
``front-seq``) grow from the boundary, and a closed surface has none (:func:`front_applies`)."""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

from fftorch.experiments.config import SweepConfig
from fftorch.experiments.runs import RunSpec

__all__ = ["UNIT_SEEDS", "WorkUnit", "pending", "plan", "row_key"]

#: Seeds per work unit for per-seed methods: the grain a distributed runner splits (rows do not
#: depend on it).
UNIT_SEEDS = 64


@dataclass(frozen=True)
class WorkUnit:
    """One independent piece of a sweep: a run of one graph of one mesh on a block of seeds.

    ``seeds`` is ``(None,)`` for a run that does not depend on the seed.
    """

    index: int
    mesh: str
    graph: str
    run: RunSpec
    seeds: tuple

    def keys(self) -> list[tuple]:
        return [row_key(self.mesh, self.graph, self.run, s) for s in self.seeds]


def row_key(mesh: str, graph: str, run: RunSpec, seed) -> tuple:
    """``(mesh, graph, method label, init or "", seed text or "")``: what identifies a row."""
    return (mesh, graph, run.label, run.init or "", "" if seed is None else str(seed))


FRONT_INITS = ("front", "front-seq")


def front_applies(path: str) -> bool:
    """Whether the mesh file at ``path`` has a boundary for a front to grow from (False for a
    closed surface); read once per file version (path, size, modification time)."""
    try:
        st = os.stat(path)
        return _has_boundary(os.fspath(path), st.st_size, st.st_mtime_ns)
    except (OSError, ValueError):  # unreadable or invalid: the sweep's own validation says why
        return True


@functools.lru_cache(maxsize=256)
def _has_boundary(path: str, size: int, mtime: int) -> bool:
    """A half-edge without its twin, on the faces as read (an OBJ file is only parsed: the
    sweep validates every mesh itself; the other formats are loaded)."""
    from fftorch.mesh import boundary_loops, load_mesh
    from fftorch.mesh.io import read_obj

    if path.lower().endswith(".obj"):
        vertices, faces = read_obj(path)
    else:
        mesh = load_mesh(path)
        vertices, faces = mesh.vertices, mesh.faces
    return len(boundary_loops(faces, len(vertices))[0]) > 0


def plan(config: SweepConfig) -> list[WorkUnit]:
    """Work units in their fixed order: mesh, graph, run, then blocks of seeds.

    Seeded runs are cut into blocks of :data:`UNIT_SEEDS` seeds (``torch-lbfgs``: of ``stack``
    seeds, its coupling group). Front runs are left out on closed surfaces (:func:`front_applies`).
    """
    units = []
    seeds = list(config.seed_range())
    paths = dict(zip(config.mesh_names, config.meshes))
    for mesh in config.mesh_names:
        for kind in config.graphs:
            for run in config.runs:
                if run.init in FRONT_INITS and not front_applies(paths[mesh]):
                    continue
                if not run.seeded:
                    blocks = [(None,)]
                else:
                    size = run.stack if run.method == "torch-lbfgs" else UNIT_SEEDS
                    blocks = [tuple(seeds[k : k + size]) for k in range(0, len(seeds), size)]
                for block in blocks:
                    units.append(WorkUnit(len(units), mesh, kind, run, block))
    return units


def pending(units, complete: set) -> list[tuple[WorkUnit, list[int | None]]]:
    """``(unit, its seeds without a complete row)`` for each unit that still has some."""
    todo = [(u, [s for s, k in zip(u.seeds, u.keys()) if k not in complete]) for u in units]
    return [(u, missing) for u, missing in todo if missing]
