"""The frame-field energy as an objective of the free angles (the boundary held fixed).

An *objective* maps free variables ``x [B, n]`` to ``(fun [B], grad [B, n])``, one row per seed,
with no coupling between rows; every solver of :mod:`fftorch.solvers` takes one.
"""

from __future__ import annotations

from fftorch.energy import check_graph, energy_and_grad
from fftorch.graph import Graph

__all__ = ["field_objective"]


def field_objective(graph: Graph, form: str = "gather"):
    """The energy as a function of the free angles, with the boundary at ``graph.boundary_angle``.

    Returns:
        ``(objective, to_full)``: ``objective(x [B, n_free]) -> (energy [B], grad [B, n_free])``
        and ``to_full(x [B, n_free]) -> theta [B, N]``. Rows are independent: any subset of seeds
        may be evaluated.
    """
    free = check_graph(graph).free_index
    base = graph.boundary_angle.detach()  # [N], free entries overwritten

    def to_full(x: torch.Tensor) -> torch.Tensor:
        full = base.to(x.dtype).expand(x.shape[0], -1).clone()  # [B, N]
        full[:, free] = x
        return full

    def objective(x: torch.Tensor):
        e, g = energy_and_grad(to_full(x), graph, form)
        return e, g[:, free]

    return objective, to_full
