"""External reference: SciPy's L-BFGS-B, seed by seed, on a vectorised NumPy energy.

This is the baseline a user would reach for: one ``scipy.optimize.minimize(method="L-BFGS-B")``
per seed, in float64, on the energy and gradient computed with ``np.sin`` per edge and two
``np.bincount`` scatters. ``scripts/scipy_baseline.py`` (:func:`scipy_lbfgsb_runs`) and
``SOLVERS["scipy-lbfgsb"]`` (:func:`scipy_lbfgsb`) both run it from here.

SciPy's stopping rule (:data:`SCIPY_STOPPING`) is its own, not :class:`~fftorch.solvers.base.LBFGSOptions`':
``ftol`` on the relative energy reduction, ``gtol`` on the largest gradient entry, ``maxls`` line
search steps (Moré-Thuente, ``c1 = 1e-3``).
"""

from __future__ import annotations

import numpy as np
import torch

from fftorch.graph import Graph
from fftorch.solvers._common import capped_history, check_inputs, check_memory, check_params, fixed_result, non_negative, positive_int
from fftorch.solvers.base import CHANGE, GRAD, LS_FAILED, MAX_EVAL, MAX_ITER, NON_FINITE, LBFGSOptions, OptimizeResult
from fftorch.solvers.objective import field_objective

__all__ = ["SCIPY_STOPPING", "SCIPY_PARAMS", "numpy_objective", "scipy_lbfgsb", "scipy_lbfgsb_runs", "scipy_status"]

#: SciPy's default stopping rule for L-BFGS-B (what ``scripts/scipy_baseline.py`` has always used).
SCIPY_STOPPING = dict(ftol=2.2e-9, gtol=1e-5, maxls=20)

#: Parameters of :func:`scipy_lbfgsb` and their defaults (SciPy's stopping rule).
SCIPY_PARAMS = dict(SCIPY_STOPPING)


def numpy_objective(graph: Graph):
    """``fg(x) -> (fun, grad)`` of the free angles ``x [n_free]``, NumPy float64, for one seed.

    The boundary is held at ``graph.boundary_angle``; the values equal :func:`fftorch.energy_and_grad`'s
    (``4 sin^2(2 d)`` per edge, gradient ``8 sin(4 d)`` scattered with ``np.bincount``; ``d`` less
    the transport on a surface).
    """
    i, j = graph.edge_index.cpu().numpy()
    free = graph.free_index.cpu().numpy()
    n = graph.n_nodes
    base = graph.boundary_angle.detach().cpu().double().numpy().copy()
    rho = None if graph.transport is None else graph.transport.detach().cpu().double().numpy()

    def fg(x):
        theta = base.copy()
        theta[free] = x
        d4 = 4.0 * (theta[i] - theta[j] if rho is None else theta[i] - theta[j] - rho)
        e = 4.0 * np.sum(np.sin(0.5 * d4) ** 2)
        ge = 8.0 * np.sin(d4)
        grad = np.bincount(i, ge, n) - np.bincount(j, ge, n)
        return e, grad[free]

    return fg


def scipy_lbfgsb_runs(graph: Graph, x0: np.ndarray, *, history: int = 10, max_iter: int = 2000, **stopping) -> list:
    """One ``scipy.optimize.minimize(method="L-BFGS-B")`` per row of ``x0 [B, n_free]`` (float64).

    Args:
        history: ``maxcor`` (curvature pairs kept).
        max_iter: ``maxiter``.
        stopping: overrides of :data:`SCIPY_STOPPING` (``ftol``, ``gtol``, ``maxls``).

    Returns:
        the list of SciPy ``OptimizeResult`` (one per seed, in order).
    """
    import scipy.optimize

    unknown = set(stopping) - set(SCIPY_STOPPING)
    if unknown:
        raise ValueError(f"unknown SciPy stopping options {sorted(unknown)}; allowed: {sorted(SCIPY_STOPPING)}")
    fg = numpy_objective(graph)
    options = dict(maxcor=history, maxiter=max_iter, **{**SCIPY_STOPPING, **stopping})
    x0 = np.asarray(x0, dtype=np.float64)
    return [scipy.optimize.minimize(fg, row, jac=True, method="L-BFGS-B", options=options) for row in x0]  # seed by seed: the reference


