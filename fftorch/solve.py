"""One call from a graph to solved fields: :func:`solve` runs a method from an initialisation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import torch

from .dedicated import solve_dedicated
from .energy import energy
from .graph import Graph
from .init import INITS, _seeds_list, initial_field
from .batch_lbfgs import lbfgs
from .optim import LBFGSOptions, field_objective, torch_lbfgs
from .topology import Singularities, singularities, twist

__all__ = ["METHODS", "SolveResult", "solve"]

#: ``lbfgs``: batched L-BFGS with per-seed state (:func:`fftorch.lbfgs`); ``torch-lbfgs``: ONE
#: torch.optim.LBFGS over the stacked ``[B, n]`` seeds (coupled; per-seed with ``B = 1``);
#: ``torch-lbfgs-seedwise``: torch.optim.LBFGS run seed by seed (the slow reference).
METHODS = ("dedicated", "lbfgs", "torch-lbfgs", "torch-lbfgs-seedwise")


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
) -> SolveResult:
    """Solve the frame-field problem on ``graph`` for the given seeds.

    Args:
        graph: the graph (its dtype and device are used throughout).
        method: one of :data:`METHODS`. ``"dedicated"`` ignores ``init`` and the seeds' values
            (one identical row per seed).
        init: one of :data:`fftorch.init.INITS` (for the L-BFGS methods).
        seeds: an int or an iterable of non-negative ints.
        options: :class:`~fftorch.optim.LBFGSOptions` (default settings when None).
        chunk_size: seeds in flight at once for ``lbfgs`` (see :func:`fftorch.lbfgs`).
        progress: a tqdm progress bar for ``lbfgs``.
    """
    if method not in METHODS:
        raise ValueError(f'Invalid method "{method}". Must be one of {set(METHODS)}')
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
        if method == "lbfgs":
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
