"""A sweep cut into independent work units, in a fixed order (:func:`plan`), and the row keys
that say which rows are done (:func:`row_key`, :func:`pending`)."""

from __future__ import annotations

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


def plan(config: SweepConfig) -> list[WorkUnit]:
    """Work units in their fixed order: mesh, graph, run, then blocks of seeds.

    Seeded runs are cut into blocks of :data:`UNIT_SEEDS` seeds (``torch-lbfgs``: of ``stack``
    seeds, its coupling group).
    """
    units = []
    seeds = list(config.seed_range())
    for mesh in config.mesh_names:
        for kind in config.graphs:
            for run in config.runs:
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
