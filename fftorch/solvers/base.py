"""The types every solver shares: :class:`LBFGSOptions`, :class:`OptimizeResult` and the status codes."""

from __future__ import annotations

from dataclasses import dataclass

import torch


__all__ = ["LBFGSOptions", "OptimizeResult", "STATUS"]

#: Status codes of :class:`OptimizeResult` (``status[b]`` indexes this tuple).
STATUS = (
    "converged_grad",  # max |grad| <= tolerance_grad
    "converged_change",  # step or energy change below tolerance_change
    "max_iter",  # iteration limit reached
    "max_eval",  # evaluation limit reached
    "line_search_failed",  # the line search found no acceptable step
    "non_finite",  # energy or gradient became NaN/inf
)


@dataclass(frozen=True)
class LBFGSOptions:
    """L-BFGS settings shared by every L-BFGS path of the package.

    Attributes:
        history_size: number of curvature pairs kept (``m``); 10 like SciPy's L-BFGS-B default.
            ``0`` is allowed for :func:`fftorch.lbfgs` only: no pair is kept and the direction is
            ``-gamma g`` (gradient descent with L-BFGS's scaling ``gamma = s.y / y.y`` of the last
            step, first step and line search); :func:`torch_lbfgs` needs ``>= 1``.
        max_iter: iteration limit per seed.
        max_eval: evaluation limit per seed (``None``: ``max_iter * 5 // 4``, torch's rule).
        tolerance_grad: stop when ``max |grad| <= tolerance_grad`` (free nodes only).
        tolerance_change: stop when the step ``max |t d|`` or the energy change falls below it.
        line_search: ``"strong_wolfe"`` (c1 = 1e-4, c2 = 0.9, cubic interpolation) or ``"none"``
            (fixed step ``lr``).
        lr: step scale (1 for L-BFGS with a line search).
    """

    history_size: int = 10
    max_iter: int = 2000
    max_eval: int | None = None
    tolerance_grad: float = 1e-7
    tolerance_change: float = 1e-9
    line_search: str = "strong_wolfe"
    lr: float = 1.0

    def __post_init__(self):
        if self.history_size < 0:
            raise ValueError(f"history_size must be >= 0, got {self.history_size}")
        if self.max_iter < 1:
            raise ValueError(f"max_iter must be >= 1, got {self.max_iter}")
        if self.max_eval is not None and self.max_eval < 1:
            raise ValueError(f"max_eval must be >= 1, got {self.max_eval}")
        if self.line_search not in ("strong_wolfe", "none"):
            raise ValueError(f'Invalid line_search "{self.line_search}". Must be one of {{"strong_wolfe", "none"}}')
        if not (self.tolerance_grad >= 0 and self.tolerance_change >= 0):
            raise ValueError("tolerances must be non-negative")

    @property
    def eval_limit(self) -> int:
        return self.max_eval if self.max_eval is not None else self.max_iter * 5 // 4


@dataclass(frozen=True)
class OptimizeResult:
    """Per-seed result of an optimiser.

    Attributes:
        x: ``[B, n]`` final free variables.
        fun: ``[B]`` final objective values.
        grad_norm: ``[B]`` final ``max |grad|``.
        nit: long ``[B]`` iterations.
        nfev: long ``[B]`` objective evaluations.
        status: long ``[B]``, index into :data:`STATUS`.
    """

    x: torch.Tensor
    fun: torch.Tensor
    grad_norm: torch.Tensor
    nit: torch.Tensor
    nfev: torch.Tensor
    status: torch.Tensor

    @property
    def converged(self) -> torch.Tensor:
        """bool ``[B]``: stopped by a tolerance test (gradient or change)."""
        return self.status <= 1

    def status_names(self) -> list[str]:
        return [STATUS[int(s)] for s in self.status.tolist()]
