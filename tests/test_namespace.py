"""The public ``fftorch`` namespace: about a dozen names, loaded on first use (``import fftorch``
imports no torch), ``fftorch.energy`` the function even once its module is imported, and the names
that left the top level still reachable with a DeprecationWarning that names their new home."""

from __future__ import annotations

import importlib
import subprocess
import sys
import warnings

import pytest

import fftorch

#: the public names, by the module that defines them (the contract, stated independently of fftorch/__init__.py)
PUBLIC = {
    name: module
    for module, names in {
        "fftorch.mesh": "Mesh MeshError load_mesh",
        "fftorch.graph": "Graph build_graph",
        "fftorch.energy": "energy FrameFieldEnergy",
        "fftorch.init": "initial_field",
        "fftorch.solvers.dispatch": "solve SolveResult",
        "fftorch.solvers.lbfgs": "lbfgs",
        "fftorch.solvers.base": "LBFGSOptions OptimizeResult",
        "fftorch.topology": "singularities twist hole_turning",
    }.items()
    for name in names.split()
}

#: the names that left the top level, by their new home
MOVED = {
    name: module
    for module, names in {
        "fftorch.mesh": "mesh_from_arrays",
        "fftorch.energy": "energy_and_grad",
        "fftorch.solvers.dedicated": "solve_dedicated DedicatedResult",
        "fftorch.init": "front_field",
        "fftorch.solvers.objective": "field_objective",
        "fftorch.solvers.torch_lbfgs": "torch_lbfgs",
        "fftorch.experiments.sweep": "SweepConfig parse_run read_rows",
        "fftorch.experiments.stats": "summarize",
        "fftorch.topology": "Singularities wrap",
    }.items()
    for name in names.split()
}


def test_all_is_the_dozen_public_names():
    assert sorted(fftorch.__all__) == sorted(["__version__", *PUBLIC])
    assert set(fftorch.__all__) <= set(dir(fftorch))
    assert not set(MOVED) & set(dir(fftorch))


@pytest.mark.parametrize("name", sorted(PUBLIC))
def test_public_name_is_its_modules_object(name):
    module = importlib.import_module(PUBLIC[name])  # the module itself, also for fftorch.energy
    assert getattr(fftorch, name) is getattr(module, name)


def test_energy_stays_the_function_after_importing_its_module():
    import fftorch.energy  # noqa: F401  (binds the submodule on the package, then the property wins)

    energy_module = sys.modules["fftorch.energy"]
    assert fftorch.energy is energy_module.energy and callable(fftorch.energy)
    from fftorch.energy import FrameFieldEnergy

    assert FrameFieldEnergy is fftorch.FrameFieldEnergy


def test_energy_can_be_monkeypatched(monkeypatch):
    real = importlib.import_module("fftorch.energy").energy
    monkeypatch.setattr(fftorch, "energy", len)
    assert fftorch.energy is len
    monkeypatch.undo()
    assert fftorch.energy is real


@pytest.mark.parametrize("name", sorted(MOVED))
def test_moved_name_warns_and_names_its_new_home(name):
    with pytest.warns(DeprecationWarning) as record:
        value = getattr(fftorch, name)
    message = str(record[0].message)
    assert f"from {MOVED[name]} import {name}" in message
    assert value is getattr(importlib.import_module(MOVED[name]), name)


def test_unknown_name_is_an_attribute_error():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(AttributeError, match="no attribute 'nosuch'"):
            fftorch.nosuch  # noqa: B018
    assert not hasattr(fftorch, "batch_lbfgs")


LAZY = """
import sys
import fftorch
before = 'torch' in sys.modules
fftorch.__version__, dir(fftorch), fftorch.__all__
middle = 'torch' in sys.modules
fftorch.energy
print(before, middle, 'torch' in sys.modules, callable(fftorch.energy))
"""


def test_import_fftorch_imports_no_torch_until_a_name_is_used():
    proc = subprocess.run([sys.executable, "-c", LAZY], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["False", "False", "True", "True"]


def test_star_import_gives_the_public_names():
    namespace: dict = {}
    exec("from fftorch import *", namespace)
    assert set(namespace) - {"__builtins__"} == set(fftorch.__all__)
    assert namespace["energy"] is fftorch.energy
