"""Solvers of the frame-field problem: one file per method, one registry, one dispatcher.

* :func:`solve` (``dispatch.py``) runs any method by name from an initialisation and returns a
  :class:`SolveResult`;
* :data:`SOLVERS` (``registry.py``) maps each name to a :class:`Solver`; :func:`get_solver` looks
  one up with an error that lists the valid names;
* ``base.py``: :class:`LBFGSOptions`, :class:`OptimizeResult` and the status codes :data:`STATUS`,
  shared by every method, the native backend and the SciPy mapping;
* one module per method: ``lbfgs.py`` (per-seed L-BFGS, :func:`fftorch.lbfgs`, and ``gd``, its
  history-0 case), ``line_search.py`` (its strong Wolfe line search), ``torch_lbfgs.py``,
  ``adam.py``, ``smooth.py``, ``newton.py``, ``scipy_lbfgsb.py``, ``dedicated.py``, and
  ``native/`` (the C backend of ``lbfgs``);
* ``objective.py``: :func:`field_objective`, the energy as a function of the free angles.

The functions named like their module (``lbfgs``, ``torch_lbfgs``, ``adam``, ...) are not
re-exported here, so that ``fftorch.solvers.lbfgs`` stays the module; import them from it
(``from fftorch.solvers.lbfgs import lbfgs``, or use ``fftorch.lbfgs``).
"""

from fftorch.solvers.base import STATUS, LBFGSOptions, OptimizeResult
from fftorch.solvers.dedicated import DedicatedResult, solve_dedicated
from fftorch.solvers.objective import field_objective
from fftorch.solvers.registry import SOLVERS, Solver, get_solver
from fftorch.solvers.dispatch import BACKENDS, METHODS, SolveResult, lbfgs_from, solve

__all__ = [
    "solve",
    "lbfgs_from",
    "SolveResult",
    "SOLVERS",
    "Solver",
    "get_solver",
    "METHODS",
    "BACKENDS",
    "LBFGSOptions",
    "OptimizeResult",
    "STATUS",
    "field_objective",
    "solve_dedicated",
    "DedicatedResult",
]
