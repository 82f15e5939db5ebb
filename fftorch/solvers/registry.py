"""Every solver of the frame-field problem by name: one dict, :data:`SOLVERS`.

A seeded solver (every one but ``dedicated``) is called as::

    result = SOLVERS[name].fn(graph, x0, options, **params)   # -> OptimizeResult

with ``graph`` a :class:`fftorch.Graph`, ``x0 [B, n_free]`` the starting free angles (columns in
``graph.free_index`` order; the boundary stays at ``graph.boundary_angle``, as in
:func:`fftorch.solvers.objective.field_objective`), ``options`` a
:class:`~fftorch.solvers.base.LBFGSOptions` or ``None`` (each solver reads the fields named below)
and ``params`` the solver's own parameters, whose names and defaults are ``SOLVERS[name].defaults``
(an unknown one raises a ValueError naming the allowed ones). The result has one row per seed:
``x`` in ``x0``'s dtype and device; ``fun`` and ``grad_norm = max |grad|`` float64, of the returned
``x``; ``nit``, ``nfev``; ``status`` indexing :data:`~fftorch.solvers.base.STATUS`. The solver
``dedicated`` takes no start (``seeded=False``): ``SOLVERS["dedicated"].fn(graph)`` returns one
field. :func:`fftorch.solve` runs any of them from an initialisation.

======================== ==========================================  ============================  ==========================
name                     method                                      params (defaults)             options fields used
======================== ==========================================  ============================  ==========================
``dedicated``            relaxed linear solve (``docs/dedicated.md``) none                         none
``lbfgs``                batched per-seed L-BFGS (:func:`fftorch.     ``chunk_size="auto"``,        all
                         lbfgs`); also a native C backend            ``progress=False``,
                                                                     ``schedule="auto"``
``gd``                   the same with history ``m = 0``: direction  ``chunk_size="auto"``,        all but ``history_size``
                         ``-gamma g``, same line search and tests;   ``progress=False``,           (forced to 0)
                         also on the native C backend                ``schedule="auto"``
``torch-lbfgs``          ONE torch.optim.LBFGS over stacked seeds    ``stack=None`` (all seeds)    all
                         (couples them; ``docs/lbfgs.md`` section 2)
``torch-lbfgs-seedwise`` torch.optim.LBFGS seed by seed (reference)  none                          all
``adam``                 ``torch.optim.Adam`` on the stacked seeds;  ``lr=0.01``, ``iters=2000``   ``tolerance_grad``
                         also on the native C backend
``smooth``               nonlinear smoothing: each free node to the  ``mode="gauss-seidel"``,      none
                         4-fold average of its neighbours; also on   ``iters=5000``, ``tol=1e-9``
                         the native C backend
``newton``               truncated Newton-CG (exact sparse Hessian,  ``max_iter=200``,             ``tolerance_grad``,
                         Steihaug-style CG, Armijo backtracking);    ``cg_iter=50``,               ``tolerance_change``
                         also on the native C backend
                                                                     ``schedule="auto"``
``scipy-lbfgsb``         SciPy L-BFGS-B seed by seed, NumPy float64  ``ftol=2.2e-9``,              ``history_size`` (maxcor),
                                                                     ``gtol=1e-5``, ``maxls=20``   ``max_iter``
``start``                the start itself, evaluated (no iteration:  none                          ``tolerance_grad`` (status)
                         ``start:front`` is the front's own field)
======================== ==========================================  ============================  ==========================

Per-seed independence: every solver but ``torch-lbfgs`` keeps its state per seed and no row's
arithmetic reads another row, so a seed gives the same result alone as inside any batch (tested);
``scipy-lbfgsb`` and ``torch-lbfgs-seedwise`` run seed by seed by construction. ``torch-lbfgs``
couples the seeds of a stack on purpose (it is what a user of torch.optim.LBFGS would write).
Every solver takes a graph with no free node (``x0 [B, 0]``) and returns ``x0`` with ``nit`` 0 and
``converged_grad``; the L-BFGS paths run a ``history_size`` above ``max_iter`` as ``max_iter`` (the
same result) and plan their memory (:func:`fftorch.solve`). The
defaults were chosen on ``../shared/meshes/duck.obj`` (both graphs, 8 random starts; each
function's docstring gives the numbers; ``scripts/compare_optimizers.py`` reruns them).

Adding an optimiser: write one module ``fftorch/solvers/NAME.py`` with a function
``fn(graph, x0, options=None, **params) -> OptimizeResult`` (check the inputs and parameters with
:mod:`fftorch.solvers._common`, evaluate :func:`~fftorch.solvers.objective.field_objective`, keep
rows independent) and add one line to :data:`SOLVERS`.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Callable, Mapping

from fftorch.solvers import native
from fftorch.solvers.adam import ADAM_PARAMS, adam
from fftorch.solvers.dedicated import solve_dedicated
from fftorch.solvers.lbfgs import GD_PARAMS, LBFGS_PARAMS, gd, lbfgs_field
from fftorch.solvers.newton import NEWTON_PARAMS, newton
from fftorch.solvers.scipy_lbfgsb import SCIPY_PARAMS, scipy_lbfgsb
from fftorch.solvers.smooth import SMOOTH_PARAMS, smooth
from fftorch.solvers.start import START_PARAMS, start
from fftorch.solvers.torch_lbfgs import SEEDWISE_PARAMS, TORCH_LBFGS_PARAMS, torch_lbfgs_field, torch_lbfgs_seedwise_field

__all__ = ["Solver", "SOLVERS", "RUNTIME", "get_solver"]

#: Keywords of :func:`fftorch.solve` that it passes to a solver whose ``defaults`` name them (the
#: others ignore them). They change how a run is carried out, never its result.
RUNTIME = ("chunk_size", "progress", "schedule")


@dataclass(frozen=True)
class Solver:
    """One entry of :data:`SOLVERS`.

    Attributes:
        fn: ``fn(graph, x0 [B, n_free], options=None, **params) -> OptimizeResult``; with
            ``seeded=False``, ``fn(graph, **params)`` returning an object whose ``theta [N]`` is
            the one solution.
        defaults: the solver's parameters and their defaults (read-only).
        description: one line for listings.
        seeded: whether the solver starts from an initial field (``init``, ``seeds``).
        native: the C implementation of the same method
            (``native(graph, x0, options, *, threads, progress) -> OptimizeResult``, see
            :mod:`fftorch.solvers.native`), or ``None``.
    """

    fn: Callable
    defaults: Mapping[str, Any]
    description: str
    seeded: bool = True
    native: Callable | None = None

    def __post_init__(self):
        object.__setattr__(self, "defaults", MappingProxyType(self.defaults))


#: name -> :class:`Solver`; :func:`fftorch.solve` runs each of them.
SOLVERS: dict[str, Solver] = {
    "dedicated": Solver(solve_dedicated, {}, "relaxed linear solve, normalised (no start, no seed)", seeded=False),
    "lbfgs": Solver(lbfgs_field, LBFGS_PARAMS, "batched L-BFGS with per-seed state (torch or native backend)", native=native.lbfgs_field),
    "gd": Solver(gd, GD_PARAMS, "per-seed L-BFGS with history 0: scaled gradient descent, strong Wolfe (torch or native backend)", native=native.gd_field),
    "torch-lbfgs": Solver(torch_lbfgs_field, TORCH_LBFGS_PARAMS, "ONE torch.optim.LBFGS over the stacked seeds (couples them)"),
    "torch-lbfgs-seedwise": Solver(torch_lbfgs_seedwise_field, SEEDWISE_PARAMS, "torch.optim.LBFGS seed by seed (the reference)"),
    "adam": Solver(adam, ADAM_PARAMS, "torch.optim.Adam's arithmetic on the stacked seeds, exact per seed (torch or native backend)", native=native.adam_field),
    "smooth": Solver(smooth, SMOOTH_PARAMS, "local nonlinear smoothing, Gauss-Seidel or Jacobi (torch or native backend)", native=native.smooth_field),
    "newton": Solver(newton, NEWTON_PARAMS, "truncated Newton-CG with the exact sparse Hessian (torch or native backend)", native=native.newton_field),
    "scipy-lbfgsb": Solver(scipy_lbfgsb, SCIPY_PARAMS, "SciPy L-BFGS-B seed by seed, NumPy float64"),
    "start": Solver(start, START_PARAMS, "the start itself, evaluated: no iteration (start:front is the front's field)"),
}


def get_solver(name: str) -> Solver:
    """``SOLVERS[name]``; a ValueError lists the valid names."""
    try:
        return SOLVERS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown method {name!r}; valid: {', '.join(SOLVERS)}") from None
