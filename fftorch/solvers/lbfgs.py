"""Batched L-BFGS with per-seed state: B independent runs of torch.optim.LBFGS's algorithm at once.

The algorithm is torch.optim.LBFGS's (two-loop recursion, pair acceptance ``y.s > 1e-10``,
``gamma = s.y / y.y``, first step ``min(1, 1/|g|_1) * lr``, the strong Wolfe line search with cubic
interpolation, bracketing and zoom, the same stopping tests in the same order), but every quantity
is per seed (LBFGS.md):

* history ``S, Y [m, W, n]`` as per-seed circular buffers (``count [W]``, ``head [W]``: a seed that
  skips a pair keeps its older pairs), ``rho [m, W]``, ``gamma [W]``; ``m = 0`` keeps no pair and
  is gradient descent ``-gamma g`` with the same first step, line search and tests (``gd`` in
  :mod:`fftorch.optimizers`);
* the line search evaluates every seed's first trial at once; the seeds that need more trials go
  through a masked state machine where each round evaluates only the seeds needing a trial point
  and each seed takes its own branch;
* step, evaluation and iteration counters, stopping tests and status are per seed;
* a finished seed leaves the working set at once (it stops changing and costs nothing more) and
  the next queued seed takes its row, so ``chunk_size`` seeds are in flight until the queue is
  empty.

No arithmetic on a row reads another row (reductions go through :func:`fftorch._rows.rowsum`), so
on the CPU a seed gives bitwise the same run alone as inside any batch, and the result does not
depend on ``chunk_size``. Line-search scalars (energies, ``g.d``, steps) are float64 whatever the
field dtype.
"""

from __future__ import annotations

import time

import torch

from fftorch._rows import rowamax, rowdot, rowsum
from fftorch.solvers.base import STATUS, LBFGSOptions, OptimizeResult

__all__ = ["lbfgs", "auto_chunk_size"]

C1, C2 = 1e-4, 0.9  # strong Wolfe constants (torch.optim.LBFGS's)
LS_TOLERANCE_CHANGE = 1e-9  # torch's line search uses its own default, not the optimizer's

RUNNING = -1
GRAD, CHANGE, MAX_ITER, MAX_EVAL, LS_FAILED, NON_FINITE = (
    STATUS.index(name) for name in ("converged_grad", "converged_change", "max_iter", "max_eval", "line_search_failed", "non_finite")
)

# line-search phases
BRACKET, ZOOM, FINISHED = 0, 1, 2

CACHE_BYTES = 16 * 2**20  # history budget of the CPU working set (scripts/bench_lbfgs.py --section chunks)


def auto_chunk_size(n: int, history_size: int, itemsize: int, device: torch.device) -> int | None:
    """Seeds in flight on the CPU: as many as keep the working set's history ``2 m n`` values
    within ``CACHE_BYTES`` (at least 16). ``None`` (all seeds) on GPUs, where one launch for all
    seeds is what pays.
    """
    if device.type != "cpu":
        return None
    per_seed = 2 * max(history_size, 1) * max(n, 1) * itemsize  # m = 0 (gradient descent): sized as m = 1
    return max(16, CACHE_BYTES // per_seed)


def lbfgs(
    objective,
    x0: torch.Tensor,
    options: LBFGSOptions = LBFGSOptions(),
    *,
    chunk_size: int | None | str = "auto",
    progress: bool = False,
    desc: str = "lbfgs",
) -> OptimizeResult:
    """Minimise ``B`` independent problems with per-seed L-BFGS.

    Args:
        objective: ``f(x [k, n]) -> (fun [k], grad [k, n])`` for any subset of rows; rows must not
            interact (row ``r`` of the output depends on row ``r`` of the input only).
        x0: ``[B, n]`` starting points (float32 or float64, any device).
        options: :class:`~fftorch.optim.LBFGSOptions`.
        chunk_size: how many seeds are in flight at once (the working set; a finished seed's
            place goes to the next queued seed); ``"auto"`` picks a cache-sized working set on the
            CPU and the whole batch on a GPU, ``None`` the whole batch. Results do not depend on it.
        progress: show a tqdm bar (iterations, active seeds, best/median energy).

    Returns:
        :class:`~fftorch.optim.OptimizeResult` with per-seed ``x, fun, grad_norm, nit, nfev, status``.
    """
    if not isinstance(x0, torch.Tensor) or x0.dim() != 2 or not x0.is_floating_point():
        raise ValueError(f"x0 must be a floating point tensor [B, n], got {getattr(x0, 'shape', type(x0))}")
    b, n = x0.shape
    if chunk_size == "auto":
        chunk_size = auto_chunk_size(n, options.history_size, x0.element_size(), x0.device)
    elif chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f'chunk_size must be a positive int, None or "auto", got {chunk_size!r}')
    if b == 0:
        raise ValueError("x0 must hold at least one seed")
    capacity = b if chunk_size is None else min(b, chunk_size)
    bar = _Progress(b, desc) if progress else None
    try:
        return _Run(objective, x0, options, capacity, bar).result()
    finally:
        if bar is not None:
            bar.close()


