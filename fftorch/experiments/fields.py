"""The final fields of a sweep folder: ``fields/MESH.GRAPH.RUN.npz``, written in parts as solve
calls finish (``fields/parts/``) and merged into one file per (mesh, graph, run) when the sweep is
complete.

Each file holds ``seeds [B]`` (int64, -1 for a seedless run), ``theta [B, N]`` (float32 angles),
``energy [B]`` (float64) and the singular cycles as triplets ``sing_row, sing_cycle, sing_index``
(int32, int32, int8 quarter turns), so figures can be redrawn without solving again.

A fields file that does not read in full or whose arrays do not fit together (:func:`read_fields`:
truncated, corrupted, foreign) holds no rows: :func:`repair_fields`, which a sweep calls when it
sets up its folder, warns (:class:`~fftorch.experiments.errors.SweepWarning`, naming the file) and
removes it, and the sweep solves its rows again and writes the file anew; :func:`load_fields`
refuses it in one line.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from fftorch._io import NPZ_ERRORS, NpzError, atomic_write, read_npz
from fftorch.experiments.config import SweepConfig
from fftorch.experiments.errors import SweepError, SweepWarning
from fftorch.experiments.plan import row_key
from fftorch.experiments.runs import RunSpec, parse_run

__all__ = ["field_keys", "field_values", "fields_path", "load_fields", "merge_fields", "read_fields", "repair_fields", "save_npz", "write_part"]

#: The arrays of a fields file.
FIELD_ARRAYS = ("seeds", "theta", "energy", "sing_row", "sing_cycle", "sing_index")

_PART_TAIL = re.compile(r"^(x|\d+)-\d+\.npz$")


def save_npz(path: Path, **arrays) -> None:
    """``np.savez_compressed`` to ``path``, atomically."""
    atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


def write_part(out: Path, mesh: str, graph, run: RunSpec, seeds: list, result) -> None:
    """Write the fields of one solve call to ``fields/parts/`` (merged by :func:`merge_fields`)."""
    import torch

    parts = out / "fields" / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    index = result.singularities.index.cpu()
    rows, cycles = torch.nonzero(index, as_tuple=True)
    first = "x" if seeds[0] is None else seeds[0]
    name = f"{mesh}.{graph.kind}.{run.slug}.{first}-{len(seeds)}.npz"
    save_npz(
        parts / name,
        seeds=np.array([-1 if s is None else s for s in seeds], dtype=np.int64),
        theta=result.theta.detach().cpu().numpy().astype(np.float32),
        energy=result.energy.double().cpu().numpy(),
        sing_row=rows.numpy().astype(np.int32),
        sing_cycle=cycles.numpy().astype(np.int32),
        sing_index=index[rows, cycles].numpy().astype(np.int8),
    )


def fields_path(out, mesh: str, graph: str, run) -> Path:
    """Where the merged fields of (mesh, graph, run) are."""
    run = run if isinstance(run, RunSpec) else parse_run(run)
    return Path(out) / "fields" / f"{mesh}.{graph}.{run.slug}.npz"


def read_fields(path) -> dict:
    """The arrays of a fields file (merged or part), read in full and checked to fit together;
    :class:`SweepError` ``"PATH: damaged fields file (reason)"`` otherwise."""
    try:
        f = read_npz(path, FIELD_ARRAYS)
    except NpzError as exc:
        raise SweepError(f"{path}: damaged fields file ({exc.reason})") from None
    b = f["seeds"].shape[0] if f["seeds"].ndim == 1 else -1
    n_sing = f["sing_row"].shape
    problem = (
        "seeds is not a vector" if b < 0
        else "theta is not [seeds, nodes]" if f["theta"].ndim != 2 or f["theta"].shape[0] != b
        else "energy is not one per seed" if f["energy"].shape != (b,)
        else "singular cycles of unequal lengths" if f["sing_row"].ndim != 1 or f["sing_cycle"].shape != n_sing or f["sing_index"].shape != n_sing
        else "singular cycle of no seed" if n_sing[0] and not 0 <= int(f["sing_row"].min()) <= int(f["sing_row"].max()) < b
        else None
    )
    if problem:
        raise SweepError(f"{path}: damaged fields file ({problem})")
    return f


def load_fields(out, mesh: str, graph: str, run) -> dict:
    """The fields of (mesh, graph, run) of a finished sweep: ``seeds [B]`` (-1: seedless),
    ``theta [B, N]`` float32, ``energy [B]``, and the singular cycles as triplets
    ``sing_row, sing_cycle, sing_index`` (quarter turns). A damaged file is a
    :class:`SweepError` naming it (running the sweep again solves its rows again)."""
    path = fields_path(out, mesh, graph, run)
    if not path.is_file():
        raise SweepError(f"{path}: no fields (run the sweep to completion first)")
    try:
        return read_fields(path)
    except SweepError as exc:
        raise SweepError(f"{exc}; run the sweep again to solve its rows again") from None


def _field_files(out: Path, config: SweepConfig):
    """``((mesh, graph, run), [merged file, then parts newest first])`` for every planned group,
    existing files only."""
    parts = _parts_by_group(out, config)
    for mesh in config.mesh_names:
        for kind in config.graphs:
            for run in config.runs:
                files = [fields_path(out, mesh, kind, run)] + parts.get((mesh, kind, run), [])
                yield (mesh, kind, run), [f for f in files if f.is_file()]


def repair_fields(out, config: SweepConfig) -> list[Path]:
    """Remove the fields files of ``out`` (merged and parts) that :func:`read_fields` refuses,
    each with a :class:`~fftorch.experiments.errors.SweepWarning` naming it: their rows count as
    not solved, so the sweep solves them again and writes the file anew. Returns the removed
    files. Call it only while holding the folder's lock (no other sweep writing)."""
    removed = []
    for _, files in _field_files(Path(out), config):
        for f in files:
            try:
                read_fields(f)
            except SweepError as exc:
                warnings.warn(f"{exc}; removed, its rows are solved again", SweepWarning, stacklevel=3)
                f.unlink()
                removed.append(f)
    return removed


