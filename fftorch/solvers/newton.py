"""Truncated Newton (Newton-CG, ``SOLVERS["newton"]``) with the exact sparse Hessian, per seed."""

from __future__ import annotations

import torch

from fftorch._rows import put_columns, rowamax, rowdot, take_columns
from fftorch.energy import curvature_product, edge_curvature, hessian_operator
from fftorch.graph import Graph
from fftorch.solvers._common import Outputs, check_inputs, check_params, check_schedule, evaluate, positive_int
from fftorch.solvers.base import CHANGE, GRAD, LS_FAILED, MAX_ITER, NON_FINITE, RUNNING, LBFGSOptions, OptimizeResult
from fftorch.solvers.objective import field_objective

__all__ = ["newton", "newton_params", "NEWTON_PARAMS"]

#: Parameters of :func:`newton` and their defaults.
NEWTON_PARAMS = dict(max_iter=200, cg_iter=50, schedule="auto")
#: Steps between the masked schedule's reads from the device.
CHECK_EVERY = 16
# masked schedule: what a row does in a step
_START, _CG, _LS, _DONE = 0, 1, 2, 3

ARMIJO_C1 = 1e-4  # newton: sufficient decrease constant
BACKTRACK = 0.5  # newton: step reduction per rejected trial
MAX_BACKTRACK = 40  # newton: trials per line search (0.5**40 ~ 1e-12)


def newton_params(params: dict, device) -> tuple[int, int, str]:
    """``(max_iter, cg_iter, schedule)`` from :func:`newton`'s parameters, checked, the schedule
    resolved for ``device``; the native backend's Newton checks them here too."""
    p = check_params("newton", NEWTON_PARAMS, params)
    max_iter = positive_int("newton", "max_iter", p["max_iter"])
    cg_iter = positive_int("newton", "cg_iter", p["cg_iter"])
    return max_iter, cg_iter, check_schedule(p["schedule"], device, "newton")