class _Progress:
    """A tqdm bar over seeds finished, with iteration, active seeds and energies as postfix."""

    def __init__(self, total: int, desc: str):
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, desc=desc, unit="seed", dynamic_ncols=True, leave=False)
        self.last = 0.0

    def update(self, finished: int, iteration: int, active: int, fun: torch.Tensor) -> None:
        self.bar.update(finished)
        now = time.monotonic()
        if now - self.last > 0.5 and fun.numel():  # a host sync, at most twice a second
            self.last = now
            f = fun.detach().double().cpu()
            self.bar.set_postfix(it=iteration, active=active, best=f"{f.min().item():.4g}", median=f"{f.median().item():.4g}")

    def close(self) -> None:
        self.bar.close()


def _cubic_interpolate(x1, f1, g1, x2, f2, g2, lo, hi):
    """torch.optim.lbfgs._cubic_interpolate, elementwise over seeds (float64 tensors)."""
    d1 = g1 + g2 - 3 * (f1 - f2) / (x1 - x2)
    d2_square = d1**2 - g1 * g2
    d2 = d2_square.clamp(min=0).sqrt()
    fwd = x2 - (x2 - x1) * ((g2 + d2 - d1) / (g2 - g1 + 2 * d2))
    bwd = x1 - (x1 - x2) * ((g1 + d2 - d1) / (g1 - g2 + 2 * d2))
    min_pos = torch.where(x1 <= x2, fwd, bwd)
    # Python's min(max(min_pos, lo), hi): max keeps its first argument unless the second is larger
    clamped = torch.where(lo > min_pos, lo, min_pos)
    clamped = torch.where(hi < clamped, hi, clamped)
    return torch.where(d2_square >= 0, clamped, (lo + hi) / 2.0)


def _where_rows(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a, b)


