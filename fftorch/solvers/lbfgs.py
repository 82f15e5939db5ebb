"""Batched L-BFGS with per-seed state: B independent runs of torch.optim.LBFGS's algorithm at once.

The algorithm is torch.optim.LBFGS's (two-loop recursion, pair acceptance ``y.s > 1e-10``,
``gamma = s.y / y.y``, first step ``min(1, 1/|g|_1) * lr``, the strong Wolfe line search with cubic
interpolation, bracketing and zoom, the same stopping tests in the same order), but every quantity
is per seed (``docs/lbfgs.md`` sections 3 and 4):

* history as per-seed circular buffers of ``m + 1`` slots (``count [W]`` pairs, the spare slot
  ``head [W]`` where the next pair is written: a seed that skips a pair keeps its older pairs),
  ``gamma [W]``; ``m = 0`` keeps no pair and is gradient descent ``-gamma g`` with the same first
  step, line search and tests (:func:`gd`, ``SOLVERS["gd"]``);
* the direction ``-H g`` by the compact representation of the same inverse Hessian (Byrd,
  Nocedal and Schnabel 1994, the form L-BFGS-B uses), not by the two-loop recursion: one batched
  product gives ``y`` and ``g`` against every stored pair, the ``m x m`` algebra (two triangular
  solves) runs on the pairs' dot products kept from earlier iterations, and a second batched
  product combines the pairs. Two passes over the history instead of ``4 m`` dependent ones
  (:func:`compact_direction`);
* the line search (:mod:`fftorch.solvers.line_search`) evaluates every seed's first trial at
  once; the seeds that need more trials go through a masked state machine where each round
  evaluates only the seeds needing a trial point and each seed takes its own branch;
* step, evaluation and iteration counters, stopping tests and status are per seed;
* a finished seed leaves the working set at once (it stops changing and costs nothing more) and
  the next queued seed takes its row, so ``chunk_size`` seeds are in flight until the queue is
  empty.

No arithmetic on a row reads another row (reductions go through :func:`fftorch._rows.rowsum`; the
batched products and triangular solves run one matrix per row, on rows padded to 64 bytes, the
history's ``n`` and the small algebra's ``m`` alike, so that every row's alignment, and with it
the BLAS kernel's order of summation, is the same in any batch; the one product whose kernel
changes for a single row is a row-wise sum), so on the CPU a seed gives bitwise the same run alone
as inside any batch, and the result does not depend on ``chunk_size``. Line-search scalars (energies, ``g.d``, steps) are float64 whatever the
field dtype.

:func:`lbfgs` takes any row-wise objective; :func:`lbfgs_field` and :func:`gd` run it on the
frame-field energy with the registry's interface (:mod:`fftorch.solvers.registry`).
"""

from __future__ import annotations

import time
from dataclasses import replace

import torch

from fftorch._heap import kept_heap
from fftorch._rows import rowamax, rowdot, rowsum
from fftorch.solvers._common import (
    capped_history,
    check_inputs,
    check_options,
    check_schedule,
    check_params,
    field_eval_bytes,
    fit_rows,
    lbfgs_row_bytes,
    memory_guard,
    padded,
    objective_output,
    seeds_text,
)
from fftorch.solvers.base import CHANGE, GRAD, LS_FAILED, MAX_EVAL, MAX_ITER, NON_FINITE, RUNNING, LBFGSOptions, OptimizeResult
from fftorch.solvers.line_search import Search, strong_wolfe, where_rows
from fftorch.solvers.objective import SOLVER_FORM, field_objective

__all__ = ["lbfgs", "auto_chunk_size", "compact_direction", "lbfgs_field", "gd", "LBFGS_PARAMS", "GD_PARAMS"]

#: Steps between the fixed-shape schedule's reads from the device (finished rows wait that long).
CHECK_EVERY = 16
CACHE_BYTES = 128 * 2**20  # history budget of the CPU working set, chosen by scripts/bench_lbfgs.py --section chunks
def pair_dots(pair: torch.Tensor, hist: torch.Tensor) -> torch.Tensor:
    """float64 ``[W, 2, 2 (m + 1)]``: the rows of ``pair [W, 2, n_pad]`` against every slot of
    ``hist [W, 2 (m + 1), n_pad]``, one batched product (one matrix per row)."""
    return torch.matmul(pair, hist.mT).double()