def newton(graph: Graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """Truncated Newton (Newton-CG) with the exact sparse Hessian of the energy, per seed.

    Every iteration, for each seed: the edge curvatures ``32 cos(4 d)`` at the current point give
    the exact Hessian ``H`` restricted to the free nodes as an operator
    (:func:`fftorch.energy.hessian_operator`: one gather and two scatters per product, batched over
    seeds); conjugate gradients on ``H p = -g`` from ``p = 0`` stop when the residual is below
    ``eta |g|`` with the forcing term ``eta = min(0.5, sqrt(|g|))`` (Euclidean norms; superlinear
    convergence), after ``cg_iter`` steps, or at the first direction ``d`` with ``d.Hd <= 0``
    (negative curvature, Steihaug): the last iterate is then used, or ``-g`` if that happens at the
    first CG step. A backtracking Armijo line search (``c1 = 1e-4``, halving from ``t = 1``, at most
    40 trials; a trial within ``16 eps |f|`` of the Armijo bound, ``eps`` of the field's dtype, is
    accepted, because near a minimum the predicted decrease is below the energy's rounding error)
    takes the step. Every seed has its own CG state, step and line search (masks), and
    a finished seed leaves the working set: a seed gives the same result alone as in a batch.

    Stopping tests after each step, in the order of :func:`fftorch.lbfgs`'s: ``max_iter``;
    ``max |g| <= options.tolerance_grad`` (``converged_grad``, also tested at the start);
    ``max |t p| <= options.tolerance_change`` or ``|f - f_prev| < options.tolerance_change``
    (``converged_change``); no descent (``g.p > -options.tolerance_change``) stops before the line
    search (``converged_change``); no acceptable step (``line_search_failed``, x kept);
    non-finite values (``non_finite``). ``nfev`` counts energy evaluations (the start, the line
    search trials), not Hessian-vector products (at most ``cg_iter`` per iteration).

    Params:
        max_iter: Newton iteration limit (default 200).
        cg_iter: CG steps per Newton iteration (default 50).
        schedule: ``"compact"`` (every row in flight through an iteration together, CG and line
            search on the rows still running: a host sync per CG step and per trial, the CPU's
            choice), ``"masked"`` (fixed shapes: every step takes each row one CG step or one
            line-search trial, whichever it is at, with one Hessian product and one energy
            evaluation over all rows, and reads from the device once every ``CHECK_EVERY``
            steps: a GPU's choice) or ``"auto"`` (compact on the CPU). The runs are bitwise
            the same (tested).

    How the defaults were chosen (``duck.obj``, 8 random starts): with ``cg_iter`` 25, 50, 100 or
    400 the runs end at the same energies (mean 358.90 primal, 360.60 dual) after 68-119 and
    50-85 Newton iterations (0.6-0.9 s for 8 seeds); CG mostly stops on the forcing term or on
    negative curvature well before 50 steps; ``cg_iter=10`` needs more iterations on the dual
    graph (68-116). ``max_iter=200`` is well above the 119 needed there.

    Uses ``options.tolerance_grad`` and ``options.tolerance_change``.
    """
    options = check_inputs(graph, x0, options)
    max_iter, cg_iter, schedule = newton_params(params, x0.device)
    if schedule == "masked":
        return _newton_masked(graph, x0, options, max_iter, cg_iter)
    objective, to_full = field_objective(graph)
    free = graph.free_index
    out = Outputs(x0)
    dev, dt = x0.device, x0.dtype
    slack = 16 * torch.finfo(dt).eps
    seeds = torch.arange(x0.shape[0], device=dev)
    x = x0.detach().clone()
    f, g = evaluate(objective, x)
    nit = torch.zeros(seeds.numel(), dtype=torch.int64, device=dev)
    nfev = torch.ones_like(nit)
    gmax = rowamax(g)
    status = torch.where(gmax <= options.tolerance_grad, GRAD, RUNNING)
    status = torch.where(torch.isfinite(f) & torch.isfinite(gmax), status, NON_FINITE)
    while True:
        fin = status != RUNNING
        idx = torch.nonzero(fin).reshape(-1)  # one host sync per iteration
        if idx.numel():
            out.write(seeds[idx], x[idx], f[idx], rowamax(g[idx]), nit[idx], nfev[idx], status[idx])
            keep = torch.nonzero(~fin).reshape(-1)
            seeds, x, f, g, nit, nfev = seeds[keep], x[keep], f[keep], g[keep], nit[keep], nfev[keep]
        if seeds.numel() == 0:
            break
        w = seeds.numel()
        nit = nit + 1
        op = hessian_operator(to_full(x), graph)
        n_all = graph.n_nodes

        def hvp(v):  # H_FF v for v [W, n_free]
            v_full = torch.zeros(w, n_all, dtype=dt, device=dev)
            return take_columns(op(put_columns(v_full, free, v)), free)

        d = _steihaug_cg(hvp, g, cg_iter)
        gtd = rowdot(g, d).double()  # [W]
        no_descent = gtd > -options.tolerance_change
        # backtracking Armijo, per seed, with a rounding allowance on the energy (near a minimum the
        # predicted decrease falls below the energy's rounding error and exact Armijo would fail)
        t = torch.ones(w, dtype=torch.float64, device=dev)
        searching = ~no_descent
        accepted = torch.zeros_like(searching)
        f_new, g_new = f.clone(), g.clone()
        for _ in range(MAX_BACKTRACK):  # loop over trials, vectorised over seeds
            rows = torch.nonzero(searching).reshape(-1)
            if rows.numel() == 0:
                break
            xt = x[rows] + t[rows].to(dt)[:, None] * d[rows]
            ft, gt = evaluate(objective, xt)
            nfev = nfev.index_add(0, rows, torch.ones_like(rows))
            ok = ft <= f[rows] + ARMIJO_C1 * t[rows] * gtd[rows] + slack * f[rows].abs()  # False for NaN
            f_new[rows] = torch.where(ok, ft, f_new[rows])
            g_new[rows] = torch.where(ok[:, None], gt, g_new[rows])
            accepted[rows] = ok
            searching[rows] = ~ok
            t[rows] = torch.where(ok, t[rows], t[rows] * BACKTRACK)
        failed = searching  # still searching after MAX_BACKTRACK trials
        stepped = accepted
        x = torch.where(stepped[:, None], x + t.to(dt)[:, None] * d, x)
        f_prev = f
        f = torch.where(stepped, f_new, f)
        g = torch.where(stepped[:, None], g_new, g)
        status = _stopping([(no_descent, CHANGE), (failed, LS_FAILED)], nit >= max_iter, g, rowamax(d) * t, f, f_prev, options)
    return out.result()


def _steihaug_cg(hvp, g: torch.Tensor, cg_iter: int) -> torch.Tensor:
    """Approximate Newton direction per row: CG on ``H p = -g`` (see :func:`newton`)."""
    gnorm = rowdot(g, g).sqrt()  # [W]
    tol = torch.clamp(gnorm.sqrt(), max=0.5) * gnorm  # eta |g|
    z = torch.zeros_like(g)
    r = g.clone()  # residual H z + g
    d = -r
    rr = rowdot(r, r)
    p = -g  # the answer for rows with negative curvature at the first step
    active = torch.ones(g.shape[0], dtype=torch.bool, device=g.device)
    for j in range(cg_iter):  # loop over CG steps, vectorised over rows
        z, r, d, rr, p, active = _cg_step(d, hvp(d), z, r, rr, p, active, tol, j > 0)
        if not bool(active.any()):  # one host sync per CG step
            break
    return torch.where(active[:, None], z, p)  # rows that used every CG step take the last iterate


def _cg_step(d, hd, z, r, rr, p, active, tol, later):
    """One CG step on ``H p = -g`` for the ``active`` rows, ``hd = H d``; ``later`` (a bool, or one
    per row) says the step is not a row's first, where negative curvature takes the iterate ``z``
    rather than ``-g``. Returns ``(z, r, d, rr, p, active)``: rows that meet negative curvature or
    the forcing term leave ``active`` with their answer in ``p``; inactive rows keep their state."""
    dhd = rowdot(d, hd)
    neg = active & (dhd <= 0)
    p = torch.where((neg & later)[:, None], z, p)
    active = active & ~neg
    alpha = torch.where(active, rr / dhd, torch.zeros_like(rr))
    z = torch.where(active[:, None], z + alpha[:, None] * d, z)
    r_new = r + alpha[:, None] * hd
    rr_new = rowdot(r_new, r_new)
    conv = active & (rr_new.sqrt() < tol)
    p = torch.where(conv[:, None], z, p)
    active = active & ~conv
    beta = torch.where(active, rr_new / rr, torch.zeros_like(rr))
    d = torch.where(active[:, None], -r_new + beta[:, None] * d, d)
    r = torch.where(active[:, None], r_new, r)
    rr = torch.where(active, rr_new, rr)
    return z, r, d, rr, p, active


def _stopping(leading, at_limit, g, step, f, f_prev, options) -> torch.Tensor:
    """The status after a step: the ``leading`` ``(condition, status)`` tests, then the iteration
    limit, ``max |g|``, the step and the energy change, in :func:`fftorch.lbfgs`'s order; the first
    that holds decides; non-finite values are ``non_finite``."""
    gmax = rowamax(g)
    tests = [
        *leading,
        (at_limit, MAX_ITER),
        (gmax <= options.tolerance_grad, GRAD),
        (step <= options.tolerance_change, CHANGE),
        ((f - f_prev).abs() < options.tolerance_change, CHANGE),
    ]
    status = torch.full(f.shape, RUNNING, dtype=torch.int64, device=f.device)
    decided = torch.zeros(f.shape, dtype=torch.bool, device=f.device)
    for cond, code in tests:
        hit = ~decided & cond
        status = torch.where(hit, code, status)
        decided = decided | hit
    return torch.where(torch.isfinite(f) & torch.isfinite(gmax), status, NON_FINITE)


def _newton_masked(graph: Graph, x0: torch.Tensor, options: LBFGSOptions, max_iter: int, cg_iter: int) -> OptimizeResult:
    """:func:`newton` on the masked schedule: a per-row state machine with fixed shapes.

    Each row is at the start of an iteration (the edge curvatures at ``x`` and a fresh CG state),
    in CG (one step per global step, :func:`_steihaug_cg`'s arithmetic with the row's own step
    index), or in the backtracking search (one trial per global step). Every step computes one
    Hessian product and one energy evaluation over all rows, and each row uses the one it needs.
    Finished rows freeze; every ``CHECK_EVERY`` steps one read writes them out and drops them.
    """
    objective, to_full = field_objective(graph)
    free, n_all = graph.free_index, graph.n_nodes
    out = Outputs(x0)
    dev, dt = x0.device, x0.dtype
    slack = 16 * torch.finfo(dt).eps
    i64 = dict(dtype=torch.int64, device=dev)
    seeds = torch.arange(x0.shape[0], device=dev)
    x = x0.detach().clone()
    f, g = evaluate(objective, x)
    w = seeds.numel()
    nit = torch.zeros(w, **i64)
    nfev = torch.ones_like(nit)
    gmax = rowamax(g)
    status = torch.where(gmax <= options.tolerance_grad, GRAD, RUNNING)
    status = torch.where(torch.isfinite(f) & torch.isfinite(gmax), status, NON_FINITE)
    phase = torch.where(status == RUNNING, _START, _DONE)
    curvature = torch.zeros(w, graph.n_edges, dtype=dt, device=dev)
    z, r, cd, p, newton_d = (torch.zeros_like(g) for _ in range(5))
    f64 = dict(dtype=torch.float64, device=dev)
    rr, tol = torch.zeros(w, dtype=g.dtype, device=dev), torch.zeros(w, dtype=g.dtype, device=dev)
    j = torch.zeros(w, **i64)  # CG steps taken in this iteration
    t, gtd = torch.ones(w, **f64), torch.zeros(w, **f64)
    k = torch.zeros(w, **i64)  # line-search trials in this iteration
    rows = lambda m: m[:, None]  # noqa: E731
    steps = 0
    while True:
        # -- rows that begin an iteration: curvatures at x, a fresh CG state
        start = phase == _START
        nit = nit + start.to(torch.int64)
        curvature = torch.where(rows(start), edge_curvature(to_full(x), graph), curvature)
        gg = rowdot(g, g)
        gnorm = gg.sqrt()
        tol = torch.where(start, torch.clamp(gnorm.sqrt(), max=0.5) * gnorm, tol)
        z = torch.where(rows(start), torch.zeros_like(z), z)
        r = torch.where(rows(start), g, r)
        cd = torch.where(rows(start), -g, cd)
        rr = torch.where(start, gg, rr)
        p = torch.where(rows(start), -g, p)
        j = torch.where(start, 0, j)
        phase = torch.where(start, _CG, phase)
        # -- one CG step on the rows in CG (all of them active: a row leaves CG when it is not)
        cg = phase == _CG
        v_full = torch.zeros(w, n_all, dtype=dt, device=dev)
        hd = take_columns(curvature_product(curvature, put_columns(v_full, free, cd), graph), free)
        z, r, cd, rr, p, active = _cg_step(cd, hd, z, r, rr, p, cg, tol, j > 0)
        j = j + cg.to(torch.int64)
        # rows whose CG ended: the Newton direction, the descent test, a line search from t = 1
        ended_cg = cg & (~active | (j >= cg_iter))
        newton_d = torch.where(rows(ended_cg), torch.where(rows(active), z, p), newton_d)
        gtd = torch.where(ended_cg, rowdot(g, newton_d).double(), gtd)
        no_descent = ended_cg & (gtd > -options.tolerance_change)
        status = torch.where(no_descent, CHANGE, status)
        phase = torch.where(no_descent, _DONE, torch.where(ended_cg, _LS, phase))
        t = torch.where(ended_cg, 1.0, t)
        k = torch.where(ended_cg, 0, k)
        # -- one backtracking trial on the rows in the line search
        ls = phase == _LS
        ft, gt = evaluate(objective, x + torch.where(ls, t, 0.0).to(dt)[:, None] * newton_d)  # the others at their own x
        nfev = nfev + ls.to(torch.int64)
        k = k + ls.to(torch.int64)
        ok = ls & (ft <= f + ARMIJO_C1 * t * gtd + slack * f.abs())  # False for NaN
        failed = ls & ~ok & (k >= MAX_BACKTRACK)
        t = torch.where(ls & ~ok, t * BACKTRACK, t)
        ended = ok | failed
        x = torch.where(rows(ok), x + t.to(dt)[:, None] * newton_d, x)
        f_prev = f
        f = torch.where(ok, ft, f)
        g = torch.where(rows(ok), gt, g)
        new = _stopping([(failed, LS_FAILED)], nit >= max_iter, g, rowamax(newton_d) * t, f, f_prev, options)  # no-descent rows ended above
        status = torch.where(ended, new, status)
        phase = torch.where(ended, torch.where(status == RUNNING, _START, _DONE), phase)
        steps += 1
        if steps % CHECK_EVERY:
            continue
        # -- the one read: write out finished rows and drop them
        fin = phase == _DONE
        n_fin = int(fin.sum())
        if n_fin:
            idx = torch.nonzero(fin).reshape(-1)
            out.write(seeds[idx], x[idx], f[idx], rowamax(g[idx]), nit[idx], nfev[idx], status[idx])
            if n_fin == w:
                break
            keep = torch.nonzero(~fin).reshape(-1)
            seeds, x, f, g, nit, nfev, status, phase, curvature = (v[keep] for v in (seeds, x, f, g, nit, nfev, status, phase, curvature))
            z, r, cd, p, newton_d, rr, tol, j, t, gtd, k = (v[keep] for v in (z, r, cd, p, newton_d, rr, tol, j, t, gtd, k))
            w = seeds.numel()
    return out.result()
