"""Seed sweeps: many (mesh, graph, run, seed) solves, written as rows, resumable and deterministic.

A sweep is a :class:`~fftorch.experiments.config.SweepConfig` (meshes, graphs, runs, seeds) cut
into work units in a fixed order (:func:`~fftorch.experiments.plan.plan`). :func:`sweep` solves
the units and yields one row per (mesh, graph, method, init, seed); with an output folder
(:mod:`fftorch.experiments.folder`) it also writes

* ``runs.csv``: the rows (:mod:`fftorch.experiments.rows`, which documents every column),
  appended and fsync'ed as each batch finishes, so a crash or ``kill -9`` loses at most the batch
  in flight; the same call again solves only the missing rows; when the sweep is complete the
  file is rewritten in plan order;
* ``config.json``: the configuration (refused if it differs from the one in an existing folder),
  the commands that ran, versions and devices;
* ``fields/MESH.GRAPH.RUN.npz``: the final fields (:mod:`fftorch.experiments.fields`).

One sweep at a time uses a folder: it holds the folder's lock (``.lock``,
:class:`~fftorch.experiments.folder.FolderLock`) from its setup to its final rewrite, and a second
sweep of the folder stops at once with :class:`FolderInUseError`, writing nothing. Damaged files
are repaired as :mod:`fftorch.experiments.folder` describes (a fields file or mesh copy that does
not read is written again; duplicate rows are decided by their fields).

Runs are ``METHOD[key=value,...]:INIT`` (:mod:`fftorch.experiments.runs`). Rows do not depend
on ``batch``: the batched L-BFGS gives every seed the run it has alone, and ``torch-lbfgs`` stacks
seeds in fixed groups of ``stack`` consecutive seeds (a property of the run, not of the batch),
because stacking couples them.

The backend of the runs whose method has a native implementation (``lbfgs``, ``gd``, ``adam``,
``smooth``, ``newton``) is chosen per call (``backend``: ``auto``, ``torch`` or ``native``), not by the
configuration: both backends run the same algorithm and differ by rounding only, each row records the one it used (its ``backend`` column), and a folder started
with one backend may be resumed with the other.

The other modules' public names are importable from here too (``SweepConfig``, ``parse_run``,
``plan``, ``read_rows``, ``load_fields``, ``config_from_folder``, ...).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Iterable, Iterator

import torch

from fftorch.experiments.config import MAX_SEEDS, SweepConfig
from fftorch.experiments.errors import FolderInUseError, SweepError, SweepWarning
from fftorch.experiments.fields import field_keys, fields_path, load_fields, write_part
from fftorch.experiments.folder import FolderLock, complete_keys, config_from_folder, finalize, load_config, load_mesh_copy, open_folder, prepare_folder
from fftorch.experiments.plan import UNIT_SEEDS, WorkUnit, pending, plan, row_key
from fftorch.experiments.rows import COLUMNS, PART_GLOB, RowFile, done_keys, read_rows, result_rows
from fftorch.experiments.runs import DEFAULT_STACK, METHOD_PARAMS, OPTION_KEYS, RunSpec, parse_run
from fftorch.solvers.base import LBFGSOptions

__all__ = [
    "BACKENDS",
    "COLUMNS",
    "DEFAULT_STACK",
    "FolderInUseError",
    "FolderLock",
    "MAX_SEEDS",
    "METHOD_PARAMS",
    "OPTION_KEYS",
    "PART_GLOB",
    "UNIT_SEEDS",
    "RunSpec",
    "SweepConfig",
    "SweepError",
    "SweepWarning",
    "WorkUnit",
    "check_backend",
    "complete_keys",
    "config_from_folder",
    "done_keys",
    "fields_path",
    "finalize",
    "load_config",
    "load_fields",
    "load_mesh_copy",
    "open_folder",
    "parse_run",
    "pending",
    "plan",
    "prepare_folder",
    "read_rows",
    "row_key",
    "sweep",
]

#: Choices of :func:`sweep`'s ``backend`` (that of the ``lbfgs``, ``gd``, ``adam``, ``smooth`` and ``newton`` runs).
BACKENDS = ("auto", "torch", "native")


def sweep(
    config: SweepConfig,
    out=None,
    *,
    batch: int = 64,
    device="cpu",
    backend: str = "auto",
    progress: bool = False,
    units: Iterable[int] | None = None,
    rows_file: str | None = None,
    finish: bool = True,
    setup: bool = True,
) -> Iterator[dict]:
    """Run the sweep and yield its new rows (dicts with :data:`COLUMNS`) as batches finish.

    Args:
        config: what to compute.
        out: output folder (created), or None to only yield rows. With a folder, rows already in
            ``runs.csv`` are not solved again (resume), and a folder holding another
            configuration is refused with :class:`SweepError`. The sweep holds the folder's lock
            from its setup to its :func:`finalize` (:class:`FolderLock`): a folder another sweep
            is using is refused with :class:`FolderInUseError` before anything is written.
        batch: seeds per solve call (rows do not depend on it).
        device: where to solve; its type must match ``config.device_type``.
        backend: the backend of the runs whose method has a choice (``lbfgs``, ``gd``, ``adam``, ``smooth``, ``newton``; :data:`BACKENDS`),
            passed to :func:`fftorch.solvers.dispatch.solve`: ``auto`` takes the native C backend
            where it applies and runs (CPU, float64/float32), else torch; ``torch``; ``native``
            (an error where it cannot run). Each row records the backend that ran. ``native``
            is checked (its library built if needed) before the folder is touched
            (:func:`check_backend`); for ``auto`` nothing about the backend is looked up before
            the first such solve.
        progress: a tqdm bar over the sweep's rows.
        units: only these work-unit indices (:func:`plan`); default all.
        rows_file: file name of the rows inside ``out``: ``runs.csv`` (default) or a part
            ``runs.part-NAME.csv`` (:data:`PART_GLOB`), merged by :func:`finalize`.
        finish: call :func:`finalize` when every row of the plan is in ``out``.
        setup: take the folder's lock, check and record the configuration in ``out``
            (:func:`open_folder`); a distributed runner does it once, on rank 0, which holds the
            lock for every rank, and passes False on every rank.
    """
    from fftorch.graph import build_graph
    from fftorch.mesh import load_mesh

    if batch < 1:
        raise SweepError(f"batch must be >= 1, got {batch}")
    if backend not in BACKENDS:
        raise SweepError(f'invalid backend "{backend}", expected one of {", ".join(BACKENDS)}')
    device = torch.device(device)
    if device.type != config.device_type:
        raise SweepError(f"device {device} does not match the configuration's device type {config.device_type}")
    rows_file = rows_file or "runs.csv"
    if rows_file != "runs.csv" and not Path(rows_file).match(PART_GLOB):
        raise SweepError(f'rows_file "{rows_file}" must be runs.csv or match {PART_GLOB}')
    dtype = getattr(torch, config.dtype)
    all_units = plan(config)
    chosen = all_units if units is None else [all_units[i] for i in sorted(set(units))]
    paths = dict(zip(config.mesh_names, config.meshes))
    meshes = {name: load_mesh(paths[name]) for name in dict.fromkeys(u.mesh for u in chosen)}  # validate first
    check_backend(config, backend, device)  # before the folder is touched
    done, complete = set(), set()
    lock = None
    if out is not None:
        out = Path(out)
        if setup:
            lock = open_folder(config, out, device=device, batch=batch, backend=backend, meshes=meshes)
    writer, bar = None, None
    graph_key, graph = None, None  # one graph in memory at a time
    try:
        if out is not None:
            done = done_keys(out)
            complete = done & field_keys(out, config)
        todo = pending(chosen, complete)
        total = sum(len(u.seeds) for u in chosen)
        if out is not None:
            writer = RowFile(out / rows_file)  # closed below, whatever happens after it opens
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=total, initial=total - sum(len(m) for _, m in todo), unit="row", desc="sweep", dynamic_ncols=True)
        for key, group in _groups(todo):
            mesh_name, kind = key[0], key[1]
            if graph_key != (mesh_name, kind):
                graph_key, graph = (mesh_name, kind), None
                graph = build_graph(meshes[mesh_name], kind, dtype=dtype, device=device)
            run = group[0][0].run
            asked = backend if run.has_backend else "auto"  # the other methods have no choice
            for seeds in _calls(group, batch, run):
                if bar is not None:
                    bar.set_postfix_str(f"{mesh_name} {kind} {run.text}")
                t0 = time.perf_counter()
                result = _solve_seeds(graph, run, seeds, config.options, asked)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                seconds = time.perf_counter() - t0
                keys = [row_key(mesh_name, kind, run, s) for s in seeds]  # the rows' keys, in order
                used = result.backend or ""  # what ran: "native" or "torch" where the method has a choice, else None
                rows = [r for k, r in zip(keys, result_rows(result, mesh_name, graph, run, seeds, seconds, used)) if k not in done]
                solved = [k for k in keys if k not in complete]
                done.update(keys)
                complete.update(keys)
                if out is not None:
                    write_part(out, mesh_name, graph, run, seeds, result)  # fields first: rows imply fields
                    writer.append(rows)
                if bar is not None:
                    bar.update(len(solved))
                yield from rows
        if bar is not None:
            bar.close()
            bar = None
        if writer is not None:
            writer.close()
            writer = None
        if out is not None and finish and units is None:
            finalize(out, config)  # still under the lock
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        if lock is not None:
            lock.release()


def check_backend(config: SweepConfig, backend: str, device="cpu") -> None:
    """Where ``backend`` is ``"native"`` and a run of ``config`` has a backend choice, check that
    the native backend can run on ``device`` and that its library is there, building it if needed
    (an explicit request may build): :class:`SweepError` with the reason when it cannot run.
    :func:`sweep` (and each rank of a distributed sweep) calls it before anything is written.
    Nothing is looked up for ``"auto"`` or ``"torch"``, nor when no run has a choice."""
    if backend != "native" or not any(r.has_backend for r in config.runs):
        return
    device = torch.device(device)
    if device.type != "cpu":
        raise SweepError(f'backend "native" runs on the CPU, the sweep is on {device} (use backend "torch" or "auto")')
    from fftorch.solvers import native

    try:
        native.ensure_built()
    except RuntimeError as exc:
        raise SweepError(f'backend "native" is not available: {exc}') from None


def _groups(todo):
    """Consecutive units of one (mesh, graph, run), with their missing seeds."""
    group, key = [], None
    for unit, missing in todo:
        k = (unit.mesh, unit.graph, unit.run.text)
        if k != key and group:
            yield key, group
            group = []
        key = k
        group.append((unit, missing))
    if group:
        yield key, group


def _calls(group, batch: int, run: RunSpec):
    """Seed lists of the solve calls for a group: ``batch`` missing seeds at a time, except for a
    stacked ``torch-lbfgs`` whose whole stack (unit) is solved together."""
    if run.method == "torch-lbfgs" and run.seeded:
        for unit, _ in group:
            yield list(unit.seeds)  # the whole coupling group; rows already written are dropped
        return
    seeds = [s for _, missing in group for s in missing]
    for k in range(0, len(seeds), batch):
        yield seeds[k : k + batch]


# ----------------------------------------------------------------------------------------------
# solving (the solvers layer's part of this module)


def _solve_seeds(graph, run: RunSpec, seeds: list, options: LBFGSOptions, backend: str):
    """One :func:`fftorch.solvers.dispatch.solve` call for ``seeds`` (``[None]`` for a seedless run,
    solved as seed 0): the run's method, start, options and parameters; ``backend`` for a method
    with a backend choice (``"auto"`` for the others)."""
    from fftorch.solvers.dispatch import solve

    values = [0 if s is None else s for s in seeds]
    return solve(graph, run.method, run.init, values, run.options(options), backend=backend, **run.optimizer_params())
