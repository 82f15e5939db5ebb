"""Optimisation of the free angles: the objective on free nodes, and torch.optim.LBFGS seed by seed.

An *objective* maps free variables ``x [B, n]`` to ``(fun [B], grad [B, n])``, one row per seed,
with no coupling between rows. :func:`field_objective` builds it for the frame-field energy with
the boundary held fixed; any other batched function of the same form works with the optimisers.

:func:`torch_lbfgs` runs ``torch.optim.LBFGS`` once per seed, with explicit settings
(:class:`LBFGSOptions`): the torch defaults (20 iterations, no line search) stop far from a minimum.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from .energy import energy_and_grad
from .graph import Graph

__all__ = ["LBFGSOptions", "OptimizeResult", "STATUS", "field_objective", "torch_lbfgs"]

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


def field_objective(graph: Graph, form: str = "gather"):
    """The energy as a function of the free angles, with the boundary at ``graph.boundary_angle``.

    Returns:
        ``(objective, to_full)``: ``objective(x [B, n_free]) -> (energy [B], grad [B, n_free])``
        and ``to_full(x [B, n_free]) -> theta [B, N]``. Rows are independent: any subset of seeds
        may be evaluated.
    """
    free = graph.free_index
    base = graph.boundary_angle.detach()  # [N], free entries overwritten

    def to_full(x: torch.Tensor) -> torch.Tensor:
        full = base.to(x.dtype).expand(x.shape[0], -1).clone()  # [B, N]
        full[:, free] = x
        return full

    def objective(x: torch.Tensor):
        e, g = energy_and_grad(to_full(x), graph, form)
        return e, g[:, free]

    return objective, to_full


def torch_lbfgs(objective, x0: torch.Tensor, options: LBFGSOptions = LBFGSOptions(), *, stacked: bool = False) -> OptimizeResult:
    """Minimise ``objective`` with ``torch.optim.LBFGS``.

    Args:
        objective: ``x [B, n] -> (fun [B], grad [B, n])``.
        x0: ``[B, n]`` starting points.
        options: the settings, passed explicitly to torch.optim.LBFGS.
        stacked: False runs one torch.optim.LBFGS per seed (the honest reference). True runs ONE
            torch.optim.LBFGS on the whole ``[B, n]`` stack with the summed objective: seeds then
            share history, step length, line search and stopping tests, so they are coupled
            (MATH.md section 8); the per-seed counters are then the shared ones.
    """
    if x0.dim() != 2:
        raise ValueError(f"x0 must be [B, n], got {list(x0.shape)}")
    if options.history_size < 1:
        raise ValueError(
            f"torch.optim.LBFGS needs history_size >= 1, got {options.history_size} "
            '(history 0, gradient descent, runs in fftorch.lbfgs or fftorch.optimizers.OPTIMIZERS["gd"])'
        )
    if stacked:
        return _run_torch_lbfgs(objective, x0, options)
    parts = [_run_torch_lbfgs(objective, x0[b : b + 1], options) for b in range(x0.shape[0])]  # the reference loops
    return OptimizeResult(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(OptimizeResult)})


def _run_torch_lbfgs(objective, x0: torch.Tensor, options: LBFGSOptions) -> OptimizeResult:
    x = x0.detach().clone().requires_grad_(True)
    opt = torch.optim.LBFGS(
        [x],
        lr=options.lr,
        max_iter=options.max_iter,
        max_eval=options.eval_limit,
        tolerance_grad=options.tolerance_grad,
        tolerance_change=options.tolerance_change,
        history_size=options.history_size,
        line_search_fn=None if options.line_search == "none" else options.line_search,
    )

    def closure():
        fun, grad = objective(x.detach())
        x.grad = grad.to(x.dtype)
        return fun.sum()

    opt.step(closure)
    state = opt.state[x]
    fun, grad = objective(x.detach())
    b = x.shape[0]
    gmax = grad.abs().amax(dim=1) if grad.numel() else torch.zeros(b, dtype=x.dtype, device=x.device)
    nit, nfev = int(state.get("n_iter", 0)), int(state.get("func_evals", 0))
    finite = bool(torch.isfinite(fun).all() and torch.isfinite(grad).all())
    # torch.optim.LBFGS does not say why it stopped: label in the order of its tests
    if not finite:
        code = 5
    elif nit == 0 and gmax.max() <= options.tolerance_grad:
        code = 0  # optimal at the start
    elif nit >= options.max_iter:
        code = 2
    elif nfev >= options.eval_limit:
        code = 3
    elif gmax.max() <= options.tolerance_grad:
        code = 0
    else:
        code = 1
    full = lambda v: torch.full((b,), v, dtype=torch.int64, device=x.device)  # noqa: E731
    return OptimizeResult(x=x.detach(), fun=fun.detach(), grad_norm=gmax, nit=full(nit), nfev=full(nfev), status=full(code))
