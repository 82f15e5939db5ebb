"""Seed sweeps: many (mesh, graph, run, seed) solves, written as rows, resumable and deterministic.

A sweep is a :class:`SweepConfig` (meshes, graph kinds, runs, seeds) cut into :class:`WorkUnit`\\ s
in a fixed order (:func:`plan`). :func:`sweep` solves the units and yields one row per
(mesh, graph, method, init, seed); with an output folder it also writes

* ``runs.csv``: the rows (:data:`COLUMNS`), appended and fsync'ed as each batch finishes, so a
  crash or ``kill -9`` loses at most the batch in flight; the same call again solves only the
  missing rows; when the sweep is complete the file is rewritten in plan order;
* ``config.json``: the configuration (refused if it differs from the one in an existing folder),
  the commands that ran, versions and devices;
* ``fields/MESH.GRAPH.RUN.npz``: the final fields (float32 angles, exact singular cycles), one file
  per (mesh, graph, run), so figures can be redrawn without solving again.

Runs are ``METHOD[key=value,...]:INIT`` (:func:`parse_run`): ``dedicated``, ``lbfgs:random``,
``lbfgs[m=5]:front``, ``torch-lbfgs[stack=16]:random``... A run whose result does not depend on the
seed (``dedicated``, and any start but ``random``) is solved once and gives one row with an empty
seed. Rows do not depend on ``batch``: the batched L-BFGS gives every seed the run it has alone,
and ``torch-lbfgs`` stacks seeds in fixed groups of ``stack`` consecutive seeds (a property of the
run, not of the batch), because stacking couples them.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import re
import sys
import time
import warnings
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import torch

from fftorch._io import atomic_text, atomic_write
from fftorch.solvers.base import LBFGSOptions

__all__ = [
    "COLUMNS",
    "RunSpec",
    "SweepConfig",
    "SweepError",
    "SweepWarning",
    "WorkUnit",
    "finalize",
    "parse_run",
    "plan",
    "prepare_folder",
    "read_rows",
    "sweep",
]

#: Columns of ``runs.csv``, in order.
COLUMNS = (
    "mesh",
    "graph",
    "method",
    "init",
    "seed",
    "energy",
    "iterations",
    "evaluations",
    "converged",
    "status",
    "n_singularities",
    "n_positive",
    "n_negative",
    "index_sum",
    "twist",
    "n_nodes",
    "n_free",
    "seconds",
)

#: Row files of a sweep folder: ``runs.csv`` and the parts ``runs.part-*.csv`` (one per rank of a
#: distributed sweep); nothing else in the folder is read as rows.
PART_GLOB = "runs.part-*.csv"

#: Seeds per work unit for per-seed methods: the grain a distributed runner splits (rows do not
#: depend on it).
UNIT_SEEDS = 64

_RUN_RE = re.compile(r"^(?P<method>[a-z][a-z0-9-]*)(?:\[(?P<params>[^\]]*)\])?(?::(?P<init>[a-z]+))?$")

#: method -> allowed parameters (name -> int, float or a tuple of allowed words). ``m``: history
#: size and ``max_iter``: iteration limit (both go to :class:`~fftorch.optim.LBFGSOptions`, except
#: ``newton``'s own ``max_iter``); ``stack``: seeds per torch.optim.LBFGS stack; the others are the
#: parameters of :data:`fftorch.optimizers.OPTIMIZERS` (their defaults are documented there).
_METHOD_PARAMS = {
    "dedicated": {},
    "lbfgs": {"m": int, "max_iter": int},
    "torch-lbfgs": {"m": int, "max_iter": int, "stack": int},
    "gd": {"max_iter": int},
    "adam": {"lr": float, "iters": int},
    "smooth": {"mode": ("gauss-seidel", "jacobi"), "iters": int, "tol": float},
    "newton": {"max_iter": int, "cg_iter": int},
    "scipy-lbfgsb": {"m": int, "max_iter": int, "ftol": float, "gtol": float, "maxls": int},
}
_OPTION_KEYS = {"m": "history_size", "max_iter": "max_iter"}
DEFAULT_STACK = 16
MAX_SEEDS = 10_000_000


class SweepError(ValueError):
    """A sweep that cannot run as asked (bad run text, foreign output folder...)."""


class SweepWarning(UserWarning):
    """A resumed sweep whose software or device changed since it started."""


def _save_meshes(out: Path, config: SweepConfig, loaded: dict) -> None:
    """Copy each mesh's arrays into ``out/meshes/NAME.npz`` (figures need no original file)."""
    from fftorch.mesh.validate import load_mesh

    folder = out / "meshes"
    folder.mkdir(exist_ok=True)
    for name, path in zip(config.mesh_names, config.meshes):
        target = folder / f"{name}.npz"
        if not target.exists():
            m = loaded.get(name) or load_mesh(path)
            _save_npz(target, vertices=m.vertices, faces=m.faces, sha256=np.array(_file_digest(path)))


