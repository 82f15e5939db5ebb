"""fftorch: batched frame-field (cross-field) design experiments in PyTorch.

The public API, in the order a study uses it::

    mesh = fftorch.load_mesh("duck.obj")            # validated, CCW, file order kept
    graph = fftorch.build_graph(mesh, "dual")        # index tensors, built once
    theta = fftorch.initial_field(graph, "random", seeds=range(16))   # [B, N]
    loss = fftorch.energy(theta, graph)              # [B], differentiable
    result = fftorch.solve(graph, "lbfgs", "random", seeds=range(16))   # batched, per-seed state
    sing = fftorch.singularities(result.theta, graph)  # per-seed counts and indices
"""

__version__ = "0.1.0"

from fftorch import _gc

# Importing torch creates about a million objects, and the cyclic garbage collector would walk
# them many times over (about 0.15 s of a 1.1 s import): it is paused while the modules load.
with _gc.paused():
    from fftorch.solvers.dedicated import DedicatedResult, solve_dedicated
    from fftorch.energy import FrameFieldEnergy, energy, energy_and_grad
    from fftorch.graph import Graph, build_graph
    from fftorch.init import front_field, initial_field
    from fftorch.solvers.lbfgs import lbfgs
    from fftorch.mesh.validate import Mesh, MeshError, load_mesh, mesh_from_arrays
    from fftorch.solvers.base import LBFGSOptions, OptimizeResult
    from fftorch.solvers.objective import field_objective
    from fftorch.solvers.torch_lbfgs import torch_lbfgs
    from fftorch.solvers.solve import SolveResult, solve
    from fftorch.experiments.stats import summarize
    from fftorch.experiments.sweep import SweepConfig, parse_run, read_rows
    from fftorch.topology import Singularities, singularities, twist, wrap

__all__ = [
    "__version__",
    "Mesh",
    "MeshError",
    "load_mesh",
    "mesh_from_arrays",
    "Graph",
    "build_graph",
    "energy",
    "energy_and_grad",
    "FrameFieldEnergy",
    "solve_dedicated",
    "DedicatedResult",
    "initial_field",
    "front_field",
    "LBFGSOptions",
    "OptimizeResult",
    "field_objective",
    "torch_lbfgs",
    "lbfgs",
    "solve",
    "SolveResult",
    "SweepConfig",
    "parse_run",
    "read_rows",
    "summarize",
    "singularities",
    "Singularities",
    "twist",
    "wrap",
]
