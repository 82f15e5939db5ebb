"""Solvers of the frame-field problem: one file per method, one dispatcher (:func:`solve`)."""

from fftorch.solvers.base import STATUS, LBFGSOptions, OptimizeResult
from fftorch.solvers.solve import SolveResult, solve

__all__ = ["STATUS", "LBFGSOptions", "OptimizeResult", "SolveResult", "solve"]
