"""External reference: SciPy's L-BFGS-B, seed by seed, on a vectorised NumPy energy.

This is the baseline a user would reach for: one ``scipy.optimize.minimize(method="L-BFGS-B")``
per seed, in float64, on the energy and gradient computed with ``np.sin`` per edge and two
``np.bincount`` scatters. ``scripts/scipy_baseline.py`` and ``OPTIMIZERS["scipy-lbfgsb"]``
(:mod:`fftorch.optimizers`) both run it from here.

SciPy's stopping rule (:data:`SCIPY_STOPPING`) is its own, not :class:`~fftorch.optim.LBFGSOptions`':
``ftol`` on the relative energy reduction, ``gtol`` on the largest gradient entry, ``maxls`` line
search steps (Moré-Thuente, ``c1 = 1e-3``).
"""

from __future__ import annotations

import numpy as np

from fftorch.graph import Graph
from fftorch.solvers.base import STATUS

__all__ = ["SCIPY_STOPPING", "numpy_objective", "scipy_lbfgsb_runs", "scipy_status"]

#: SciPy's default stopping rule for L-BFGS-B (what ``scripts/scipy_baseline.py`` has always used).
SCIPY_STOPPING = dict(ftol=2.2e-9, gtol=1e-5, maxls=20)


def numpy_objective(graph: Graph):
    """``fg(x) -> (fun, grad)`` of the free angles ``x [n_free]``, NumPy float64, for one seed.

    The boundary is held at ``graph.boundary_angle``; the values equal :func:`fftorch.energy_and_grad`'s
    (``4 sin^2(2 d)`` per edge, gradient ``8 sin(4 d)`` scattered with ``np.bincount``).
    """
    i, j = graph.edge_index.cpu().numpy()
    free = graph.free_index.cpu().numpy()
    n = graph.n_nodes
    base = graph.boundary_angle.detach().cpu().double().numpy().copy()

    def fg(x):
        theta = base.copy()
        theta[free] = x
        d4 = 4.0 * (theta[i] - theta[j])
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
    """Index into :data:`fftorch.optim.STATUS` for a SciPy L-BFGS-B result.

    Non-finite final energy or gradient: ``non_finite``; "projected gradient <= pgtol" (or
    "sufficiently small"): ``converged_grad``; "relative reduction of f <= factr*epsmch":
    ``converged_change``; the iteration limit: ``max_iter``; the evaluation limit: ``max_eval``;
    anything else (abnormal line search termination, rounding errors, step at its bounds):
    ``line_search_failed``. Messages are matched with or without underscores (older SciPy).
    """
    if not (np.isfinite(fun) and np.all(np.isfinite(grad))):
        return STATUS.index("non_finite")
    msg = str(result.message).upper().replace("_", " ")
    if "PROJECTED GRADIENT" in msg:
        return STATUS.index("converged_grad")
    if "REDUCTION OF F" in msg:
        return STATUS.index("converged_change")
    if "ITERATIONS" in msg:
        return STATUS.index("max_iter")
    if "EVALUATIONS" in msg:
        return STATUS.index("max_eval")
    return STATUS.index("line_search_failed")
