"""fftorch: batched frame-field (cross-field) design experiments in PyTorch.

The public API, in the order a study uses it::

    mesh = fftorch.load_mesh("duck.obj")            # validated, CCW, file order kept
    graph = fftorch.build_graph(mesh, "dual")        # index tensors, built once
    theta = fftorch.initial_field(graph, "random", seeds=range(16))   # [B, N]
    loss = fftorch.energy(theta, graph)              # [B], differentiable
    result = fftorch.solve(graph, "lbfgs", "random", seeds=range(16))   # batched, per-seed state
    sing = fftorch.singularities(result.theta, graph)  # per-seed counts and indices

Everything else lives in the subpackages, imported by name: :mod:`fftorch.mesh` (reading,
validation, generation), :mod:`fftorch.data` (the shipped models), :mod:`fftorch.graph`,
:mod:`fftorch.energy`, :mod:`fftorch.init`, :mod:`fftorch.topology`, :mod:`fftorch.solvers` (one
module per method, the registry and the dispatcher) and :mod:`fftorch.experiments` (sweeps,
statistics, figures, ``reproduce``, studies).

The names load on first use (PEP 562): ``import fftorch`` alone does not import torch, so the
``fftorch`` command answers ``--help`` at once. ``fftorch.energy`` is the energy function, as it
has always been, even after ``fftorch.energy``'s module is imported (``from fftorch.energy
import ...`` reads the module).
"""

import importlib as _importlib
import sys as _sys
import types as _types
import warnings as _warnings

__version__ = "0.1.0"

#: public name -> the module that defines it
_PUBLIC = {
    "Mesh": "fftorch.mesh",
    "MeshError": "fftorch.mesh",
    "load_mesh": "fftorch.mesh",
    "Graph": "fftorch.graph",
    "build_graph": "fftorch.graph",
    "energy": "fftorch.energy",
    "FrameFieldEnergy": "fftorch.energy",
    "initial_field": "fftorch.init",
    "solve": "fftorch.solvers.dispatch",
    "SolveResult": "fftorch.solvers.dispatch",
    "lbfgs": "fftorch.solvers.lbfgs",
    "LBFGSOptions": "fftorch.solvers.base",
    "OptimizeResult": "fftorch.solvers.base",
    "singularities": "fftorch.topology",
    "twist": "fftorch.topology",
    "hole_turning": "fftorch.topology",
}

#: names that left the top level -> their module (still reachable here, with a DeprecationWarning)
_MOVED = {
    "mesh_from_arrays": "fftorch.mesh",
    "energy_and_grad": "fftorch.energy",
    "solve_dedicated": "fftorch.solvers.dedicated",
    "DedicatedResult": "fftorch.solvers.dedicated",
    "front_field": "fftorch.init",
    "field_objective": "fftorch.solvers.objective",
    "torch_lbfgs": "fftorch.solvers.torch_lbfgs",
    "SweepConfig": "fftorch.experiments.sweep",
    "parse_run": "fftorch.experiments.sweep",
    "read_rows": "fftorch.experiments.sweep",
    "summarize": "fftorch.experiments.stats",
    "Singularities": "fftorch.topology",
    "wrap": "fftorch.topology",
}

__all__ = ["__version__", *_PUBLIC]


def __getattr__(name):
    if name in _PUBLIC:
        value = getattr(_importlib.import_module(_PUBLIC[name]), name)
        if name != "energy":  # see _Package.energy
            globals()[name] = value  # later lookups skip this function
        return value
    if name in _MOVED:
        where = _MOVED[name]
        _warnings.warn(f"fftorch.{name} moved: use `from {where} import {name}`", DeprecationWarning, stacklevel=2)
        return getattr(_importlib.import_module(where), name)
    raise AttributeError(f"module 'fftorch' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))


class _Package(_types.ModuleType):
    """The type of the ``fftorch`` module: it keeps the name ``energy`` for the energy function.

    Importing the submodule ``fftorch.energy`` binds the attribute ``energy`` of its parent to the
    submodule (that is how ``import a.b`` works). Eager imports used to rebind it to the function
    right after; with lazy names this property does it: the import system's assignment of the
    submodule is ignored, any other assignment (a test's monkeypatch) is kept.
    """

    @property
    def energy(self):
        override = self.__dict__.get("_energy_override")
        if override is not None:
            return override
        return _importlib.import_module("fftorch.energy").energy

    @energy.setter
    def energy(self, value):
        if value is _sys.modules.get("fftorch.energy"):
            return
        self.__dict__["_energy_override"] = value

    @energy.deleter
    def energy(self):
        self.__dict__.pop("_energy_override", None)


_sys.modules[__name__].__class__ = _Package