def scipy_status(result, fun: float, grad: np.ndarray) -> int:
    """Index into :data:`fftorch.solvers.base.STATUS` for a SciPy L-BFGS-B result.

    Non-finite final energy or gradient: ``non_finite``; "projected gradient <= pgtol" (or
    "sufficiently small"): ``converged_grad``; "relative reduction of f <= factr*epsmch":
    ``converged_change``; the iteration limit: ``max_iter``; the evaluation limit: ``max_eval``;
    anything else (abnormal line search termination, rounding errors, step at its bounds):
    ``line_search_failed``. Messages are matched with or without underscores (older SciPy).
    """
    if not (np.isfinite(fun) and np.all(np.isfinite(grad))):
        return NON_FINITE
    msg = str(result.message).upper().replace("_", " ")
    if "PROJECTED GRADIENT" in msg:
        return GRAD
    if "REDUCTION OF F" in msg:
        return CHANGE
    if "ITERATIONS" in msg:
        return MAX_ITER
    if "EVALUATIONS" in msg:
        return MAX_EVAL
    return LS_FAILED


def scipy_lbfgsb(graph: Graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """SciPy's L-BFGS-B, one seed at a time, on the vectorised NumPy energy (:func:`numpy_objective`).

    The external reference: ``maxcor = options.history_size``, ``maxiter = options.max_iter`` and
    SciPy's own stopping rule, the one ``scripts/scipy_baseline.py`` uses (``ftol`` on the relative
    energy reduction, ``gtol`` on ``max |grad|``, ``maxls`` line-search steps; ``maxfun`` SciPy's
    15000). Runs in float64 on the CPU whatever ``x0``'s dtype and device; ``x`` comes back in
    ``x0``'s, ``fun``/``grad_norm`` are of SciPy's float64 solution. SciPy's outcome maps to a
    status by :func:`scipy_status` (``converged_grad``, ``converged_change``,
    ``max_iter``, ``max_eval``, else ``line_search_failed``; ``non_finite``). Seeds are
    independent by construction.

    Params:
        ftol: default 2.2e-9 (SciPy's).
        gtol: default 1e-5 (SciPy's; compare ``options.tolerance_grad`` = 1e-7 of the others).
        maxls: default 20 (SciPy's).

    Uses ``options.history_size`` (>= 1; above ``max_iter`` it runs as ``max_iter``, the same
    result) and ``options.max_iter``. A graph with no free node gives
    ``x0`` with no iteration and ``converged_grad``, like the other solvers.
    """
    options = check_inputs(graph, x0, options)
    p = check_params("scipy-lbfgsb", SCIPY_PARAMS, params)
    if options.history_size < 1:
        raise ValueError(f"scipy-lbfgsb: L-BFGS-B needs history_size (maxcor) >= 1, got {options.history_size}")
    stopping = dict(
        ftol=non_negative("scipy-lbfgsb", "ftol", p["ftol"]),
        gtol=non_negative("scipy-lbfgsb", "gtol", p["gtol"]),
        maxls=positive_int("scipy-lbfgsb", "maxls", p["maxls"]),
    )
    if graph.n_free == 0:  # L-BFGS-B reports an abnormal termination on an empty problem
        return fixed_result(field_objective(graph)[0], x0)
    options = capped_history(options)  # no run keeps more pairs than iterations (tested: same result)
    m, n = options.history_size, graph.n_free
    # L-BFGS-B's workspace per seed (2mn + 5n + 11m^2 + 8m doubles, one seed at a time), the energy's
    # temporaries, and the float64 copies of x0 and the results
    need = (2 * m * n + 5 * n + 11 * m * m + 8 * m + 6 * graph.n_edges + 3 * graph.n_nodes) * 8 + 3 * x0.shape[0] * n * 8
    check_memory(need, "scipy-lbfgsb", f"history {m} x 1 seed x {n} nodes", "cpu")
    x_np = x0.detach().cpu().double().numpy()
    runs = scipy_lbfgsb_runs(graph, x_np, history=options.history_size, max_iter=options.max_iter, **stopping)
    final = [(float(r.fun), r.jac) for r in runs]  # SciPy's fun and jac are those of r.x
    f64 = dict(dtype=torch.float64, device=x0.device)
    i64 = dict(dtype=torch.int64, device=x0.device)
    return OptimizeResult(
        x=torch.from_numpy(np.stack([r.x for r in runs])).to(dtype=x0.dtype, device=x0.device),
        fun=torch.tensor([f for f, _ in final], **f64),
        grad_norm=torch.tensor([np.abs(gr).max(initial=0.0) for _, gr in final], **f64),
        nit=torch.tensor([r.nit for r in runs], **i64),
        nfev=torch.tensor([r.nfev for r in runs], **i64),
        status=torch.tensor([scipy_status(r, f, gr) for r, (f, gr) in zip(runs, final)], **i64),
    )