def field_values(out, config: SweepConfig, group: tuple) -> dict:
    """``{seed: {(energy, singularity count), ...}}`` of every readable fields file of
    ``group = (mesh, graph, run)`` (seed -1: seedless): what rows of that group must agree with."""
    out = Path(out)
    mesh, kind, run = group
    run = run if isinstance(run, RunSpec) else parse_run(run)
    values = {}
    for (m, k, r), files in _field_files(out, config):
        if (m, k, r.text) != (mesh, kind, run.text):
            continue
        for path in files:
            try:
                f = read_fields(path)
            except SweepError:
                continue
            counts = np.bincount(f["sing_row"], minlength=len(f["seeds"]))
            for s, e, c in zip(f["seeds"].tolist(), f["energy"].tolist(), counts.tolist()):
                values.setdefault(int(s), set()).add((float(e), int(c)))
    return values


def _parts_by_group(out: Path, config: SweepConfig) -> dict:
    """Field parts of each planned (mesh, graph, run), newest first (mesh names may hold dots)."""
    parts_dir = out / "fields" / "parts"
    names = sorted(parts_dir.glob("*.npz")) if parts_dir.is_dir() else []
    groups = {}
    for mesh in config.mesh_names:
        for kind in config.graphs:
            for run in config.runs:
                prefix = f"{mesh}.{kind}.{run.slug}."
                hits = [p for p in names if p.name.startswith(prefix) and _PART_TAIL.match(p.name[len(prefix) :])]
                if hits:
                    groups[(mesh, kind, run)] = sorted(hits, key=lambda p: (-p.stat().st_mtime_ns, p.name))
    return groups


def _npz_seeds(path: Path) -> list:
    try:
        with np.load(path, allow_pickle=False) as z:
            return z["seeds"].tolist()
    except NPZ_ERRORS:
        return []  # unreadable: treated as absent (its rows are solved again)


def field_keys(out: Path, config: SweepConfig) -> set:
    """Row keys whose fields are in the folder (merged files or parts)."""
    keys = set()
    for (mesh, kind, run), files in _field_files(Path(out), config):
        for f in files:
            keys.update(row_key(mesh, kind, run, None if s < 0 else s) for s in _npz_seeds(f))
    return keys


def merge_fields(out: Path, config: SweepConfig) -> None:
    """Merge the parts of every complete (mesh, graph, run) into its file, in seed order; parts of
    an incomplete one are kept. Safe to call again after a crash inside it."""
    out = Path(out)
    parts = _parts_by_group(out, config)
    for mesh in config.mesh_names:
        for kind in config.graphs:
            for run in config.runs:
                target = fields_path(out, mesh, kind, run)
                files = parts.get((mesh, kind, run), [])
                if not files:
                    continue
                wanted = [-1] if not run.seeded else list(config.seed_range())
                if target.exists() and set(_npz_seeds(target)) >= set(wanted):
                    for p in files:  # a merge interrupted after its rename: only clean up
                        p.unlink()
                    continue
                chunks = {}
                for p in files:  # newest first: the solve whose rows were written last
                    try:
                        z = read_fields(p)  # every member read once
                    except SweepError as exc:
                        warnings.warn(f"{exc}; not merged (running the sweep again solves its rows again)", SweepWarning, stacklevel=2)
                        continue
                    seeds, theta, energy = z["seeds"].tolist(), z["theta"], z["energy"]
                    row, cycle, index = z["sing_row"], z["sing_cycle"], z["sing_index"]
                    order = np.argsort(row, kind="stable")
                    bounds = np.searchsorted(row[order], np.arange(len(seeds) + 1))
                    for k, s in enumerate(seeds):
                        if s not in chunks:
                            own = order[bounds[k] : bounds[k + 1]]
                            chunks[s] = (theta[k], energy[k], cycle[own], index[own])
                if any(s not in chunks for s in wanted):
                    continue  # incomplete: keep the parts
                sing_row = np.concatenate([np.full(len(chunks[s][2]), k, dtype=np.int32) for k, s in enumerate(wanted)])
                save_npz(
                    target,
                    seeds=np.array(wanted, dtype=np.int64),
                    theta=np.stack([chunks[s][0] for s in wanted]),
                    energy=np.array([chunks[s][1] for s in wanted]),
                    sing_row=sing_row,
                    sing_cycle=np.concatenate([chunks[s][2] for s in wanted]).astype(np.int32),
                    sing_index=np.concatenate([chunks[s][3] for s in wanted]).astype(np.int8),
                )
                for p in files:
                    p.unlink()
    parts_dir = out / "fields" / "parts"
    if parts_dir.is_dir() and not any(parts_dir.iterdir()):
        parts_dir.rmdir()