def load_mesh_copy(out, name: str):
    """The mesh ``name`` of a sweep folder, from the copy the sweep made."""
    from fftorch.mesh.validate import mesh_from_arrays

    path = Path(out) / "meshes" / f"{name}.npz"
    if not path.is_file():
        raise SweepError(f"{path}: no copy of mesh {name} in this sweep folder")
    with np.load(path) as z:
        return mesh_from_arrays(z["vertices"], z["faces"], source=f"{name} (copy in {out})")


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: a method, its parameters and a start.

    Attributes:
        method: ``dedicated``, ``lbfgs`` or ``torch-lbfgs``.
        init: the start (:data:`fftorch.init.INITS`); ``None`` for ``dedicated``.
        params: sorted ``(name, value)`` pairs given in brackets.
    """

    method: str
    init: str | None = None
    params: tuple = ()

    @property
    def label(self) -> str:
        """The method column: ``lbfgs`` or ``lbfgs[m=5]``."""
        if not self.params:
            return self.method
        return f"{self.method}[{','.join(f'{k}={v}' for k, v in self.params)}]"

    @property
    def text(self) -> str:
        """Canonical run text (what :func:`parse_run` reads back)."""
        return self.label + (f":{self.init}" if self.init else "")

    @property
    def slug(self) -> str:
        """File-name-safe form of :attr:`text`."""
        return re.sub(r"[^A-Za-z0-9]+", "-", self.text).strip("-")

    @property
    def seeded(self) -> bool:
        """Whether the result depends on the seed (only random starts do)."""
        return self.init == "random"

    def param(self, name: str, default=None):
        return dict(self.params).get(name, default)

    @property
    def stack(self) -> int:
        """Seeds per coupled torch.optim.LBFGS stack (1 for the other methods)."""
        return self.param("stack", DEFAULT_STACK) if self.method == "torch-lbfgs" else 1

    def options(self, base: LBFGSOptions) -> LBFGSOptions:
        """``base`` with this run's ``m`` and ``max_iter`` applied (``newton``'s ``max_iter`` is
        its own parameter)."""
        changes = {_OPTION_KEYS[k]: v for k, v in self.params if k in _OPTION_KEYS and not (self.method == "newton" and k == "max_iter")}
        return replace(base, **changes) if changes else base

    def optimizer_params(self) -> dict:
        """The parameters passed to :data:`fftorch.optimizers.OPTIMIZERS` (the rest of them)."""
        return {k: v for k, v in self.params if k not in _OPTION_KEYS or (self.method == "newton" and k == "max_iter")}


def parse_run(text: str) -> RunSpec:
    """Parse ``METHOD[key=value,...]:INIT`` (``dedicated`` takes no init)."""
    from fftorch.init import INITS

    m = _RUN_RE.match(text.strip())
    if not m:
        raise SweepError(f'invalid run "{text}": expected METHOD[:INIT], e.g. lbfgs:random or lbfgs[m=5]:front')
    method, init = m["method"], m["init"]
    if method not in _METHOD_PARAMS:
        raise SweepError(f'invalid run "{text}": unknown method "{method}", expected one of {", ".join(_METHOD_PARAMS)}')
    if method == "dedicated":
        if init is not None:
            raise SweepError(f'invalid run "{text}": dedicated takes no start')
    elif init is None:
        raise SweepError(f'invalid run "{text}": {method} needs a start, e.g. {method}:random')
    elif init not in INITS:
        raise SweepError(f'invalid run "{text}": unknown start "{init}", expected one of {", ".join(INITS)}')
    allowed = _METHOD_PARAMS[method]
    params = {}
    for item in filter(None, (p.strip() for p in (m["params"] or "").split(","))):
        key, eq, value = item.partition("=")
        key = key.strip()
        if key in params:
            raise SweepError(f'invalid run "{text}": parameter {key} given twice')
        if not eq or key not in allowed:
            names = ", ".join(allowed) or "none"
            raise SweepError(f'invalid run "{text}": unknown parameter "{item}" for {method} (parameters: {names})')
        kind, value = allowed[key], value.strip()
        if isinstance(kind, tuple):
            if value not in kind:
                raise SweepError(f'invalid run "{text}": {key} expects one of {", ".join(kind)}, got "{value}"')
            params[key] = value
            continue
        try:
            params[key] = kind(value)
        except ValueError:
            what = "an integer" if kind is int else "a number"
            raise SweepError(f'invalid run "{text}": {key} expects {what}, got "{value}"') from None
        if kind is int and params[key] < 1:
            raise SweepError(f'invalid run "{text}": {key} must be >= 1')
        if kind is float and not 0 < params[key] < float("inf"):
            raise SweepError(f'invalid run "{text}": {key} must be a positive number')
    return RunSpec(method, init, tuple(sorted(params.items())))


def _file_digest(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class SweepConfig:
    """What a sweep computes. Two sweeps with equal :meth:`identity` give the same rows.

    Attributes:
        meshes: mesh file paths (their stems name the meshes and must differ).
        graphs: graph kinds, e.g. ``("primal", "dual")``.
        runs: :class:`RunSpec`\\ s (or run texts).
        seeds: number of seeds per seeded run; seeds ``seed_offset .. seed_offset + seeds - 1``.
        seed_offset: first seed.
        dtype: ``"float64"`` or ``"float32"``.
        device_type: ``"cpu"`` or ``"cuda"`` (results differ in the last bits across devices).
        options: base :class:`~fftorch.optim.LBFGSOptions` (runs may override ``m``, ``max_iter``).
    """

    meshes: tuple
    graphs: tuple = ("primal", "dual")
    runs: tuple = ("dedicated", "lbfgs:random", "lbfgs:front", "lbfgs:zero")
    seeds: int = 64
    seed_offset: int = 0
    dtype: str = "float64"
    device_type: str = "cpu"
    options: LBFGSOptions = field(default_factory=LBFGSOptions)

    def __post_init__(self):
        from fftorch.graph import GRAPH_KINDS

        object.__setattr__(self, "meshes", tuple(str(p) for p in self.meshes))
        object.__setattr__(self, "graphs", tuple(self.graphs))
        object.__setattr__(self, "runs", tuple(r if isinstance(r, RunSpec) else parse_run(r) for r in self.runs))
        if not self.meshes:
            raise SweepError("a sweep needs at least one mesh")
        names = [self.mesh_name(p) for p in self.meshes]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise SweepError(f"meshes must have distinct file names (stems), {', '.join(dup)} appears more than once")
        for kind in self.graphs:
            if kind not in GRAPH_KINDS:
                raise SweepError(f'invalid graph "{kind}", expected {" or ".join(GRAPH_KINDS)}')
        if not self.graphs or len(set(self.graphs)) != len(self.graphs):
            raise SweepError(f"graphs must be distinct and not empty, got {','.join(self.graphs)}")
        if not self.runs or len({r.text for r in self.runs}) != len(self.runs):
            raise SweepError("runs must be distinct and not empty")
        if not 1 <= self.seeds <= MAX_SEEDS or self.seed_offset < 0:
            raise SweepError(f"need 1 <= seeds <= {MAX_SEEDS} and seed offset >= 0, got {self.seeds} and {self.seed_offset}")
        if self.seed_offset + self.seeds > 2**63:
            raise SweepError(f"seeds must stay below 2**63, got offset {self.seed_offset} + {self.seeds} seeds")
        if self.dtype not in ("float64", "float32"):
            raise SweepError(f'invalid dtype "{self.dtype}"')
        if self.device_type not in ("cpu", "cuda"):
            raise SweepError(f'invalid device type "{self.device_type}"')

    @staticmethod
    def mesh_name(path: str) -> str:
        return Path(path).stem

    @property
    def mesh_names(self) -> tuple:
        return tuple(self.mesh_name(p) for p in self.meshes)

    def seed_range(self) -> range:
        return range(self.seed_offset, self.seed_offset + self.seeds)

    def identity(self) -> dict:
        """JSON-ready description of what the rows depend on (mesh contents by SHA-256)."""
        for p in self.meshes:
            if not os.path.isfile(p):
                raise SweepError(f"{p}: mesh file not found")
        opts = {f.name: getattr(self.options, f.name) for f in fields(self.options)}
        if opts["max_eval"] == self.options.max_iter * 5 // 4:
            opts["max_eval"] = None  # the default rule, written out: the same setting
        return {
            "meshes": [{"name": self.mesh_name(p), "sha256": _file_digest(p)} for p in self.meshes],
            "graphs": list(self.graphs),
            "runs": [r.text for r in self.runs],
            "seeds": self.seeds,
            "seed_offset": self.seed_offset,
            "dtype": self.dtype,
            "device_type": self.device_type,
            "lbfgs_backend": self.lbfgs_backend(),
            "options": opts,
        }

    def lbfgs_backend(self) -> str:
        """Which backend ``lbfgs`` runs get (:func:`fftorch.solve`'s ``"auto"``): the rows of the
        two differ by rounding, so a folder's rows come from one of them."""
        from fftorch.solvers import native as _native

        return "native" if self.device_type == "cpu" and _native.available() else "torch"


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


# ----------------------------------------------------------------------------------------------
# solving


def _solve_seeds(graph, run: RunSpec, seeds: list, options: LBFGSOptions, backend: str):
    """One :func:`fftorch.solve` call for ``seeds`` (``[None]`` for a seedless run); ``lbfgs``
    runs on ``backend``, the one the folder's configuration records."""
    from fftorch.solvers.solve import solve

    opts = run.options(options)
    values = [0 if s is None else s for s in seeds]
    if run.method == "dedicated":
        return solve(graph, "dedicated", "random", values[:1], opts)
    if run.method == "lbfgs":
        return solve(graph, "lbfgs", run.init, values, opts, backend=backend)
    if run.method == "torch-lbfgs":  # one stack (a stack of one is the seed-by-seed reference)
        return solve(graph, "torch-lbfgs", run.init, values, opts)
    return _solve_optimizer(graph, run, values, opts)


def _solve_optimizer(graph, run: RunSpec, seeds: list, options: LBFGSOptions):
    """A run of :data:`fftorch.optimizers.OPTIMIZERS`, as a :class:`fftorch.solve.SolveResult`."""
    from fftorch.energy import energy
    from fftorch.init import initial_field
    from fftorch.solvers.objective import field_objective
    from fftorch.solvers.optimizers import OPTIMIZERS
    from fftorch.solvers.solve import SolveResult
    from fftorch.topology import singularities, twist

    theta0 = initial_field(graph, run.init, seeds)
    res = OPTIMIZERS[run.method](graph, theta0[:, graph.free_index], options, **run.optimizer_params())
    theta = field_objective(graph)[1](res.x)
    return SolveResult(
        method=run.method,
        init=run.init,
        theta=theta,
        seeds=torch.tensor(seeds, dtype=torch.int64),
        energy=energy(theta, graph).detach(),
        iterations=res.nit,
        evaluations=res.nfev,
        status=res.status_names(),
        converged=res.converged,
        singularities=singularities(theta, graph),
        twist=twist(theta, graph),
    )


def _rows_of(result, unit_mesh: str, graph, run: RunSpec, seeds: list, seconds: float) -> list[dict]:
    sing = result.singularities
    cols = {
        "energy": result.energy.double().cpu().tolist(),
        "iterations": result.iterations.cpu().tolist(),
        "evaluations": result.evaluations.cpu().tolist(),
        "converged": result.converged.cpu().tolist(),
        "n_singularities": sing.count.cpu().tolist(),
        "n_positive": sing.n_positive.cpu().tolist(),
        "n_negative": sing.n_negative.cpu().tolist(),
        "index_sum": sing.index_sum.cpu().tolist(),
        "twist": [";".join(str(t) for t in row) for row in result.twist.cpu().tolist()],
    }
    per_row = seconds / len(seeds)
    rows = []
    for k, s in enumerate(seeds):
        rows.append(
            {
                "mesh": unit_mesh,
                "graph": graph.kind,
                "method": run.label,
                "init": run.init or "",
                "seed": "" if s is None else s,
                "energy": cols["energy"][k],
                "iterations": cols["iterations"][k],
                "evaluations": cols["evaluations"][k],
                "converged": bool(cols["converged"][k]),
                "status": result.status[k],
                "n_singularities": cols["n_singularities"][k],
                "n_positive": cols["n_positive"][k],
                "n_negative": cols["n_negative"][k],
                "index_sum": cols["index_sum"][k],
                "twist": cols["twist"][k],
                "n_nodes": graph.n_nodes,
                "n_free": graph.n_free,
                "seconds": per_row,
            }
        )
    return rows


def _format_row(row: dict) -> dict:
    out = dict(row)
    out["energy"] = repr(float(row["energy"]))
    out["seconds"] = f"{float(row['seconds']):.6f}"
    out["converged"] = "true" if row["converged"] in (True, "true") else "false"
    return out


def _parse_row(raw: dict, source: str) -> dict:
    try:
        row = dict(raw)
        row["seed"] = None if raw["seed"] == "" else int(raw["seed"])
        row["energy"] = float(raw["energy"])
        row["seconds"] = float(raw["seconds"])
        row["converged"] = raw["converged"] == "true"
        for key in ("iterations", "evaluations", "n_singularities", "n_positive", "n_negative", "index_sum", "n_nodes", "n_free"):
            row[key] = int(raw[key])
        row["twist"] = tuple(int(t) for t in raw["twist"].split(";")) if raw["twist"] else ()
    except (KeyError, TypeError, ValueError) as exc:
        raise SweepError(f"{source}: malformed row {raw!r} ({exc})") from None
    return row


def read_rows(path) -> list[dict]:
    """Rows of a ``runs.csv`` (or of the ``runs.csv`` in a folder), typed: ``seed`` int or None,
    ``energy`` and ``seconds`` float, ``converged`` bool, counts int, ``twist`` a tuple of ints.

    A last line cut off by a crash is ignored.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "runs.csv"
    if not path.is_file():
        raise SweepError(f"{path}: no such file")
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(io.StringIO(text))
    if text and tuple(reader.fieldnames or ()) != COLUMNS:
        raise SweepError(f"{path}: unexpected header {reader.fieldnames}, expected {','.join(COLUMNS)}")
    return [_parse_row(r, str(path)) for r in reader]


class _RowFile:
    """``runs.csv`` opened for appending complete lines (a torn last line is cut on open)."""

    def __init__(self, path: Path):
        self.path = path
        if path.exists():
            data = path.read_bytes()
            cut = data.rfind(b"\n") + 1
            if cut != len(data):
                with open(path, "r+b") as fh:
                    fh.truncate(cut)
            if cut == 0:
                path.unlink()
        new = not path.exists()
        self.fh = open(path, "a", newline="")
        if new:
            self._write([",".join(COLUMNS) + "\n"])

    def _write(self, lines):
        self.fh.write("".join(lines))
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def append(self, rows: list[dict]) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
        for r in rows:
            w.writerow(_format_row(r))
        self._write([buf.getvalue()])

    def close(self):
        self.fh.close()


def _save_npz(path: Path, **arrays) -> None:
    atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


def _fields_part(out: Path, mesh: str, graph, run: RunSpec, seeds: list, result) -> None:
    """Write the fields of one solve call to ``fields/parts/`` (merged by :func:`finalize`)."""
    parts = out / "fields" / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    index = result.singularities.index.cpu()
    rows, cycles = torch.nonzero(index, as_tuple=True)
    first = "x" if seeds[0] is None else seeds[0]
    name = f"{mesh}.{graph.kind}.{run.slug}.{first}-{len(seeds)}.npz"
    _save_npz(
        parts / name,
        seeds=np.array([-1 if s is None else s for s in seeds], dtype=np.int64),
        theta=result.theta.detach().cpu().numpy().astype(np.float32),
        energy=result.energy.double().cpu().numpy(),
        sing_row=rows.numpy().astype(np.int32),
        sing_cycle=cycles.numpy().astype(np.int32),
        sing_index=index[rows, cycles].numpy().astype(np.int8),
    )


def fields_path(out, mesh: str, graph: str, run) -> Path:
    """Where :func:`finalize` puts the fields of (mesh, graph, run)."""
    run = run if isinstance(run, RunSpec) else parse_run(run)
    return Path(out) / "fields" / f"{mesh}.{graph}.{run.slug}.npz"


def load_fields(out, mesh: str, graph: str, run) -> dict:
    """The fields of (mesh, graph, run) of a finished sweep: ``seeds [B]`` (-1: seedless),
    ``theta [B, N]`` float32, ``energy [B]``, and the singular cycles as triplets
    ``sing_row, sing_cycle, sing_index`` (quarter turns)."""
    path = fields_path(out, mesh, graph, run)
    if not path.is_file():
        raise SweepError(f"{path}: no fields (run the sweep to completion first)")
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _write_config(out: Path, config: SweepConfig, identity: dict, device, batch: int, extra: dict | None = None) -> None:
    path = out / "config.json"
    record = {}
    if path.exists():
        record = json.loads(path.read_text())
    else:
        record = {"identity": identity, "invocations": []}
    import scipy
    import trimesh

    from fftorch import __version__

    record["invocations"].append(
        {
            "command": [os.path.basename(sys.argv[0])] + sys.argv[1:],
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "batch": batch,
            "device": str(device),
            "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "threads": torch.get_num_threads(),
            "versions": {
                "fftorch": __version__,
                "python": sys.version.split()[0],
                "torch": torch.__version__,
                "numpy": np.__version__,
                "scipy": scipy.__version__,
                "trimesh": trimesh.__version__,
            },
            **(extra or {}),
        }
    )
    record["mesh_paths"] = [os.path.abspath(p) for p in config.meshes]
    atomic_text(path, json.dumps(record, indent=2) + "\n")


def _check_folder(out: Path, identity: dict) -> None:
    path = out / "config.json"
    if not path.exists():
        if (out / "runs.csv").exists():
            raise SweepError(f"{out}: has runs.csv but no config.json; not a sweep folder of this package")
        return
    try:
        old = json.loads(path.read_text())["identity"]
    except (ValueError, KeyError):
        raise SweepError(f"{path}: unreadable sweep configuration") from None
    if old != identity:
        diff = [k for k in identity if old.get(k) != identity[k]]
        raise SweepError(
            f"{out}: holds a sweep with a different configuration ({', '.join(diff)} differ); use another --out folder"
        )


def load_config(out) -> dict:
    """The ``config.json`` of a sweep folder."""
    path = Path(out) / "config.json"
    if not path.is_file():
        raise SweepError(f"{out}: not a sweep folder (no config.json)")
    try:
        rec = json.loads(path.read_text())
    except ValueError as exc:
        raise SweepError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(rec, dict):
        raise SweepError(f"{path}: not a configuration written by this package")
    return rec


def sweep(
    config: SweepConfig,
    out=None,
    *,
    batch: int = 64,
    device="cpu",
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
            configuration is refused with :class:`SweepError`.
        batch: seeds per solve call (rows do not depend on it).
        device: where to solve; its type must match ``config.device_type``.
        progress: a tqdm bar over the sweep's rows.
        units: only these work-unit indices (:func:`plan`); default all.
        rows_file: file name of the rows inside ``out``: ``runs.csv`` (default) or a part
            ``runs.part-NAME.csv`` (:data:`PART_GLOB`), merged by :func:`finalize`.
        finish: call :func:`finalize` when every row of the plan is in ``out``.
        setup: check and record the configuration in ``out`` (:func:`prepare_folder`); a
            distributed runner does it once, on rank 0, and passes False on every rank.
    """
    from fftorch.graph import build_graph
    from fftorch.mesh.validate import load_mesh

    if batch < 1:
        raise SweepError(f"batch must be >= 1, got {batch}")
    device = torch.device(device)
    if device.type != config.device_type:
        raise SweepError(f"device {device} does not match the configuration's device type {config.device_type}")
    dtype = getattr(torch, config.dtype)
    all_units = plan(config)
    chosen = all_units if units is None else [all_units[i] for i in sorted(set(units))]
    paths = dict(zip(config.mesh_names, config.meshes))
    meshes = {name: load_mesh(paths[name]) for name in dict.fromkeys(u.mesh for u in chosen)}  # validate first
    done = set()
    writer = None
    if out is not None:
        out = Path(out)
        if setup:
            prepare_folder(config, out, device=device, batch=batch, meshes=meshes)
        rows_file = rows_file or "runs.csv"
        if rows_file != "runs.csv" and not Path(rows_file).match(PART_GLOB):
            raise SweepError(f'rows_file "{rows_file}" must be runs.csv or match {PART_GLOB}')
        writer = _RowFile(out / rows_file)
        done = done_keys(out)
        complete = done & _field_keys(out, config)
    else:
        complete = set()
    todo = pending(chosen, complete)
    total = sum(len(u.seeds) for u in chosen)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=total - sum(len(m) for _, m in todo), unit="row", desc="sweep", dynamic_ncols=True)
    backend = config.lbfgs_backend()
    graph_key, graph = None, None  # one graph in memory at a time
    try:
        for key, group in _groups(todo):
            mesh_name, kind = key[0], key[1]
            if graph_key != (mesh_name, kind):
                graph_key, graph = (mesh_name, kind), None
                graph = build_graph(meshes[mesh_name], kind, dtype=dtype, device=device)
            run = group[0][0].run
            for seeds in _calls(group, batch, run):
                if bar is not None:
                    bar.set_postfix_str(f"{mesh_name} {kind} {run.text}")
                t0 = time.perf_counter()
                result = _solve_seeds(graph, run, seeds, config.options, backend)
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                seconds = time.perf_counter() - t0
                keys = [row_key(mesh_name, kind, run, s) for s in seeds]  # the rows' keys, in order
                rows = [r for k, r in zip(keys, _rows_of(result, mesh_name, graph, run, seeds, seconds)) if k not in done]
                solved = [k for k in keys if k not in complete]
                done.update(keys)
                complete.update(keys)
                if out is not None:
                    _fields_part(out, mesh_name, graph, run, seeds, result)  # fields first: rows imply fields
                    writer.append(rows)
                if bar is not None:
                    bar.update(len(solved))
                yield from rows
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
    if out is not None and finish and units is None:
        finalize(out, config)


