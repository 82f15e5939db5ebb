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

from . import _gc

# Importing torch creates about a million objects, and the cyclic garbage collector would walk
# them many times over (about 0.15 s of a 1.1 s import): it is paused while the modules load.
with _gc.paused():
    from .dedicated import DedicatedResult, solve_dedicated
    from .energy import FrameFieldEnergy, energy, energy_and_grad
    from .graph import Graph, build_graph
    from .init import front_field, initial_field
    from .batch_lbfgs import lbfgs
    from .mesh import Mesh, MeshError, load_mesh, mesh_from_arrays
    from .optim import LBFGSOptions, OptimizeResult, field_objective, torch_lbfgs
    from .solve import SolveResult, solve
    from .stats import summarize
    from .sweep import SweepConfig, parse_run, read_rows
    from .topology import Singularities, singularities, twist, wrap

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
