"""``torch.optim.LBFGS`` with explicit settings: seed by seed (the reference) or over stacked seeds.

The torch defaults (20 iterations, no line search) stop far from a minimum, so every setting comes
from :class:`~fftorch.solvers.base.LBFGSOptions`. Stacking ``B`` seeds into one parameter couples
them (one step length, one history, one stopping test): see ``docs/lbfgs.md`` section 2.

:func:`torch_lbfgs` takes any objective; :func:`torch_lbfgs_field` (one stack, ``SOLVERS["torch-lbfgs"]``)
and :func:`torch_lbfgs_seedwise_field` (``SOLVERS["torch-lbfgs-seedwise"]``) run it on the frame-field
energy with the registry's interface (:mod:`fftorch.solvers.registry`).
"""

from __future__ import annotations

from dataclasses import fields

import torch

from fftorch.solvers._common import (
    check_inputs,
    check_memory,
    check_options,
    check_params,
    field_eval_bytes,
    fixed_result,
    memory_guard,
    objective_output,
    positive_int,
    seeds_text,
    torch_lbfgs_row_bytes,
)
from fftorch.solvers.base import CHANGE, GRAD, MAX_EVAL, MAX_ITER, NON_FINITE, LBFGSOptions, OptimizeResult
from fftorch.solvers.objective import field_objective

__all__ = ["torch_lbfgs", "torch_lbfgs_field", "torch_lbfgs_seedwise_field", "TORCH_LBFGS_PARAMS", "SEEDWISE_PARAMS"]


def torch_lbfgs(objective, x0: torch.Tensor, options: LBFGSOptions = LBFGSOptions(), *, stacked: bool = False) -> OptimizeResult:
    """Minimise ``objective`` with ``torch.optim.LBFGS``.

    Args:
        objective: ``x [B, n] -> (fun [B], grad [B, n])``; any other output (a ``[B, 1]`` fun, a
            lone tensor) is refused with an error naming what came back.
        x0: ``[B, n]`` starting points.
        options: the settings, passed explicitly to torch.optim.LBFGS (``None``: the defaults).
        stacked: False runs one torch.optim.LBFGS per seed (the honest reference). True runs ONE
            torch.optim.LBFGS on the whole ``[B, n]`` stack with the summed objective: seeds then
            share history, step length, line search and stopping tests, so they are coupled
            (``docs/lbfgs.md`` section 2); the per-seed counters are then the shared ones.

    With ``n = 0`` (nothing to optimise) the result is ``x0`` after one evaluation, with no
    iteration and ``converged_grad``, as :func:`fftorch.lbfgs` reports it. A stack whose
    history (``min(history_size, max_iter)`` pairs of ``[B, n]``) would not fit in the memory
    available is refused (:class:`~fftorch.solvers.base.MemoryLimitError`): the stack cannot be
    split without changing the result.
    """
    return _torch_lbfgs(objective, x0, options, stacked, 0, "torch-lbfgs" if stacked else "torch-lbfgs-seedwise")