def prepare_folder(config: SweepConfig, out, *, device="cpu", batch: int = 0, extra: dict | None = None, meshes: dict | None = None) -> None:
    """Create ``out`` if needed, refuse it if it holds another configuration (:class:`SweepError`),
    and record this invocation in ``config.json``. ``meshes``: already loaded meshes by name (the
    others are read from their files for the folder's copies)."""
    out = Path(out)
    identity = config.identity()
    out.mkdir(parents=True, exist_ok=True)
    _check_folder(out, identity)
    previous = json.loads((out / "config.json").read_text())["invocations"] if (out / "config.json").exists() else []
    _write_config(out, config, identity, torch.device(device), batch, extra)
    for folder in (out, out / "fields", out / "fields" / "parts", out / "meshes"):
        for tmp in folder.glob(".tmp-*") if folder.is_dir() else ():
            tmp.unlink()  # left by a kill during an atomic write (no rank is writing yet)
    _save_meshes(out, config, meshes or {})
    if previous:
        now = json.loads((out / "config.json").read_text())["invocations"][-1]
        first = previous[0]
        was = dict(first["versions"], device=first.get("device_name"))
        is_ = dict(now["versions"], device=now.get("device_name"))
        changed = [k for k in ("fftorch", "torch", "device") if was.get(k) != is_.get(k)]
        if changed:
            detail = ", ".join(f"{k} {was.get(k)} -> {is_.get(k)}" for k in changed)
            warnings.warn(
                f"{out}: {', '.join(changed)} changed since the sweep started ({detail}); new rows may differ from old ones in the last bits",
                SweepWarning,
                stacklevel=2,
            )