class _Run:
    """A working set of at most ``capacity`` seeds, refilled from the queue as seeds finish.

    Physical rows of the working set hold independent seeds at different iterations. History is
    stored as ``S, Y [m, W, n]``. While no seed has skipped a pair, all rows share one circular
    write position ``head0`` (``self.uniform``) and the two-loop recursion reads plain slices
    (a seed's valid pairs are the ``count`` slots before ``head0``); after a skip, per-row
    positions ``head`` are gathered. Both paths do the same arithmetic on each row, so a row's
    result never depends on the other rows, on the capacity, or on which path its batch took.
    """

    STATE = ("rows", "x", "f", "g", "d", "t", "prev_g", "prev_f", "nfev", "nit", "count", "head", "gamma", "first")
    HISTORY = ("S", "Y", "rho")

    def __init__(self, objective, x0: torch.Tensor, opt: LBFGSOptions, capacity: int, bar: _Progress | None):
        self.objective = objective
        self.opt = opt
        self.bar = bar
        self.x0 = x0.detach()
        self.dtype, self.device = x0.dtype, x0.device
        b, n = x0.shape
        self.b, self.n, self.m = b, n, opt.history_size
        f64 = dict(dtype=torch.float64, device=self.device)
        i64 = dict(dtype=torch.int64, device=self.device)
        self.out_x = self.x0.clone()
        self.out_f = torch.zeros(b, **f64)
        self.out_gnorm = torch.zeros(b, **f64)
        self.out_nit = torch.zeros(b, **i64)
        self.out_nfev = torch.zeros(b, **i64)
        self.out_status = torch.full((b,), RUNNING, **i64)
        self.next_seed = 0  # seeds next_seed.. are still queued
        self.uniform, self.head0 = True, 0
        w = min(capacity, b)
        z = dict(dtype=self.dtype, device=self.device)
        self.rows = torch.full((w,), -1, **i64)  # original row of each physical row
        self.x = torch.zeros(w, n, **z)
        self.f = torch.zeros(w, **f64)
        self.g = torch.zeros(w, n, **z)
        self.d = torch.zeros(w, n, **z)
        self.t = torch.zeros(w, **f64)
        self.prev_g = torch.zeros(w, n, **z)
        self.prev_f = torch.zeros(w, **f64)
        self.nfev = torch.zeros(w, **i64)
        self.nit = torch.zeros(w, **i64)
        self.count = torch.zeros(w, **i64)
        self.head = torch.zeros(w, **i64)
        self.gamma = torch.ones(w, **z)
        self.first = torch.ones(w, dtype=torch.bool, device=self.device)
        self.S = torch.zeros(self.m, w, n, **z)
        self.Y = torch.zeros(self.m, w, n, **z)
        self.rho = torch.zeros(self.m, w, **z)
        self._admit(torch.arange(w, device=self.device))

    # -- evaluation ---------------------------------------------------------------------------
    def _evaluate(self, x: torch.Tensor):
        f, g = self.objective(x)
        if f.shape != (x.shape[0],) or g.shape != x.shape:
            raise ValueError(f"objective must return fun [{x.shape[0]}] and grad {list(x.shape)}, got {list(f.shape)} and {list(g.shape)}")
        return f.detach().to(torch.float64), g.detach().to(self.dtype)

    def _evaluate_rows(self, mask: torch.Tensor, x_trial: torch.Tensor, f_buf, g_buf) -> int:
        """Evaluate rows where ``mask``; write fun/grad into ``f_buf, g_buf`` there."""
        idx = torch.nonzero(mask).reshape(-1)  # one host sync per round
        k = idx.numel()
        if k == 0:
            return 0
        if k == mask.numel():
            f, g = self._evaluate(x_trial)
            f_buf.copy_(f)
            g_buf.copy_(g)
        else:
            f, g = self._evaluate(x_trial.index_select(0, idx))
            f_buf.index_copy_(0, idx, f)
            g_buf.index_copy_(0, idx, g)
        return k

    # -- working set ------------------------------------------------------------------------------
    def _admit(self, slots: torch.Tensor) -> None:
        """Put queued seeds into the free physical rows ``slots`` (then drop rows left empty)."""
        while slots.numel():
            k = min(slots.numel(), self.b - self.next_seed)
            if k == 0:
                self._drop(slots)
                return
            use, slots = slots[:k], slots[k:]
            seeds = torch.arange(self.next_seed, self.next_seed + k, device=self.device)
            self.next_seed += k
            x = self.x0.index_select(0, seeds)
            f, g = self._evaluate(x)
            for name, value in (("rows", seeds), ("x", x), ("f", f), ("g", g), ("prev_g", g), ("prev_f", f)):
                getattr(self, name).index_copy_(0, use, value)
            for name, value in (("nfev", 1), ("nit", 0), ("count", 0), ("gamma", 1), ("first", True), ("t", 0)):
                getattr(self, name).index_fill_(0, use, value)
            self.head.index_fill_(0, use, self.head0 if self.uniform else 0)
            self.d.index_fill_(0, use, 0)
            # torch.optim.LBFGS returns at once when the start is already optimal
            gmax = rowamax(g)
            status = torch.where(gmax <= self.opt.tolerance_grad, GRAD, RUNNING)
            status = torch.where(torch.isfinite(f) & torch.isfinite(gmax), status, NON_FINITE)  # amax keeps NaN/inf
            full = torch.full((self.rows.numel(),), RUNNING, dtype=torch.int64, device=self.device)
            full.index_copy_(0, use, status)
            slots = torch.cat([slots, self._finish(full)])

    def _finish(self, status: torch.Tensor) -> torch.Tensor:
        """Write rows with a final status to the outputs; returns their (now free) physical rows."""
        fin = status != RUNNING
        idx = torch.nonzero(fin).reshape(-1)  # one host sync
        if self.bar is not None:
            self.bar.update(idx.numel(), int(self.nit.max()) if self.nit.numel() else 0, self.rows.numel() - idx.numel(), self.f[~fin])
        if idx.numel():
            rows = self.rows[idx]
            self.out_x.index_copy_(0, rows, self.x[idx])
            self.out_f.index_copy_(0, rows, self.f[idx])
            self.out_gnorm.index_copy_(0, rows, rowamax(self.g[idx]))
            self.out_nit.index_copy_(0, rows, self.nit[idx])
            self.out_nfev.index_copy_(0, rows, self.nfev[idx])
            self.out_status.index_copy_(0, rows, status[idx])
        return idx

    def _drop(self, slots: torch.Tensor) -> None:
        """Remove physical rows (the queue is empty): the working set shrinks."""
        keep = torch.ones(self.rows.numel(), dtype=torch.bool, device=self.device)
        keep[slots] = False
        keep = torch.nonzero(keep).reshape(-1)
        for name in self.STATE:
            setattr(self, name, getattr(self, name).index_select(0, keep))
        for name in self.HISTORY:
            setattr(self, name, getattr(self, name).index_select(1, keep))

    # -- main loop ------------------------------------------------------------------------------
    def result(self) -> OptimizeResult:
        while self.rows.numel():
            status = self._iterate()
            free = self._finish(status)
            if free.numel():
                self._admit(free)
                if not self.uniform and self.rows.numel():  # the rows may share one position again
                    h0, h1 = torch.stack([self.head.min(), self.head.max()]).tolist()
                    if h0 == h1:
                        self.uniform, self.head0 = True, h0
        return OptimizeResult(
            x=self.out_x, fun=self.out_f, grad_norm=self.out_gnorm, nit=self.out_nit, nfev=self.out_nfev, status=self.out_status
        )

    def _direction(self) -> None:
        """Pair update and L-BFGS direction per row (``-g`` on a row's first iteration).

        With ``m = 0`` no pair is stored: the direction is ``-gamma g``, with ``gamma = s.y / y.y``
        of the last pair that passed the acceptance test (1 before the first), i.e. gradient
        descent with L-BFGS's scaling, first step and line search.
        """
        m = self.m
        y = self.g - self.prev_g  # [W, n]
        s = self.d * self.t.to(self.dtype)[:, None]  # [W, n]
        ys = rowdot(y, s)  # [W]
        accept = (ys > 1e-10) & ~self.first
        gamma_new = ys / rowdot(y, y)
        if m == 0:  # the two-loop recursion with no pair: r = q * gamma, q = -g
            self.gamma = torch.where(accept, gamma_new, self.gamma)
            self.d = -self.g * self.gamma[:, None]
            return
        step = accept.to(torch.int64)
        count = torch.clamp(self.count + step, max=m)
        fast, kmin, kmax = torch.stack([(accept | self.first).all().to(torch.int64), count.min(), count.max()]).tolist()
        if self.uniform and fast:  # every row that had a pair to store stored it: shared slot
            slot = self.head0
            self.S[slot] = s
            self.Y[slot] = y
            self.rho[slot] = 1.0 / ys
            self.head0 = (slot + 1) % m
            self.head = (self.head + 1) % m
        else:
            ar = torch.arange(self.rows.numel(), device=self.device)
            slot = self.head  # [W] where each row's new pair goes (its oldest slot when full)
            self.S[slot, ar] = _where_rows(accept, s, self.S[slot, ar])
            self.Y[slot, ar] = _where_rows(accept, y, self.Y[slot, ar])
            self.rho[slot, ar] = torch.where(accept, 1.0 / ys, self.rho[slot, ar])
            self.head = (self.head + step) % m
            self.uniform = False
        self.gamma = torch.where(accept, gamma_new, self.gamma)
        self.count = count
        self.d = self._two_loop(-self.g, kmin, kmax)

    def _two_loop(self, q: torch.Tensor, kmin: int, kmax: int) -> torch.Tensor:
        """``H q`` for each row with its own history (newest pair first, then back).

        Rows with fewer than ``k + 1`` pairs leave ``q``/``r`` unchanged at position ``k``; a row with
        no pair returns ``q * 1``, i.e. ``-g`` on its first iteration.
        """
        m = self.m
        ar = torch.arange(self.rows.numel(), device=self.device)
        pairs = []
        for k in range(kmax):  # loop over history positions, vectorised over rows
            valid = None if k < kmin else k < self.count  # [W] or None when every row has it
            if self.uniform:
                sl = (self.head0 - 1 - k) % m
                pairs.append((self.S[sl], self.Y[sl], self.rho[sl], valid))
            else:
                sl = (self.head - 1 - k) % m  # [W]
                pairs.append((self.S[sl, ar], self.Y[sl, ar], self.rho[sl, ar], valid))
        al = []
        for s_k, y_k, rho_k, valid in pairs:
            a_k = rowdot(s_k, q) * rho_k
            q_new = torch.addcmul(q, a_k[:, None], y_k, value=-1)  # fused; both paths use it
            q = q_new if valid is None else _where_rows(valid, q_new, q)
            al.append(a_k)
        r = q * self.gamma[:, None]
        for (s_k, y_k, rho_k, valid), a_k in zip(reversed(pairs), reversed(al)):
            be = rowdot(y_k, r) * rho_k
            r_new = torch.addcmul(r, (a_k - be)[:, None], s_k)
            r = r_new if valid is None else _where_rows(valid, r_new, r)
        return r

    def _iterate(self) -> torch.Tensor:
        opt = self.opt
        w = self.rows.numel()
        status = torch.full((w,), RUNNING, dtype=torch.int64, device=self.device)
        self.nit = self.nit + 1
        self._direction()
        self.prev_g = self.g
        self.prev_f = self.f
        inv = 1.0 / rowsum(self.g.abs()).double()
        t_first = torch.where(inv < 1.0, inv, torch.ones_like(inv)) * opt.lr
        self.t = torch.where(self.first, t_first, torch.full_like(t_first, float(opt.lr)))
        self.first = torch.zeros_like(self.first)
        gtd = rowdot(self.g, self.d).double()  # [W]
        no_descent = gtd > -opt.tolerance_change
        status = torch.where(no_descent, CHANGE, status)
        live = ~no_descent
        ls_failed = torch.zeros_like(live)
        if opt.line_search == "strong_wolfe":
            t, f_new, g_new, evals, ls_failed = self._line_search(live, gtd)
            self.t = torch.where(live, t, self.t)
            self.nfev = self.nfev + evals
        else:
            f_new, g_new = self.f.clone(), self.g.clone()
            # torch skips the evaluation on the last iteration; we evaluate there too, so that the
            # reported fun/grad belong to the reported x, but count it as torch does
            self._evaluate_rows(live, self.x + self.t.to(self.dtype)[:, None] * self.d, f_new, g_new)
            self.nfev = self.nfev + (live & (self.nit != opt.max_iter)).to(torch.int64)
        # rows that did not step keep x exactly (even where d is not finite)
        self.x = _where_rows(live, self.x + self.t.to(self.dtype)[:, None] * self.d, self.x)
        self.f = torch.where(live, f_new, self.f)
        self.g = g_new  # equals the old g on rows that were not evaluated
        # stopping tests, in torch's order, for rows that took a step
        gmax = rowamax(self.g)
        # max |t d| = |t| max |d| exactly (rounding is monotone), without a pass over t * d
        step = (rowamax(self.d).to(self.dtype) * self.t.to(self.dtype).abs()).double()
        tests = [
            (self.nit >= opt.max_iter, MAX_ITER),
            (self.nfev >= opt.eval_limit, MAX_EVAL),
            (gmax <= opt.tolerance_grad, GRAD),
            (step <= opt.tolerance_change, CHANGE),
            ((self.f - self.prev_f).abs() < opt.tolerance_change, CHANGE),
        ]
        decided = ~live
        for cond, code in tests:
            hit = ~decided & cond
            status = torch.where(hit, code, status)
            decided = decided | hit
        status = torch.where(live & ls_failed & (status == CHANGE), LS_FAILED, status)
        finite = torch.isfinite(self.f) & torch.isfinite(gmax)  # amax propagates NaN and inf
        return torch.where(finite, status, NON_FINITE)

    # -- strong Wolfe line search ------------------------------------------------------------------
    def _line_search(self, live: torch.Tensor, gtd: torch.Tensor):
        """Strong Wolfe line search for every live row; returns (t, f, g, evaluations, failed).

        The first trial is evaluated for all live rows at once. Rows whose first trial satisfies
        the strong Wolfe conditions (most of them, on this energy) are done; the others continue in
        :func:`_wolfe_machine` on a compacted sub-batch.
        """
        x, d, f, g, t = self.x, self.d, self.f, self.g, self.t
        f_new, g_new = f.clone(), g.clone()
        self._evaluate_rows(live, x + t.to(self.dtype)[:, None] * d, f_new, g_new)
        gtd_new = rowdot(g_new, d).double()
        max_ls = self.opt.eval_limit - self.nfev
        done = (max_ls > 0) & ~(f_new > (f + C1 * t * gtd)) & (gtd_new.abs() <= -C2 * gtd)
        evals = live.to(torch.int64)
        failed = torch.zeros_like(live)
        rest = torch.nonzero(live & ~done).reshape(-1)  # host sync
        if rest.numel():
            sel = lambda v: v.index_select(0, rest)  # noqa: E731
            t_r, f_r, g_r, ev_r, fail_r = _wolfe_machine(
                self._evaluate_rows, sel(x), sel(d), sel(f), sel(g), sel(gtd), sel(t), sel(max_ls), sel(f_new), sel(g_new), sel(gtd_new)
            )
            t = t.index_copy(0, rest, t_r)
            f_new = f_new.index_copy(0, rest, f_r)
            g_new = g_new.index_copy(0, rest, g_r)
            evals = evals.index_add(0, rest, ev_r)
            failed = failed.index_copy(0, rest, fail_r)
        return t, f_new, g_new, evals, failed


