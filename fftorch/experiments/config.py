"""What a sweep computes: :class:`SweepConfig` and its :meth:`~SweepConfig.identity`.

Two sweeps with equal identities give the same rows, so a sweep folder holds one identity and
refuses another (:mod:`fftorch.experiments.folder`). The identity names only what the rows
depend on: mesh contents (SHA-256), graphs, runs, seeds, dtype, device type and L-BFGS options.
The L-BFGS backend (native C or torch) is *not* part of it: the two backends run the same
algorithm and differ by rounding only, so each row records the backend it used (the ``backend``
column of :mod:`fftorch.experiments.rows`) and a folder may be resumed with either. Describing a
configuration never looks for, loads or builds the native library.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field, fields
from pathlib import Path

from fftorch.experiments.errors import SweepError
from fftorch.experiments.runs import RunSpec, parse_run
from fftorch.solvers.base import LBFGSOptions

__all__ = ["LEGACY_IDENTITY_KEYS", "MAX_SEEDS", "SweepConfig", "file_digest"]

#: The most seeds a sweep may ask for.
MAX_SEEDS = 10_000_000
#: Keys that older versions wrote into an identity and that are no longer part of it
#: (``lbfgs_backend``: the backend the folder's ``lbfgs`` rows came from; rows now record it).
LEGACY_IDENTITY_KEYS = ("lbfgs_backend",)


def file_digest(path: str) -> str:
    """SHA-256 (hex) of a file's bytes."""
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
        runs: :class:`~fftorch.experiments.runs.RunSpec`\\ s (or run texts).
        seeds: number of seeds per seeded run; seeds ``seed_offset .. seed_offset + seeds - 1``.
        seed_offset: first seed.
        dtype: ``"float64"`` or ``"float32"``.
        device_type: ``"cpu"`` or ``"cuda"`` (results differ in the last bits across devices).
        options: base :class:`~fftorch.solvers.base.LBFGSOptions` (runs may override ``m``,
            ``max_iter``).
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
        """JSON-ready description of what the rows depend on (mesh contents by SHA-256).

        It holds no backend and nothing about this machine's compiler: see the module docstring.
        """
        for p in self.meshes:
            if not os.path.isfile(p):
                raise SweepError(f"{p}: mesh file not found")
        opts = {f.name: getattr(self.options, f.name) for f in fields(self.options)}
        if opts["max_eval"] == self.options.max_iter * 5 // 4:
            opts["max_eval"] = None  # the default rule, written out: the same setting
        return {
            "meshes": [{"name": self.mesh_name(p), "sha256": file_digest(p)} for p in self.meshes],
            "graphs": list(self.graphs),
            "runs": [r.text for r in self.runs],
            "seeds": self.seeds,
            "seed_offset": self.seed_offset,
            "dtype": self.dtype,
            "device_type": self.device_type,
            "options": opts,
        }