def combine(hist: torch.Tensor, coef: torch.Tensor, c_g: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """``[W, n]``: ``sum_i coef_i h_i + c_g g`` over the slots of ``hist`` (:func:`compact_direction`'s
    coefficients), one batched product."""
    combined = torch.bmm(coef.to(hist.dtype)[:, None, :], hist)[:, 0, : g.shape[1]]
    return torch.addcmul(combined, g, c_g.to(g.dtype)[:, None])


def compact_direction(SY, YY, gdots, count, head, gamma, m: int):
    """The coefficients of ``d = -H g`` over a row's stored pairs, from dot products only.

    ``H`` is the L-BFGS inverse Hessian of a row's last ``count`` pairs with ``H0 = gamma I``, the
    matrix the two-loop recursion applies. In the compact representation (Byrd, Nocedal and
    Schnabel 1994, eq. 3.2), with the pairs in chronological order, ``R`` the upper triangle of
    ``S^T Y`` and ``D`` its diagonal::

        H g = gamma g + S v - gamma Y u,   R u = S^T g,   R^T v = (D + gamma Y^T Y) u - gamma Y^T g

    Args:
        SY, YY: float64 ``[W, m + 1, m + 1]`` by slot: ``SY[i, j] = s_i . y_j`` (needed where pair
            ``i`` is not newer than ``j``) and ``YY[i, j] = y_i . y_j``.
        gdots: float64 ``[W, 2 (m + 1)]``: ``g . s_i`` then ``g . y_i`` by slot.
        count, head: long ``[W]``: the stored pairs and the spare slot; the pairs are the ``count``
            slots before ``head`` (circularly, newest first).
        gamma: float64 ``[W]``.

    Returns:
        float64 ``(coef [W, 2 (m + 1)], c_g [W])``: ``d = sum_i coef_i h_i + c_g g`` over the
        slots ``h`` of ``S`` then ``Y``; a slot that holds no pair of the row gets 0.
    """
    w, k1 = SY.shape[0], m + 1
    m8 = padded(m, 8)  # positions, padded so that every row's m8 x m8 float64 block is 64-byte aligned
    pos = torch.arange(m8, device=SY.device)  # chronological position, 0 the oldest; the first m8 - m pad
    slots = (head[:, None] - m8 + pos) % k1  # [W, m8] (on the padding: any slot, never used)
    valid = pos >= (m8 - count)[:, None]  # [W, m8]
    both = valid[:, :, None] & valid[:, None, :]

    def chrono(a):  # [W, k1, k1] by slot -> [W, m8, m8] by chronological position
        a = a.gather(1, slots[:, :, None].expand(-1, -1, k1))
        return a.gather(2, slots[:, None, :].expand(-1, m8, -1))

    upper = pos[:, None] <= pos[None, :]
    r = torch.where(both & upper, chrono(SY), 0.0)
    r = r + torch.diag_embed((~valid).to(r.dtype))  # a position without a pair: the identity's row
    yy = torch.where(both, chrono(YY), 0.0)
    diag = r.diagonal(dim1=1, dim2=2) * valid
    p = torch.where(valid, gdots[:, :k1].gather(1, slots), 0.0)[:, :, None]
    q = torch.where(valid, gdots[:, k1:].gather(1, slots), 0.0)[:, :, None]
    u = torch.linalg.solve_triangular(r, p, upper=True)
    gam = gamma[:, None, None]
    yyu = (yy * u.mT).sum(-1, keepdim=True)  # row by row (a batched product picks another kernel for one row)
    rhs = diag[:, :, None] * u + gam * yyu - gam * q
    v = torch.linalg.solve_triangular(r.mT, rhs, upper=False)
    # back to slots; the padding's positions go to columns past k1 (distinct targets, then dropped)
    target = torch.where(pos >= m8 - m, slots, k1 + pos)
    width = k1 + m8 - m
    coef_s = torch.zeros(w, width, dtype=torch.float64, device=SY.device).scatter_(1, target, -v[:, :, 0])
    coef_y = torch.zeros(w, width, dtype=torch.float64, device=SY.device).scatter_(1, target, (gam * u)[:, :, 0])
    return torch.cat([coef_s[:, :k1], coef_y[:, :k1]], dim=1), -gamma


def auto_chunk_size(n: int, history_size: int, itemsize: int, device: torch.device) -> int | None:
    """Seeds in flight on the CPU: as many as keep the working set's ``2 m n`` history values
    within ``CACHE_BYTES`` (at least 16; enough rows that the per-operation cost is shared, few
    enough that the history streams from the caches: measured, see the constant). ``None`` (all seeds) on GPUs, where one launch for all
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
    schedule: str = "auto",
) -> OptimizeResult:
    """Minimise ``B`` independent problems with per-seed L-BFGS (``docs/lbfgs.md`` section 4).

    Args:
        objective: ``f(x [k, n]) -> (fun [k], grad [k, n])`` for any subset of rows, or
            ``f(x [k, n]) -> fun [k]`` (a tensor, not a tuple): the losses only, differentiable
            with respect to ``x``, whose gradients are then taken by autograd
            (``torch.autograd.grad(fun.sum(), x)``). Either way rows must not interact (row ``r``
            of the output depends on row ``r`` of the input only). The form is recognised on the
            first evaluation (for the losses-only form that one is evaluated again, with
            ``x.requires_grad``).
        x0: ``[B, n]`` starting points (float32 or float64, any device).
        options: :class:`~fftorch.solvers.base.LBFGSOptions` (``None``: the defaults). A
            ``history_size`` above ``max_iter`` runs as ``max_iter``: no run stores more pairs,
            so the result is the same (within rounding: the direction's small solves are sized
            by the history).
        chunk_size: how many seeds are in flight at once (the working set; a finished seed's
            place goes to the next queued seed); ``"auto"`` picks a cache-sized working set on the
            CPU and the whole batch on a GPU, ``None`` the whole batch. It shrinks to what fits in
            the memory available. Results do not depend on it.
        progress: show a tqdm bar (iterations, active seeds, best/median energy).
        schedule: how rows are advanced; results do not depend on it (bitwise, tested).
            ``"compact"``: all rows in flight take an iteration together, and the rows whose line
            search needs more trials continue on a compacted sub-batch (the fewest evaluations
            and passes: the CPU's choice). ``"masked"``: every step evaluates every row once at
            whatever point of its iteration it is, with fixed shapes, and reads from the device
            once every ``CHECK_EVERY`` steps (a GPU's choice: about 1/16 host synchronisation
            per iteration, ATen operations per step independent of the batch). A row that
            finished waits for the next check and is evaluated at its own ``x`` meanwhile, so
            the objective sees no point the compact schedule would not. ``"auto"``: compact on
            the CPU, masked elsewhere.

    Returns:
        :class:`~fftorch.solvers.base.OptimizeResult` with per-seed ``x, fun, grad_norm, nit, nfev, status``.

    Raises:
        fftorch.solvers.base.MemoryLimitError: the working set does not fit with one seed in flight (estimated before
            anything is allocated), or an allocation failed during the run.
    """
    if not isinstance(x0, torch.Tensor) or x0.dim() != 2 or not x0.is_floating_point():
        raise ValueError(f"x0 must be a floating point tensor [B, n], got {getattr(x0, 'shape', type(x0))}")
    return _minimise(objective, x0, check_options(options), chunk_size, progress, desc, 0, schedule)


def _minimise(objective, x0: torch.Tensor, options: LBFGSOptions, chunk_size, progress: bool, desc: str, eval_bytes: int, schedule: str = "auto") -> OptimizeResult:
    """:func:`lbfgs` after its argument checks; ``eval_bytes`` is what one evaluation of the
    objective allocates per row (known for the frame-field energy, 0 for any other objective).

    The history is capped at ``max_iter`` (:func:`~fftorch.solvers._common.capped_history`: the
    same result) and the working set is planned before anything is allocated: the chunk in flight
    shrinks to what fits in the memory available (results do not depend on it), and a run that
    does not fit with one seed in flight is refused (:class:`~fftorch.solvers.base.MemoryLimitError`).
    """
    b, n = x0.shape
    options = capped_history(options)
    m, itemsize = options.history_size, x0.element_size()
    if chunk_size == "auto":
        chunk_size = auto_chunk_size(n, m, itemsize, x0.device)
    elif chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f'chunk_size must be a positive int, None or "auto", got {chunk_size!r}')
    if b == 0:
        raise ValueError("x0 must hold at least one seed")
    schedule = check_schedule(schedule, x0.device)
    capacity = b if chunk_size is None else min(b, chunk_size)
    per_row = lbfgs_row_bytes(n, m, itemsize) + eval_bytes
    if schedule == "masked":  # every row's line-search state (bracket gradients, trial) and its round's temporaries
        per_row += 8 * n * itemsize
    outputs = b * (n * itemsize + 5 * 8)
    capacity = fit_rows(capacity, per_row, outputs, x0.device, desc, lambda k: f"history {m} x {seeds_text(k)} x {n} nodes")
    bar = _Progress(b, desc) if progress else None
    try:
        with memory_guard(desc), kept_heap(x0.device):
            return (_Run if schedule == "compact" else _MaskedRun)(objective, x0, options, capacity, bar).result()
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


def _autograd_evaluate(objective, x: torch.Tensor):
    """``(fun, grad)`` of an objective that returns the losses ``fun [k]`` only: ``grad`` is
    ``d(fun.sum())/dx``, which is each row's own gradient because rows do not interact."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        fun = objective(xg)
        if not isinstance(fun, torch.Tensor) or fun.shape != (x.shape[0],):
            raise ValueError(f"objective must return fun [{x.shape[0]}] (one loss per row), got {list(getattr(fun, 'shape', [type(fun).__name__]))}")
        if not fun.requires_grad:
            raise ValueError("objective returned losses that do not depend on x through autograd: return (fun, grad), or compute fun from x with torch operations")
        (grad,) = torch.autograd.grad(fun.sum(), xg)
    return fun.detach(), grad


class _Run:
    """A working set of at most ``capacity`` seeds, refilled from the queue as seeds finish.

    Physical rows of the working set hold independent seeds at different iterations. History is
    stored as ``hist [W, 2 (m + 1), n_pad]`` (the ``m + 1`` slots of ``S``, then of ``Y``, rows
    padded with zeros to ``n_pad``), with the pairs' dot products ``SY, YY [W, m + 1, m + 1]``
    (float64) and ``pair [W, 2, n_pad]``, the new ``y`` and ``g`` (:meth:`_direction`). Every
    row's arithmetic is its own, so a row's result never depends on the other rows or on the
    capacity.
    """

    STATE = ("rows", "x", "f", "g", "d", "t", "t_first", "prev_g", "prev_f", "nfev", "nit", "count", "head", "gamma", "first", "hist", "SY", "YY", "pair")
    HISTORY = ("hist", "SY", "YY", "pair")

    def __init__(self, objective, x0: torch.Tensor, opt: LBFGSOptions, capacity: int, bar: _Progress | None):
        self.objective = objective
        self.autograd = False  # set on the first evaluation if the objective returns losses only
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
        w = min(capacity, b)
        z = dict(dtype=self.dtype, device=self.device)
        self.rows = torch.full((w,), -1, **i64)  # original row of each physical row
        self.x = torch.zeros(w, n, **z)
        self.f = torch.zeros(w, **f64)
        self.g = torch.zeros(w, n, **z)
        self.d = torch.zeros(w, n, **z)
        self.t = torch.zeros(w, **f64)
        self.t_first = torch.zeros(w, **f64)  # each seed's first trial step, set when it is admitted
        self.prev_g = torch.zeros(w, n, **z)
        self.prev_f = torch.zeros(w, **f64)
        self.nfev = torch.zeros(w, **i64)
        self.nit = torch.zeros(w, **i64)
        self.count = torch.zeros(w, **i64)
        self.head = torch.zeros(w, **i64)
        self.gamma = torch.ones(w, **(f64 if self.m else z))  # m = 0: gd's own scaling in the field dtype
        self.first = torch.ones(w, dtype=torch.bool, device=self.device)
        k1, n_pad = self.m + 1, padded(n, self.x0.element_size())
        self.hist = torch.zeros(w, 2 * k1 if self.m else 0, n_pad, **z)
        self.pair = torch.zeros(w, 2 if self.m else 0, n_pad, **z)
        self.SY = torch.zeros(w, k1, k1, **f64)
        self.YY = torch.zeros(w, k1, k1, **f64)
        self._admit(torch.arange(w, device=self.device))

    # -- evaluation ---------------------------------------------------------------------------
    def _evaluate(self, x: torch.Tensor):
        if self.autograd:
            f, g = _autograd_evaluate(self.objective, x)
        else:
            out = self.objective(x)
            if isinstance(out, torch.Tensor):  # the losses only: gradients by autograd from now on
                self.autograd = True
                f, g = _autograd_evaluate(self.objective, x)
            else:
                f, g = objective_output(out, x)
        return f.detach().to(torch.float64), g.detach().to(self.dtype)

    def _evaluate_rows(self, mask: torch.Tensor, x_trial: torch.Tensor, f_buf, g_buf):
        """Evaluate the rows where ``mask``; ``(k, f, g)``: how many were evaluated, and
        ``f_buf, g_buf`` with those rows replaced (new tensors; the whole evaluation when every
        row is evaluated, the buffers themselves when none is)."""
        idx = torch.nonzero(mask).reshape(-1)  # one host sync per round
        k = idx.numel()
        if k == 0:
            return 0, f_buf, g_buf
        if k == mask.numel():
            f, g = self._evaluate(x_trial)
            return k, f, g
        f, g = self._evaluate(x_trial.index_select(0, idx))
        return k, f_buf.index_copy(0, idx, f), g_buf.index_copy(0, idx, g)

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
            inv = 1.0 / rowsum(g.abs()).double()  # torch's first step: min(1, 1 / |g|_1) * lr
            t_first = torch.where(inv < 1.0, inv, torch.ones_like(inv)) * self.opt.lr
            for name, value in (("rows", seeds), ("x", x), ("f", f), ("g", g), ("prev_g", g), ("prev_f", f), ("t_first", t_first)):
                getattr(self, name).index_copy_(0, use, value)
            for name, value in (("nfev", 1), ("nit", 0), ("count", 0), ("gamma", 1), ("first", True), ("t", 0)):
                getattr(self, name).index_fill_(0, use, value)
            self.head.index_fill_(0, use, 0)
            self.d.index_fill_(0, use, 0)
            for name in self.HISTORY:  # no stale pair of an earlier seed (a zero coefficient times inf is NaN)
                getattr(self, name).index_fill_(0, use, 0)
            self._admitted(use)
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

    def _admitted(self, use: torch.Tensor) -> None:
        """Hook: the rows ``use`` now hold new seeds (their state above is set)."""

    def _drop(self, slots: torch.Tensor) -> None:
        """Remove physical rows (the queue is empty): the working set shrinks to its first
        ``W - k`` rows, the surviving rows past them moving into the freed rows below.

        The history buffers (``HISTORY``, the bulk of the state: ``2 (m + 1)`` rows of ``n`` per
        seed) are updated in place, copying the moved rows only, and narrowed to a view of their
        leading rows: no new buffer, where selecting the survivors would copy the whole history
        (a fresh allocation, page-faulted in, each time a seed finishes in the run's tail). The
        other state is selected, ``[W, n]`` at most. A row's values are unchanged wherever it sits.
        """
        w, k = self.rows.numel(), slots.numel()
        kept = w - k
        dropped = torch.zeros(w, dtype=torch.bool, device=self.device)
        dropped[slots] = True
        # freed rows that stay in the working set, then the survivors past them (as many): one
        # nonzero, one read from the device, over the rows that move either way
        moving = torch.nonzero(torch.cat([dropped[:kept], ~dropped[kept:]])).reshape(-1)
        holes, movers = moving.chunk(2) if moving.numel() else (moving, moving)
        order = torch.arange(kept, device=self.device).index_copy_(0, holes, movers)  # new row i = old row order[i]
        for name in self.STATE:
            value = getattr(self, name)
            if name in self.HISTORY:
                value.index_copy_(0, holes, value.index_select(0, movers))
                setattr(self, name, value[:kept])
            else:
                setattr(self, name, value.index_select(0, order))
        self._kept(order)

    def _kept(self, keep: torch.Tensor) -> None:
        """Hook: the working set now holds the rows ``keep`` (indices, in order) of before."""

    # -- main loop ------------------------------------------------------------------------------
    def result(self) -> OptimizeResult:
        while self.rows.numel():
            status = self._iterate()
            free = self._finish(status)
            if free.numel():
                self._admit(free)
        return OptimizeResult(
            x=self.out_x, fun=self.out_f, grad_norm=self.out_gnorm, nit=self.out_nit, nfev=self.out_nfev, status=self.out_status
        )

    def _direction(self, start: torch.Tensor | None = None) -> None:
        """Pair update and L-BFGS direction per row (``-g`` on a row's first iteration).

        The pair ``s = t d``, ``y = g - g_prev`` goes into the row's spare slot and ``y, g`` into
        ``pair``; one batched product gives both against every slot (``y . s`` and ``y . y`` of
        the new pair among them). A pair passes torch's test ``y . s > 1e-10`` and is kept (the
        spare slot moves on), or not (the slot stays spare: its ``SY``/``YY`` entries are never
        read, and the direction's second product takes it with coefficient 0). The
        new pair's column of ``SY`` and row and column of ``YY`` are written either way, then
        :func:`compact_direction` gives the coefficients and a second batched product the
        direction.

        With ``m = 0`` no pair is stored: the direction is ``-gamma g``, with ``gamma = s.y / y.y``
        of the last pair that passed the acceptance test (1 before the first), i.e. gradient
        descent with L-BFGS's scaling, first step and line search.

        ``start [W]``: only these rows begin an iteration (the fixed-shape schedule); the others
        keep their history and direction (their spare slot is written: a slot with no pair,
        taken with coefficient 0).
        ``None``: every row does.
        """
        m, n = self.m, self.n
        keep = (lambda new, old: new) if start is None else (lambda new, old: where_rows(start, new, old))  # noqa: E731
        t = self.t.to(self.dtype)[:, None]
        if m == 0:  # no pair: d = -gamma g
            y = self.g - self.prev_g
            ys = rowdot(y, self.d * t)
            accept = (ys > 1e-10) & ~self.first
            if start is not None:
                accept = accept & start
            self.gamma = torch.where(accept, ys / rowdot(y, y), self.gamma)
            self.d = keep(-self.g * self.gamma[:, None], self.d)
            return
        k1 = m + 1
        ar = torch.arange(self.rows.numel(), device=self.device)
        spare = self.head
        self.hist[ar, spare, :n] = self.d * t
        y = self.pair[:, 0, :n]
        torch.sub(self.g, self.prev_g, out=y)
        self.hist[ar, spare + k1, :n] = y
        self.pair[:, 1, :n] = self.g
        dots = pair_dots(self.pair, self.hist)  # [W, 2, 2 k1]: y and g against every slot
        ys, yy = dots[ar, 0, spare], dots[ar, 0, spare + k1]
        accept = (ys > 1e-10) & ~self.first
        if start is not None:
            accept = accept & start
        self.SY[ar, :, spare] = dots[:, 0, :k1]
        self.YY[ar, :, spare] = dots[:, 0, k1:]
        self.YY[ar, spare, :] = dots[:, 0, k1:]
        step = accept.to(torch.int64)
        self.head = (self.head + step) % k1
        self.count = torch.clamp(self.count + step, max=m)
        self.gamma = torch.where(accept, ys / yy, self.gamma)
        coef, c_g = compact_direction(self.SY, self.YY, dots[:, 1], self.count, self.head, self.gamma, m)
        self.d = keep(combine(self.hist, coef, c_g, self.g), self.d)

    def _iterate(self) -> torch.Tensor:
        opt = self.opt
        w = self.rows.numel()
        status = torch.full((w,), RUNNING, dtype=torch.int64, device=self.device)
        self.nit = self.nit + 1
        self._direction()
        self.prev_g = self.g
        self.prev_f = self.f
        self.t = torch.where(self.first, self.t_first, float(opt.lr))
        self.first = torch.zeros_like(self.first)
        gtd = rowdot(self.g, self.d).double()  # [W]
        no_descent = gtd > -opt.tolerance_change
        status = torch.where(no_descent, CHANGE, status)
        live = ~no_descent
        ls_failed = torch.zeros_like(live)
        if opt.line_search == "strong_wolfe":
            max_ls = opt.eval_limit - self.nfev
            t, f_new, g_new, evals, ls_failed, x_new = strong_wolfe(self._evaluate_rows, self.x, self.d, self.f, self.g, self.t, gtd, live, max_ls)
            self.t = torch.where(live, t, self.t)
            self.nfev = self.nfev + evals
        else:
            # torch skips the evaluation on the last iteration; we evaluate there too, so that the
            # reported fun/grad belong to the reported x, but count it as torch does
            x_new = self.x + self.t.to(self.dtype)[:, None] * self.d
            _, f_new, g_new = self._evaluate_rows(live, x_new, self.f, self.g)
            self.nfev = self.nfev + (live & (self.nit != opt.max_iter)).to(torch.int64)
        # x + t d on the rows that stepped; the others keep x exactly (even where d is not finite)
        self.x = where_rows(live, x_new, self.x)
        self.f = torch.where(live, f_new, self.f)
        self.g = g_new  # equals the old g on rows that were not evaluated
        return self._stopping(status, ~live, ls_failed)

    def _stopping(self, status: torch.Tensor, decided: torch.Tensor, ls_failed: torch.Tensor) -> torch.Tensor:
        """The stopping tests after a step, in torch's order, on the rows not ``decided`` yet
        (``status`` holds the others'); ``converged_change`` becomes ``line_search_failed`` where
        the search ``ls_failed``, and non-finite values are ``non_finite`` on every row."""
        opt = self.opt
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
        tested = torch.full_like(status, RUNNING)
        for cond, code in reversed(tests):  # the first test that holds sets the status
            tested = torch.where(cond, code, tested)
        status = torch.where(decided, status, tested)
        status = torch.where(ls_failed & (status == CHANGE), LS_FAILED, status)  # ls_failed only on rows that searched
        finite = torch.isfinite(self.f) & torch.isfinite(gmax)  # amax propagates NaN and inf
        return torch.where(finite, status, NON_FINITE)


class _MaskedRun(_Run):
    """The fixed-shape schedule: every step evaluates every row once, whatever point of its
    iteration the row is at, and reads nothing from the device but once every ``CHECK_EVERY``
    steps (for GPUs, where each read is a synchronisation).

    A step (:meth:`_step`): the rows that begin an iteration compute their direction and first
    trial step and start a line search (:meth:`Search.restart`); every row's trial is evaluated;
    one :meth:`Search.round` per row either ends its search, and with it the iteration (the step
    is applied, the stopping tests run), or sets its next trial. A row that finished waits, with
    its state frozen, for the next check, which writes it out, admits queued seeds into free rows
    and drops the rows left empty. Each row's arithmetic is :class:`_Run`'s, so the runs are
    bitwise the same as the compacted schedule's.
    """

    STATE = _Run.STATE + ("status", "start")

    def __init__(self, *args):
        self.status = self.start = None  # set per admitted row by _admitted
        self.search = None
        super().__init__(*args)

    def _admitted(self, use: torch.Tensor) -> None:
        if self.status is None:  # the first admission (drops then select these rows with the rest of STATE)
            w = self.rows.numel()
            self.status = torch.full((w,), RUNNING, dtype=torch.int64, device=self.device)
            self.start = torch.ones(w, dtype=torch.bool, device=self.device)
        self.status.index_fill_(0, use, RUNNING)
        self.start.index_fill_(0, use, True)

    def _kept(self, keep: torch.Tensor) -> None:
        if self.search is not None:
            self.search.select(keep)

    def result(self) -> OptimizeResult:
        w = self.rows.numel()
        z = torch.zeros(w, dtype=torch.float64, device=self.device)
        self.search = Search(z, self.g, z, z, self.d, torch.zeros(w, dtype=torch.int64, device=self.device))
        steps = 0
        while self.rows.numel():
            self._step()
            steps += 1
            if steps % CHECK_EVERY == 0:
                self._check()
        return OptimizeResult(
            x=self.out_x, fun=self.out_f, grad_norm=self.out_gnorm, nit=self.out_nit, nfev=self.out_nfev, status=self.out_status
        )

    def _check(self) -> None:
        """The one read from the device: write out finished rows, refill them from the queue."""
        if int((self.status != RUNNING).sum()):
            free = self._finish(self.status)
            self._admit(free)

    def _step(self) -> None:
        opt = self.opt
        start = self.start
        # -- rows that begin an iteration: direction, first trial step, a new line search
        self.nit = self.nit + start.to(torch.int64)
        self._direction(start)
        self.prev_g = self.g  # rows that do not begin one kept g since they began theirs
        self.prev_f = self.f
        t0 = torch.where(self.first, self.t_first, float(opt.lr))
        self.first = self.first & ~start
        gtd = rowdot(self.g, self.d).double()
        no_descent = start & (gtd > -opt.tolerance_change)
        self.status = torch.where(no_descent, CHANGE, self.status)
        begin = start & ~no_descent
        search = self.search
        search.restart(begin, self.f, self.g, gtd, t0, self.d, opt.eval_limit - self.nfev)
        live = self.status == RUNNING  # rows in a line search (or taking their unit step)
        # -- every row's trial point; a row that finished is evaluated at its own x (step 0)
        t_eval = torch.where(live, search.t, 0.0)
        f_new, g_new = self._evaluate(self.x + t_eval.to(self.dtype)[:, None] * self.d)
        if opt.line_search == "strong_wolfe":
            search.f_new, search.g_new, search.gtd_new = f_new, g_new, rowdot(g_new, self.d).double()
            need = search.round(live, self.g)
            search.ls_iter = search.ls_iter + need.to(torch.int64)
            ended = live & ~need
            t, f_new, g_new, evals, ls_failed = search.result()
            self.nfev = self.nfev + torch.where(ended, evals, 0)
        else:
            ended = live
            t, ls_failed = search.t, torch.zeros_like(live)
            self.nfev = self.nfev + (ended & (self.nit != opt.max_iter)).to(torch.int64)
        # -- rows whose iteration ended: the step, then the stopping tests in torch's order
        self.t = torch.where(ended, t, self.t)
        self.x = where_rows(ended, self.x + self.t.to(self.dtype)[:, None] * self.d, self.x)
        self.f = torch.where(ended, f_new, self.f)
        self.g = where_rows(ended, g_new, self.g)
        status = self._stopping(torch.full_like(self.status, RUNNING), torch.zeros_like(ended), ls_failed)
        self.status = torch.where(ended, status, self.status)
        self.start = ended & (self.status == RUNNING)


# -- the registry's entries: the frame-field energy of the free angles --------------------------------
#: The objective form of the torch path (:func:`fftorch.solvers.objective.field_objective`): the
#: per-node form (:data:`~fftorch.solvers.objective.SOLVER_FORM`), 1.6 times faster per L-BFGS
#: iteration than the per-edge one on the primal graph and as fast on the dual
#: (``scripts/bench_objective.py``).
LBFGS_FORM = SOLVER_FORM
#: Parameters of :func:`lbfgs_field` and :func:`gd` (neither changes a result).
LBFGS_PARAMS = dict(chunk_size="auto", progress=False, schedule="auto")
GD_PARAMS = dict(chunk_size="auto", progress=False, schedule="auto")


def lbfgs_field(graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """The batched per-seed L-BFGS (:func:`lbfgs`) on the frame-field energy, torch path.

    Params:
        chunk_size: seeds in flight (default ``"auto"``; results do not depend on it).
        progress: a tqdm bar (default False).
        schedule: ``"auto"``, ``"compact"`` or ``"masked"`` (:func:`lbfgs`; results do not depend on it).

    Uses every field of ``options`` (history 10, strong Wolfe, ``max_iter`` 2000 by default). The
    native C implementation of the same algorithm is :func:`fftorch.solvers.native.lbfgs_field`.
    """
    options = check_inputs(graph, x0, options)
    p = check_params("lbfgs", LBFGS_PARAMS, params)
    objective, _ = field_objective(graph, LBFGS_FORM)
    return _minimise(objective, x0, options, p["chunk_size"], p["progress"], "lbfgs", field_eval_bytes(graph, x0.element_size()), p["schedule"])


def gd(graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """Gradient descent with the batched L-BFGS's strong Wolfe line search: L-BFGS with ``m = 0``.

    The direction is ``-gamma g`` with ``gamma = s.y / y.y`` of the last step whose pair passes
    L-BFGS's acceptance test ``y.s > 1e-10`` (1 before the first), the first step
    ``min(1, 1 / |g|_1) * lr`` and later trial steps ``lr``, the strong Wolfe line search, the
    stopping tests and statuses are exactly :func:`lbfgs`'s (this *is*
    ``lbfgs(objective, x0, replace(options, history_size=0))``). ``gamma`` is the
    Barzilai-Borwein scaling, so this is a BB-scaled gradient descent with a Wolfe safeguard.

    Params:
        chunk_size: seeds in flight (default ``"auto"``; results do not depend on it).
        progress: a tqdm bar (default False).
        schedule: ``"auto"``, ``"compact"`` or ``"masked"`` (:func:`lbfgs`; results do not depend on it).

    Measured on ``duck.obj`` (8 random starts, default options): it converges (every seed by the
    energy-change test) in 285-569 iterations on the primal graph and 334-631 on the dual one,
    about twice L-BFGS's (173-316, 174-195), at 1.4 evaluations per iteration (L-BFGS: 1.1).

    Uses every field of ``options`` except ``history_size`` (forced to 0).
    """
    options = check_inputs(graph, x0, options)
    p = check_params("gd", GD_PARAMS, params)
    objective, _ = field_objective(graph, LBFGS_FORM)
    return _minimise(objective, x0, replace(options, history_size=0), p["chunk_size"], p["progress"], "gd", field_eval_bytes(graph, x0.element_size()), p["schedule"])
