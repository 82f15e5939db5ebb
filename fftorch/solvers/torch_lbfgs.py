"""``torch.optim.LBFGS`` with explicit settings: seed by seed (the reference) or over stacked seeds.

The torch defaults (20 iterations, no line search) stop far from a minimum, so every setting comes
from :class:`~fftorch.solvers.base.LBFGSOptions`. Stacking ``B`` seeds into one parameter couples
them (one step length, one history, one stopping test): see ``docs/lbfgs.md``.
"""

from __future__ import annotations

from dataclasses import fields

import torch

from fftorch.solvers.base import LBFGSOptions, OptimizeResult

__all__ = ["torch_lbfgs"]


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