def complete_keys(out, config: SweepConfig) -> set:
    """Row keys that count as done in ``out``: a row in a rows file and its fields on disk."""
    return done_keys(out) & _field_keys(Path(out), config)


def pending(units, complete: set) -> list[tuple[WorkUnit, list[int | None]]]:
    """``(unit, its seeds without a complete row)`` for each unit that still has some."""
    todo = [(u, [s for s, k in zip(u.seeds, u.keys()) if k not in complete]) for u in units]
    return [(u, missing) for u, missing in todo if missing]


def done_keys(out) -> set:
    """Row keys ``(mesh, graph, method, init, seed-text)`` already in the folder's row files."""
    done = set()
    for path in _row_files(Path(out)):
        for r in read_rows(path):
            done.add((r["mesh"], r["graph"], r["method"], r["init"], "" if r["seed"] is None else str(r["seed"])))
    return done


def _row_files(out: Path) -> list[Path]:
    main = out / "runs.csv"
    return ([main] if main.exists() else []) + sorted(out.glob(PART_GLOB))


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
    pending = [s for _, missing in group for s in missing]
    for k in range(0, len(pending), batch):
        yield pending[k : k + batch]


def finalize(out, config: SweepConfig | None = None) -> bool:
    """If every row of the plan is in ``out``: rewrite ``runs.csv`` (from all ``runs*.csv``) in plan
    order, each row once, and merge the field parts into one file per (mesh, graph, run).

    Returns whether the sweep was complete. Safe to call again after a crash inside it.
    """
    out = Path(out)
    if config is None:
        config = config_from_folder(out)
    rows = {}
    for path in _row_files(out):
        for r in read_rows(path):
            rows.setdefault((r["mesh"], r["graph"], r["method"], r["init"], "" if r["seed"] is None else str(r["seed"])), r)
    order = [k for u in plan(config) for k in u.keys()]
    if any(k not in rows for k in order):
        return False
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for k in order:
        r = dict(rows[k])
        r["seed"] = "" if r["seed"] is None else r["seed"]
        r["twist"] = ";".join(str(t) for t in r["twist"])
        w.writerow(_format_row(r))
    atomic_text(out / "runs.csv", buf.getvalue())
    for extra in out.glob(PART_GLOB):
        extra.unlink()
    _merge_fields(out, config)
    return True


