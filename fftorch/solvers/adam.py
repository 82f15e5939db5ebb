"""Adam on the stacked free angles (``SOLVERS["adam"]``): exact per seed, since Adam is per coordinate."""

from __future__ import annotations

import torch

from fftorch._rows import rowamax
from fftorch.graph import Graph
from fftorch.solvers._common import check_inputs, check_params, evaluate, fixed_result, non_negative, positive_int
from fftorch.solvers.base import GRAD, MAX_ITER, NON_FINITE, RUNNING, LBFGSOptions, OptimizeResult
from fftorch.solvers.objective import SOLVER_FORM, field_objective

__all__ = ["adam", "adam_params", "ADAM_PARAMS"]

#: Parameters of :func:`adam` and their defaults.
ADAM_PARAMS = dict(lr=0.01, iters=2000)
#: torch.optim.Adam's default betas and eps.
BETA1, BETA2, EPS = 0.9, 0.999, 1e-8
#: Iterations between the checks whether every seed has stopped (each check reads one value).
CHECK_EVERY = 16


def adam_params(params: dict) -> tuple[float, int]:
    """``(lr, iters)`` from :func:`adam`'s parameters, checked (a ValueError names the bad one);
    the native backend's Adam checks them here too."""
    p = check_params("adam", ADAM_PARAMS, params)
    return non_negative("adam", "lr", p["lr"], positive=True), positive_int("adam", "iters", p["iters"])


def adam(graph: Graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """``torch.optim.Adam`` on the stacked ``[B, n]`` free angles, loss = sum of per-seed energies.

    Adam is per coordinate: its moments, its bias correction and its step act on every entry
    separately, and the gradient of the summed loss with respect to seed ``b``'s angles is seed
    ``b``'s own gradient. So stacking seeds is exact, with no coupling (unlike torch.optim.LBFGS
    on a stack, which shares one step and one history): a seed alone gives the same run as inside
    any batch (tested, bitwise on the CPU).

    The objective is the per-node form (:data:`fftorch.solvers.objective.SOLVER_FORM`: no scatter,
    so no atomic sums on a GPU), and only its gradient is evaluated at each step, in the
    node-major layout ``[n, B]`` that Adam's state keeps (``gradient_t``: the sparse product reads
    and writes it with no transposed copy; the same bits as the row-per-seed gradient, tested).
    Against the edge form with advanced indexing and the energy at every step that Adam used
    first, a step took 2.6 times less time on the coarse duck's primal graph and 1.4 times less on
    its dual (``git show fda361c:scripts/bench_optimizers.py``, section ``solvers``), and the
    node-major layout took 1.1 to 1.3 times less again (``python scripts/bench_optimizers.py
    --section layout``; such ratios move by tens of percent from run to run on a shared machine).

    Each iteration evaluates the gradient at the current point, stops the seeds whose
    ``max |grad| <= options.tolerance_grad`` (status ``converged_grad``: their ``x`` is recorded
    as it is) and takes one Adam step; after ``iters`` steps the rest stop with ``max_iter``. The
    energy is not needed to step: each seed's is evaluated once, at the end, where it stopped
    (rows are independent, so it is bit for bit the value it had there). The step is
    torch.optim.Adam's arithmetic written out (the same bits, tested), with the step count a
    Python number, and every row stays in the batch: the loop has fixed shapes and reads one
    value from the device every :data:`CHECK_EVERY` iterations (whether every seed has stopped),
    which is what a GPU needs. A stopped row keeps stepping, unrecorded, until that check. A seed
    whose gradient becomes non-finite (so does its energy) stops with ``non_finite``. With a
    constant step, Adam hovers near a minimum at a distance set by ``lr`` rather than converging
    to 1e-7, so ``max_iter`` is the usual outcome; ``grad_norm`` says how close it got.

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
    lr, iters = adam_params(params)
    objective, _ = field_objective(graph, SOLVER_FORM)
    if graph.n_free == 0:  # nothing to step: converged at the start
        return fixed_result(objective, x0)
    b, dev = x0.shape[0], x0.device
    i64 = dict(dtype=torch.int64, device=dev)
    # node-major state, [n, B]: the objective's sparse product reads and writes it as it is
    # (``gradient_t``); every other operation is entry by entry, so the layout changes no bit
    x = x0.detach().T.clone(memory_format=torch.contiguous_format)  # a copy even where .T is contiguous (B = 1)
    exp_avg, exp_avg_sq = torch.zeros_like(x), torch.zeros_like(x)
    out_x = x.clone()
    out_g = torch.zeros(b, dtype=torch.float64, device=dev)
    out_k = torch.zeros(b, **i64)
    out_status = torch.full((b,), RUNNING, **i64)
    for k in range(iters + 1):  # loop over iterations, vectorised over seeds: fixed shapes, no host sync
        g = objective.gradient_t(x)  # the energy is not needed to step: it is evaluated at the end
        gmax = rowamax(g.T)  # max |grad| per seed
        status = torch.where(gmax <= options.tolerance_grad, GRAD, MAX_ITER if k == iters else RUNNING)
        status = torch.where(torch.isfinite(gmax), status, NON_FINITE)  # a finite x has a finite energy
        stop = (status != RUNNING) & (out_status == RUNNING)  # stopping now: record this point
        out_x = torch.where(stop, x, out_x)
        out_g = torch.where(stop, gmax, out_g)
        out_k = torch.where(stop, k, out_k)
        out_status = torch.where(stop, status, out_status)
        if k == iters or (k % CHECK_EVERY == CHECK_EVERY - 1 and not bool((out_status == RUNNING).any())):
            break  # the one host sync: every CHECK_EVERY iterations
        # torch.optim.Adam's step (_single_tensor_adam, betas (0.9, 0.999), eps 1e-8), the same
        # arithmetic, with the step count a Python number; stopped rows step on, unrecorded
        step = float(k + 1)
        exp_avg.lerp_(g, 1 - BETA1)
        exp_avg_sq.mul_(BETA2).addcmul_(g, g, value=1 - BETA2)
        bias2_sqrt = (1 - BETA2**step) ** 0.5
        denom = (exp_avg_sq.sqrt() / bias2_sqrt).add_(EPS)
        x.addcdiv_(exp_avg, denom, value=-(lr / (1 - BETA1**step)))
    out_x = out_x.T.contiguous()
    out_f, _ = evaluate(objective, out_x)  # each seed's energy where it stopped (rows are independent)
    return OptimizeResult(x=out_x, fun=out_f, grad_norm=out_g, nit=out_k, nfev=out_k + 1, status=out_status)
