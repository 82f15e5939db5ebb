"""The start itself (``SOLVERS["start"]``): no iteration, the starting field evaluated as it is.

``start:front`` in a sweep is the advancing front's own field, with its energy and topology in the
same columns as every solved run, so a report can set a start beside what L-BFGS made of it
(``fftorch reproduce`` does: observation 1 and 4).
"""

from __future__ import annotations

import torch

from fftorch.graph import Graph
from fftorch.solvers._common import check_inputs, check_params, evaluate, fixed_result
from fftorch.solvers.base import GRAD, MAX_ITER, LBFGSOptions, OptimizeResult
from fftorch.solvers.objective import field_objective

__all__ = ["start", "START_PARAMS"]

#: :func:`start` has no parameter of its own.
START_PARAMS: dict = {}


def start(graph: Graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """``x0`` unchanged, with the objective and ``max |grad|`` there (one evaluation, ``nit`` 0).

    ``status`` is ``converged_grad`` where ``max |grad| <= options.tolerance_grad`` (the start is
    already stationary: the zero field on a graph whose boundary agrees), else ``max_iter`` (an
    iteration limit of 0). Rows are independent, as for every solver.
    """
    options = check_inputs(graph, x0, options)
    check_params("start", START_PARAMS, params)
    objective, _ = field_objective(graph)
    if graph.n_free == 0:
        return fixed_result(objective, x0)
    x = x0.detach()
    fun, grad = evaluate(objective, x)
    grad_norm = grad.abs().amax(1).double()
    i64 = dict(dtype=torch.int64, device=x.device)
    return OptimizeResult(
        x=x.clone(),
        fun=fun,
        grad_norm=grad_norm,
        nit=torch.zeros(x.shape[0], **i64),
        nfev=torch.ones(x.shape[0], **i64),
        status=torch.where(grad_norm <= options.tolerance_grad, GRAD, MAX_ITER),
    )