_PART_TAIL = re.compile(r"^(x|\d+)-\d+\.npz$")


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
        with np.load(path) as z:
            return z["seeds"].tolist()
    except (OSError, ValueError, KeyError, EOFError):
        return []  # unreadable: treated as absent (its rows are solved again)


def _field_keys(out: Path, config: SweepConfig) -> set:
    """Row keys whose fields are in the folder (merged files or parts)."""
    keys = set()
    parts = _parts_by_group(out, config)
    for mesh in config.mesh_names:
        for kind in config.graphs:
            for run in config.runs:
                files = [fields_path(out, mesh, kind, run)] + parts.get((mesh, kind, run), [])
                for f in files:
                    if f.exists():
                        keys.update(row_key(mesh, kind, run, None if s < 0 else s) for s in _npz_seeds(f))
    return keys


def _merge_fields(out: Path, config: SweepConfig) -> None:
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
                    with np.load(p) as z:  # each access of an NpzFile member reads it again: once each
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
                _save_npz(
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


def config_from_folder(out) -> SweepConfig:
    """The :class:`SweepConfig` recorded in a sweep folder (mesh paths as recorded)."""
    rec = load_config(out)
    path = Path(out) / "config.json"
    try:
        ident = rec["identity"]
        return SweepConfig(
            meshes=tuple(rec["mesh_paths"]),
            graphs=tuple(ident["graphs"]),
            runs=tuple(ident["runs"]),
            seeds=ident["seeds"],
            seed_offset=ident["seed_offset"],
            dtype=ident["dtype"],
            device_type=ident["device_type"],
            options=LBFGSOptions(**ident["options"]),
        )
    except (KeyError, TypeError) as exc:
        raise SweepError(f"{path}: not a configuration written by this package (missing or bad {exc})") from None
