"""One call from a graph to solved fields: :func:`solve` runs a method from an initialisation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import torch

from fftorch.solvers.dedicated import solve_dedicated
from fftorch.energy import energy
from fftorch.graph import Graph
from fftorch.init import INITS, _seeds_list, initial_field
from fftorch.solvers import native as _native
from fftorch.solvers.lbfgs import lbfgs
from fftorch.solvers.base import LBFGSOptions
from fftorch.solvers.objective import field_objective
from fftorch.solvers.torch_lbfgs import torch_lbfgs
from fftorch.topology import Singularities, singularities, twist

__all__ = ["METHODS", "BACKENDS", "SolveResult", "solve"]

#: ``lbfgs``: batched L-BFGS with per-seed state (:func:`fftorch.lbfgs`); ``torch-lbfgs``: ONE
#: torch.optim.LBFGS over the stacked ``[B, n]`` seeds (coupled; per-seed with ``B = 1``);
#: ``torch-lbfgs-seedwise``: torch.optim.LBFGS run seed by seed (the slow reference).
METHODS = ("dedicated", "lbfgs", "torch-lbfgs", "torch-lbfgs-seedwise")

#: Backends of method ``lbfgs``: ``torch`` is :func:`fftorch.lbfgs` (any device); ``native`` the C
#: implementation of the same algorithm on the frame-field energy (:mod:`fftorch._native`, CPU,
#: float64/float32, OpenMP over seeds); ``auto`` takes ``native`` where it applies and is built,
#: else ``torch``.
BACKENDS = ("auto", "torch", "native")


@dataclass(frozen=True)
class SolveResult:
    """Solved fields for a batch of seeds on one graph.

    Attributes:
        theta: ``[B, N]`` angles (radians, node order of the graph).
        seeds: long ``[B]``.
        energy: ``[B]``.
        iterations, evaluations: long ``[B]`` (0 and 0 for ``dedicated``).
        status: list of ``B`` status names (see :data:`fftorch.optim.STATUS`; ``"solved"`` for dedicated).
        converged: bool ``[B]``.
        singularities: the :class:`~fftorch.topology.Singularities` of the final fields.
        twist: long ``[B, H]`` per-hole twists.
    """

    method: str
    init: str | None
    theta: torch.Tensor
    seeds: torch.Tensor
    energy: torch.Tensor
    iterations: torch.Tensor
    evaluations: torch.Tensor
    status: list
    converged: torch.Tensor
    singularities: Singularities
    twist: torch.Tensor


def solve(
    graph: Graph,
    method: str = "lbfgs",
    init: str = "random",
    seeds: int | Iterable[int] = 0,
    options: LBFGSOptions | None = None,
    *,
    chunk_size: int | None | str = "auto",
    progress: bool = False,
    backend: str = "auto",
    threads: int | None = None,
) -> SolveResult:
    """Solve the frame-field problem on ``graph`` for the given seeds.

    Args:
        graph: the graph (its dtype and device are used throughout).
        method: one of :data:`METHODS`. ``"dedicated"`` ignores ``init`` and the seeds' values
            (one identical row per seed).
        init: one of :data:`fftorch.init.INITS` (for the L-BFGS methods).
        seeds: an int or an iterable of non-negative ints.
        options: :class:`~fftorch.optim.LBFGSOptions` (default settings when None).
        chunk_size: seeds in flight at once for ``lbfgs`` with the torch backend (see
            :func:`fftorch.lbfgs`; results do not depend on it).
        progress: a tqdm progress bar for ``lbfgs``.
        backend: one of :data:`BACKENDS`, for ``lbfgs``: ``"auto"`` runs the native C backend when
            the graph is on the CPU, the dtype is float64/float32 and the library is built
            (``fftorch._native.available()``), else the torch path; ``"native"`` insists (a
            ValueError says why it cannot run); ``"torch"`` is :func:`fftorch.lbfgs`. Both run
            the same algorithm; they differ by rounding only.
        threads: CPU threads of the native backend (default ``torch.get_num_threads()``); results
            do not depend on it.
    """
    if method not in METHODS:
        raise ValueError(f'Invalid method "{method}". Must be one of {set(METHODS)}')
    if backend not in BACKENDS:
        raise ValueError(f'Invalid backend "{backend}". Must be one of {set(BACKENDS)}')
    if backend == "native" and method != "lbfgs":
        raise ValueError(f'backend "native" runs method "lbfgs" only, got method "{method}"')
    if init not in INITS:
        raise ValueError(f'Invalid init "{init}". Must be one of {set(INITS)}')
    seed_list = _seeds_list(seeds)
    b = len(seed_list)
    device = graph.device
    zeros = torch.zeros(b, dtype=torch.int64, device=device)
    if method == "dedicated":
        theta = solve_dedicated(graph).theta.unsqueeze(0).repeat(b, 1)
        iterations, evaluations, status = zeros, zeros.clone(), ["solved"] * b
        converged = torch.ones(b, dtype=torch.bool, device=device)
        init = None
    else:
        options = options or LBFGSOptions()
        theta0 = initial_field(graph, init, seed_list)
        objective, to_full = field_objective(graph)
        x0 = theta0[:, graph.free_index]
        if method == "lbfgs" and _use_native(backend, graph, x0.dtype):
            res = _native.lbfgs_field(graph, x0, options, threads=threads, progress=progress)
        elif method == "lbfgs":
            res = lbfgs(objective, x0, options, chunk_size=chunk_size, progress=progress)
        else:
            res = torch_lbfgs(objective, x0, options, stacked=method == "torch-lbfgs")
        theta = to_full(res.x)
        iterations, evaluations, status, converged = res.nit, res.nfev, res.status_names(), res.converged
    return SolveResult(
        method=method,
        init=init,
        theta=theta,
        seeds=torch.tensor(seed_list, dtype=torch.int64),
        energy=energy(theta, graph).detach(),
        iterations=iterations,
        evaluations=evaluations,
        status=status,
        converged=converged,
        singularities=singularities(theta, graph),
        twist=twist(theta, graph),
    )


def _use_native(backend: str, graph: Graph, dtype: torch.dtype) -> bool:
    """Whether ``lbfgs`` runs on the native backend; ``backend="native"`` raises when it cannot."""
    if backend == "torch":
        return False
    if graph.device.type != "cpu":
        if backend == "native":
            raise ValueError(f'backend "native" runs on the CPU; the graph is on {graph.device} (use backend "torch" or "auto")')
        return False
    if dtype not in _native.DTYPES:
        if backend == "native":
            raise ValueError(f'backend "native" supports float64 and float32 fields, got {dtype}')
        return False
    if backend == "native":
        if not _native.available():
            raise ValueError(f'backend "native" is not available: {_native.unavailable_reason()}')
        return True
    return _native.available()
