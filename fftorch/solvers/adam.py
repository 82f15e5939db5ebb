"""Adam on the stacked free angles (``SOLVERS["adam"]``): exact per seed, since Adam is per coordinate."""

from __future__ import annotations

import torch

from fftorch._rows import rowamax
from fftorch.graph import Graph
from fftorch.solvers._common import Outputs, check_inputs, check_params, evaluate, non_negative, positive_int
from fftorch.solvers.base import GRAD, MAX_ITER, NON_FINITE, RUNNING, LBFGSOptions, OptimizeResult
from fftorch.solvers.objective import field_objective

__all__ = ["adam", "ADAM_PARAMS"]

#: Parameters of :func:`adam` and their defaults.
ADAM_PARAMS = dict(lr=0.01, iters=2000)


def adam(graph: Graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """``torch.optim.Adam`` on the stacked ``[B, n]`` free angles, loss = sum of per-seed energies.

    Adam is per coordinate: its moments, its bias correction and its step act on every entry
    separately, and the gradient of the summed loss with respect to seed ``b``'s angles is seed
    ``b``'s own gradient. So stacking seeds is exact, with no coupling (unlike torch.optim.LBFGS
    on a stack, which shares one step and one history): a seed alone gives the same run as inside
    any batch (tested, bitwise on the CPU).

    Each iteration evaluates the energy and gradient at the current point, stops the seeds whose
    ``max |grad| <= options.tolerance_grad`` (status ``converged_grad``: their ``x`` is recorded
    and no longer changes, their rows are not evaluated again) and takes one Adam step on the
    others; after ``iters`` steps the rest stop with ``max_iter``. A seed whose energy or gradient
    becomes non-finite stops with ``non_finite``. With a constant step, Adam hovers near a
    minimum at a distance set by ``lr`` rather than converging to 1e-7, so ``max_iter`` is the usual
    outcome; ``grad_norm`` says how close it got.

    Params:
        lr: Adam's step size in radians (default 0.01; betas (0.9, 0.999), eps 1e-8: torch's).
        iters: number of Adam steps (default 2000; ``nfev = nit + 1``).

    How the defaults were chosen (``scripts/compare_optimizers.py``, ``../shared/meshes/duck.obj``,
    8 random starts, mean final energy primal / dual): lr 0.005: 421.8 / 384.2 after 1000 steps,
    362.5 / 357.1 after 3000, 361.6 / 357.1 after 6000 (still descending); lr 0.01: 371.6 / 363.8
    after 1000, 356.6 / 357.8 after 2000, 356.4 / 357.8 after 6000 (flat from 2000 on); lr 0.02
    and 0.05: no better after 6000 steps and noisier (final ``max |grad|`` 0.3-1 against 0.05-0.2);
    lr 0.1: 365.6 / 353.0 at 3000 with ``max |grad|`` about 2. So 0.01 with 2000 steps (about
    1.3-2.6 s for 8 seeds on one CPU thread) reaches the plateau of its energy.

    Uses ``options.tolerance_grad`` only.
    """
    options = check_inputs(graph, x0, options)
    p = check_params("adam", ADAM_PARAMS, params)
    lr = non_negative("adam", "lr", p["lr"], positive=True)
    iters = positive_int("adam", "iters", p["iters"])
    objective, _ = field_objective(graph)
    b, dev = x0.shape[0], x0.device
    out = Outputs(x0)
    x = x0.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([x], lr=lr, foreach=False)
    active = torch.ones(b, dtype=torch.bool, device=dev)
    grad = torch.zeros_like(x0)
    for k in range(iters + 1):  # loop over iterations, vectorised over seeds
        idx = torch.nonzero(active).reshape(-1)  # one host sync per iteration
        if idx.numel() == 0:
            break
        xa = x.detach().index_select(0, idx)
        f, g = evaluate(objective, xa)
        gmax = rowamax(g)
        status = torch.where(gmax <= options.tolerance_grad, GRAD, RUNNING)
        if k == iters:
            status = torch.where(status == RUNNING, MAX_ITER, status)
        status = torch.where(torch.isfinite(f) & torch.isfinite(gmax), status, NON_FINITE)
        stop = status != RUNNING
        if bool(stop.any()):
            s = torch.nonzero(stop).reshape(-1)
            out.write(idx[s], xa[s], f[s], gmax[s], torch.full_like(s, k), torch.full_like(s, k + 1), status[s])
            active[idx[s]] = False
            idx, g = idx[~stop], g[~stop]
        if k == iters or idx.numel() == 0:
            break
        grad.zero_()
        grad.index_copy_(0, idx, g)  # stopped rows get a zero gradient; their output is already written
        x.grad = grad
        opt.step()
    return out.result()
