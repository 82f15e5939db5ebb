"""The types every solver shares: the status codes, :class:`LBFGSOptions` and :class:`OptimizeResult`.

The status codes are defined here once, for the torch path (:mod:`fftorch.solvers.lbfgs` and the
other optimisers), the native C backend (:mod:`fftorch.solvers.native`) and the mapping of SciPy's
outcomes (:mod:`fftorch.solvers.scipy_lbfgsb`); their meaning is tabulated in ``docs/lbfgs.md``
section 6.
"""

from __future__ import annotations

import math
import numbers
from collections import Counter
from dataclasses import dataclass

import torch

__all__ = [
    "STATUS",
    "STATUS_MESSAGES",
    "RUNNING",
    "GRAD",
    "CHANGE",
    "MAX_ITER",
    "MAX_EVAL",
    "LS_FAILED",
    "NON_FINITE",
    "LBFGSOptions",
    "OptimizeResult",
    "MemoryLimitError",
]

#: Status codes of :class:`OptimizeResult` (``status[b]`` indexes this tuple).
STATUS = (
    "converged_grad",  # max |grad| <= tolerance_grad
    "converged_change",  # step or energy change below tolerance_change
    "max_iter",  # iteration limit reached
    "max_eval",  # evaluation limit reached
    "line_search_failed",  # the line search found no acceptable step
    "non_finite",  # energy or gradient became NaN/inf
)

#: The integer codes, by name (``STATUS[GRAD] == "converged_grad"``, ...). ``RUNNING`` (-1) marks a
#: seed that has not stopped yet; it never appears in a returned result.
RUNNING = -1
GRAD, CHANGE, MAX_ITER, MAX_EVAL, LS_FAILED, NON_FINITE = range(len(STATUS))

#: One human-readable line per status code (:attr:`OptimizeResult.message`), SciPy-style.
STATUS_MESSAGES = (
    "converged: the largest gradient entry is within tolerance_grad",
    "converged: the step or the energy change fell below the tolerance",
    "stopped: the iteration limit was reached",
    "stopped: the evaluation limit was reached",
    "stopped: the line search found no acceptable step",
    "stopped: the energy or the gradient became NaN or infinite",
)


class MemoryLimitError(MemoryError, ValueError):
    """A solve whose working set would not fit in the memory available, refused before anything
    is allocated (:func:`fftorch.solvers._common.check_memory`, :func:`~fftorch.solvers._common.fit_rows`),
    or an allocation that failed during a solve (:func:`~fftorch.solvers._common.memory_guard`).
    A :class:`MemoryError`, and a :class:`ValueError` since it is the arguments (seeds, history)
    that ask for too much; the message is one line."""


def _status_name(code: int) -> str:
    return STATUS[code] if 0 <= code < len(STATUS) else "running" if code == RUNNING else f"unknown({code})"


#: Largest integer option (history_size, max_iter, max_eval): the native C backend takes int32.
INT32_MAX = 2**31 - 1


def _checked_int(name: str, value, lo: int) -> int:
    """``value`` as a Python int in ``[lo, INT32_MAX]`` (numpy integers accepted; bool and float refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    value = int(value)
    if value < lo:
        raise ValueError(f"{name} must be >= {lo}, got {value}")
    if value > INT32_MAX:
        raise ValueError(f"{name} must be <= {INT32_MAX} (2**31-1), got {value}")
    return value


def _checked_float(name: str, value):
    """``value`` unchanged if it is a finite real number (int or float, numpy ones included; bool refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return value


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
        for name, lo in (("history_size", 0), ("max_iter", 1)):
            object.__setattr__(self, name, _checked_int(name, getattr(self, name), lo))
        if self.max_eval is not None:
            object.__setattr__(self, "max_eval", _checked_int("max_eval", self.max_eval, 1))
        if not isinstance(self.line_search, str) or self.line_search not in ("strong_wolfe", "none"):
            raise ValueError(f'Invalid line_search "{self.line_search}". Must be one of {{"strong_wolfe", "none"}}')
        for name in ("tolerance_grad", "tolerance_change"):
            value = _checked_float(name, getattr(self, name))
            if not value >= 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        lr = _checked_float("lr", self.lr)
        if not lr > 0:
            raise ValueError(f"lr must be a finite number > 0, got {lr!r}")

    @property
    def eval_limit(self) -> int:
        return self.max_eval if self.max_eval is not None else self.max_iter * 5 // 4


@dataclass(frozen=True, repr=False)
class OptimizeResult:
    """Per-seed result of an optimiser (one row per seed, like ``B`` SciPy results side by side).

    Attributes:
        x: ``[B, n]`` final free variables.
        fun: ``[B]`` final objective values.
        grad_norm: ``[B]`` final ``max |grad|``.
        nit: long ``[B]`` iterations.
        nfev: long ``[B]`` objective evaluations.
        status: long ``[B]``, index into :data:`STATUS`.

    ``success`` (bool ``[B]``) and ``message`` (one line per seed) are derived from ``status``,
    as SciPy's ``OptimizeResult`` has them.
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

    @property
    def success(self) -> torch.Tensor:
        """bool ``[B]``, SciPy's name for :attr:`converged`."""
        return self.converged

    @property
    def message(self) -> list[str]:
        """Why each seed stopped, one line per seed (:data:`STATUS_MESSAGES`)."""
        return [STATUS_MESSAGES[s] if 0 <= s < len(STATUS) else _status_name(s) for s in self.status.tolist()]

    def status_names(self) -> list[str]:
        return [STATUS[int(s)] for s in self.status.tolist()]

    def __repr__(self) -> str:
        shape = "x".join(str(d) for d in self.x.shape)
        counts = Counter(_status_name(s) for s in self.status.tolist())
        status = ", ".join(f"{name}: {k}" for name, k in sorted(counts.items(), key=lambda kv: STATUS.index(kv[0]) if kv[0] in STATUS else len(STATUS)))
        b = self.status.numel()
        nit = f"{self.nit.double().mean().item():.1f}" if b else "-"
        dtype = str(self.x.dtype).removeprefix("torch.")
        return f"OptimizeResult(x: {shape} {dtype} on {self.x.device}, success {int(self.success.sum())}/{b}, status {{{status}}}, mean nit {nit})"