def _torch_lbfgs(objective, x0: torch.Tensor, options, stacked: bool, eval_bytes: int, what: str) -> OptimizeResult:
    """:func:`torch_lbfgs`; ``eval_bytes``: what one evaluation allocates per row (0: unknown)."""
    if not isinstance(x0, torch.Tensor) or not x0.is_floating_point():
        raise TypeError(f"x0 must be a floating point tensor [B, n], got {getattr(x0, 'dtype', type(x0).__name__)}")
    if x0.dim() != 2 or x0.shape[0] == 0:
        raise ValueError(f"x0 must be [B, n] with B >= 1, got {list(x0.shape)}")
    options = check_options(options)
    if options.history_size < 1:
        raise ValueError(
            f"torch.optim.LBFGS needs history_size >= 1, got {options.history_size} "
            '(history 0, gradient descent, runs in fftorch.lbfgs or fftorch.solvers.SOLVERS["gd"])'
        )
    b, n = x0.shape
    if n == 0:  # torch.optim.LBFGS cannot take an empty parameter (max() of an empty gradient)
        with memory_guard(what):
            return fixed_result(objective, x0)
    rows = b if stacked else 1
    m = min(options.history_size, options.max_iter)  # pairs torch.optim.LBFGS can keep
    need = rows * (torch_lbfgs_row_bytes(n, m, x0.element_size()) + eval_bytes) + b * (n * x0.element_size() + 40)
    check_memory(need, what, f"history {m} x {seeds_text(rows)} x {n} nodes", x0.device)
    with memory_guard(what):
        if stacked:
            return _run_torch_lbfgs(objective, x0, options)
        parts = [_run_torch_lbfgs(objective, x0[k : k + 1], options) for k in range(b)]  # the reference loops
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
        xd = x.detach()
        fun, grad = objective_output(objective(xd), xd)
        x.grad = grad.detach().to(x.dtype)
        return fun.detach().sum()

    opt.step(closure)
    state = opt.state[x]
    xd = x.detach()
    fun, grad = objective_output(objective(xd), xd)
    fun, grad = fun.detach(), grad.detach()
    b = x.shape[0]
    gmax = grad.abs().amax(dim=1) if grad.numel() else torch.zeros(b, dtype=x.dtype, device=x.device)
    nit, nfev = int(state.get("n_iter", 0)), int(state.get("func_evals", 0))
    finite = bool(torch.isfinite(fun).all() and torch.isfinite(grad).all())
    # torch.optim.LBFGS does not say why it stopped: label in the order of its tests
    if not finite:
        code = NON_FINITE
    elif nit == 0 and gmax.max() <= options.tolerance_grad:
        code = GRAD  # optimal at the start
    elif nit >= options.max_iter:
        code = MAX_ITER
    elif nfev >= options.eval_limit:
        code = MAX_EVAL
    elif gmax.max() <= options.tolerance_grad:
        code = GRAD
    else:
        code = CHANGE
    full = lambda v: torch.full((b,), v, dtype=torch.int64, device=x.device)  # noqa: E731
    return OptimizeResult(x=x.detach(), fun=fun.double(), grad_norm=gmax.double(), nit=full(nit), nfev=full(nfev), status=full(code))


# -- the registry's entries: the frame-field energy of the free angles --------------------------------
#: Parameters of :func:`torch_lbfgs_field`: ``stack`` seeds per torch.optim.LBFGS (``None``: all).
TORCH_LBFGS_PARAMS = dict(stack=None)
SEEDWISE_PARAMS: dict = {}


def torch_lbfgs_field(graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """ONE torch.optim.LBFGS over the stacked seeds of the frame-field energy (coupled seeds).

    Params:
        stack: seeds per torch.optim.LBFGS (default ``None``: all ``B`` seeds in one stack); with
            ``stack=k`` the seeds are cut, in order, into consecutive stacks of ``k`` (the last may
            be shorter), each run on its own: what a sweep's ``torch-lbfgs[stack=k]`` rows are. A
            stack of one is the seed-by-seed reference.

    Uses every field of ``options`` (``history_size >= 1``). The per-seed counters and status are
    those of the seed's stack.
    """
    options = check_inputs(graph, x0, options)
    p = check_params("torch-lbfgs", TORCH_LBFGS_PARAMS, params)
    objective, _ = field_objective(graph)
    eval_bytes = field_eval_bytes(graph, x0.element_size())
    stack = p["stack"]
    if stack is None:
        return _torch_lbfgs(objective, x0, options, True, eval_bytes, "torch-lbfgs")
    stack = positive_int("torch-lbfgs", "stack", stack)
    if stack >= x0.shape[0]:
        return _torch_lbfgs(objective, x0, options, True, eval_bytes, "torch-lbfgs")
    parts = [_torch_lbfgs(objective, x0[k : k + stack], options, True, eval_bytes, "torch-lbfgs") for k in range(0, x0.shape[0], stack)]  # loop over stacks
    return OptimizeResult(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(OptimizeResult)})


def torch_lbfgs_seedwise_field(graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """torch.optim.LBFGS seed by seed on the frame-field energy: the slow, honest reference.

    No parameters; uses every field of ``options`` (``history_size >= 1``).
    """
    options = check_inputs(graph, x0, options)
    check_params("torch-lbfgs-seedwise", SEEDWISE_PARAMS, params)
    objective, _ = field_objective(graph)
    return _torch_lbfgs(objective, x0, options, False, field_eval_bytes(graph, x0.element_size()), "torch-lbfgs-seedwise")