def _wolfe_machine(evaluate_rows, x, d, f, g, gtd, t, max_ls, f_new, g_new, gtd_new):
    """torch.optim.lbfgs._strong_wolfe as a masked state machine over rows.

    Every row has evaluated its first trial ``t`` (``f_new, g_new, gtd_new``). Each round, rows take
    their own branch (bracketing, then zoom); the rows that need a new trial point are evaluated
    together. Returns ``(t, f, g, extra evaluations, failed)`` per row; ``failed`` marks rows whose
    search ended on the start point (step 0: no trial was better).
    """
    w, dt, dev = x.shape[0], x.dtype, x.device
    n = x.shape[1]
    f64 = dict(dtype=torch.float64, device=dev)
    d_norm = rowamax(d)
    f_new, g_new = f_new.clone(), g_new.clone()
    evals = torch.zeros(w, dtype=torch.int64, device=dev)
    ls_iter = torch.zeros(w, dtype=torch.int64, device=dev)
    t_prev, f_prev, gtd_prev = torch.zeros(w, **f64), f.clone(), gtd.clone()
    g_prev = g.clone()
    br_t = torch.zeros(w, 2, **f64)  # bracket steps
    br_f = torch.zeros(w, 2, **f64)
    br_gtd = torch.zeros(w, 2, **f64)
    br_g = torch.zeros(w, 2, n, dtype=dt, device=dev)
    low = torch.zeros(w, dtype=torch.int64, device=dev)
    phase = torch.full((w,), BRACKET, dtype=torch.int64, device=dev)
    insuf = torch.zeros(w, dtype=torch.bool, device=dev)
    fresh = torch.ones(w, dtype=torch.bool, device=dev)  # rows holding an unprocessed evaluation
    ar = torch.arange(w, device=dev)
    while True:
        # ---- bracketing phase, rows with a fresh evaluation ------------------------------------
        br = fresh & (phase == BRACKET)
        exhausted = br & (ls_iter >= max_ls)
        armijo_fail = (f_new > (f + C1 * t * gtd)) | ((ls_iter > 1) & (f_new >= f_prev))
        to_zoom_a = br & ~exhausted & armijo_fail
        wolfe = br & ~exhausted & ~armijo_fail & (gtd_new.abs() <= -C2 * gtd)
        to_zoom_c = br & ~exhausted & ~armijo_fail & ~wolfe & (gtd_new >= 0)
        extrapolate = br & ~exhausted & ~armijo_fail & ~wolfe & ~to_zoom_c
        to_zoom = to_zoom_a | to_zoom_c
        # bracket [t_prev, t] for zoom; [t] for Wolfe; [0, t] when exhausted
        set_pair = to_zoom | exhausted
        b0_t = torch.where(exhausted, torch.zeros_like(t), t_prev)
        b0_f = torch.where(exhausted, f, f_prev)
        b0_g = _where_rows(exhausted, g, g_prev)
        br_t = torch.where(set_pair[:, None], torch.stack([b0_t, t], 1), torch.where(wolfe[:, None], t[:, None].expand(-1, 2), br_t))
        br_f = torch.where(set_pair[:, None], torch.stack([b0_f, f_new], 1), torch.where(wolfe[:, None], f_new[:, None].expand(-1, 2), br_f))
        br_gtd = torch.where(to_zoom[:, None], torch.stack([gtd_prev, gtd_new], 1), br_gtd)
        br_g = torch.where(
            set_pair[:, None, None],
            torch.stack([b0_g, g_new], 1),
            torch.where(wolfe[:, None, None], g_new[:, None, :].expand(-1, 2, -1), br_g),
        )
        low = torch.where(set_pair, torch.where(br_f[:, 0] <= br_f[:, 1], 0, 1), torch.where(wolfe, 0, low))
        phase = torch.where(to_zoom, ZOOM, torch.where(wolfe | exhausted, FINISHED, phase))
        # extrapolation: a new trial step
        min_step = t + 0.01 * (t - t_prev)
        max_step = t * 10
        t_ext = _cubic_interpolate(t_prev, f_prev, gtd_prev, t, f_new, gtd_new, min_step, max_step)
        t_prev = torch.where(extrapolate, t, t_prev)
        f_prev = torch.where(extrapolate, f_new, f_prev)
        g_prev = _where_rows(extrapolate, g_new, g_prev)
        gtd_prev = torch.where(extrapolate, gtd_new, gtd_prev)
        t = torch.where(extrapolate, t_ext, t)

        # ---- zoom phase, rows with a fresh evaluation of a zoom trial --------------------------
        zr = fresh & (phase == ZOOM) & ~to_zoom  # rows that were already zooming
        high = 1 - low
        worse = zr & ((f_new > (f + C1 * t * gtd)) | (f_new >= br_f[ar, low]))
        better = zr & ~worse
        wolfe_z = better & (gtd_new.abs() <= -C2 * gtd)
        swap = better & ~wolfe_z & (gtd_new * (br_t[ar, high] - br_t[ar, low]) >= 0)
        # worse: the trial replaces the high end; better: the trial becomes the low end, and with
        # swap the old low end first moves to the high end
        hsel = torch.stack([high == 0, high == 1], 1)  # [W, 2] the high slot
        from_low = swap[:, None] & hsel
        from_trial = (worse[:, None] & hsel) | (better[:, None] & ~hsel)
        br_t = torch.where(from_low, br_t[ar, low][:, None], torch.where(from_trial, t[:, None], br_t))
        br_f = torch.where(from_low, br_f[ar, low][:, None], torch.where(from_trial, f_new[:, None], br_f))
        br_gtd = torch.where(from_low, br_gtd[ar, low][:, None], torch.where(from_trial, gtd_new[:, None], br_gtd))
        br_g = torch.where(from_low[..., None], br_g[ar, low][:, None, :], torch.where(from_trial[..., None], g_new[:, None, :], br_g))
        low = torch.where(worse, torch.where(br_f[:, 0] <= br_f[:, 1], 0, 1), low)
        phase = torch.where(wolfe_z, FINISHED, phase)

        # ---- zoom loop head: next trial point or stop ------------------------------------------
        zoom = phase == ZOOM
        stop = zoom & ((ls_iter >= max_ls) | ((br_t[:, 1] - br_t[:, 0]).abs() * d_norm < LS_TOLERANCE_CHANGE))
        phase = torch.where(stop, FINISHED, phase)
        zoom = zoom & ~stop
        lo_t, hi_t = br_t.amin(dim=1), br_t.amax(dim=1)
        t_z = _cubic_interpolate(br_t[:, 0], br_f[:, 0], br_gtd[:, 0], br_t[:, 1], br_f[:, 1], br_gtd[:, 1], lo_t, hi_t)
        eps = 0.1 * (hi_t - lo_t)
        near = torch.minimum(hi_t - t_z, t_z - lo_t) < eps
        jump = near & (insuf | (t_z >= hi_t) | (t_z <= lo_t))
        t_j = torch.where((t_z - hi_t).abs() < (t_z - lo_t).abs(), hi_t - eps, lo_t + eps)
        t_z = torch.where(jump, t_j, t_z)
        insuf = torch.where(zoom, near & ~jump, insuf)
        t = torch.where(zoom, t_z, t)

        # ---- evaluate the rows that need a new trial point -------------------------------------
        need = extrapolate | zoom
        fresh = need
        if evaluate_rows(need, x + t.to(dt)[:, None] * d, f_new, g_new) == 0:
            break
        gtd_new = torch.where(need, rowdot(g_new, d).double(), gtd_new)
        evals = evals + need.to(torch.int64)
        ls_iter = ls_iter + need.to(torch.int64)
    t_out = br_t[ar, low]
    return t_out, br_f[ar, low], br_g[ar, low], evals, t_out == 0  # failed: no better point than the start
