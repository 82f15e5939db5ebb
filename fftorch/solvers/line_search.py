"""The strong Wolfe line search of :func:`fftorch.lbfgs`, per seed (``docs/lbfgs.md`` sections 1.4 and 4).

This is torch.optim.LBFGS's ``_strong_wolfe`` (cubic interpolation, bracketing, then zoom; ``c1 =
1e-4``, ``c2 = 0.9``) run for many rows at once: every row has its own step, bracket and phase, and
the rows that need a new trial point are evaluated together. No arithmetic on a row reads another
row (reductions go through :func:`fftorch._rows.rowdot`/:func:`~fftorch._rows.rowamax`). Line-search
scalars (energies, ``g.d``, steps) are float64 whatever the field dtype.

``evaluate_rows(mask [W], x_trial [W, n], f_buf [W], g_buf [W, n]) -> (k, f, g)`` is the caller's
evaluator: it evaluates the rows where ``mask`` holds and returns how many it evaluated and the
buffers with those rows' energy and gradient in place of theirs (as new tensors: the buffers
themselves are not written).
"""

from __future__ import annotations

import torch

from fftorch._rows import rowamax, rowdot

__all__ = ["C1", "C2", "LS_TOLERANCE_CHANGE", "Search", "cubic_interpolate", "strong_wolfe", "where_rows"]

C1, C2 = 1e-4, 0.9  # strong Wolfe constants (torch.optim.LBFGS's)
LS_TOLERANCE_CHANGE = 1e-9  # torch's line search uses its own default, not the optimizer's

# line-search phases
BRACKET, ZOOM, FINISHED = 0, 1, 2


def cubic_interpolate(x1, f1, g1, x2, f2, g2, lo, hi):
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


def where_rows(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a`` on the rows where ``mask [W]`` holds, ``b`` elsewhere (any trailing shape)."""
    return torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a, b)


def strong_wolfe(evaluate_rows, x, d, f, g, t, gtd, live, max_ls):
    """Strong Wolfe line search for every live row; returns ``(t, f, g, evaluations, failed, x_t)``,
    with ``x_t = x + t d`` on the live rows (computed as the trial points are, so a row's bits do
    not depend on whether its search went past the first trial).

    Args:
        evaluate_rows: the evaluator (module docstring).
        x, d, g: ``[W, n]`` points, directions and gradients (the field dtype).
        f, t, gtd: float64 ``[W]`` energies, first trial steps and ``g.d``.
        live: bool ``[W]``, the rows that search (the others keep ``f``, ``g`` and ``t``).
        max_ls: long ``[W]``, evaluations each row may still spend.

    The first trial is evaluated for all live rows at once. Rows whose first trial satisfies
    the strong Wolfe conditions (most of them, on the frame-field energy) are done; the others
    continue on a compacted sub-batch, one :meth:`Search.round` and one evaluation of the rows
    that need a trial point at a time.
    """
    dtype = x.dtype
    x_t = x + t.to(dtype)[:, None] * d
    _, f_new, g_new = evaluate_rows(live, x_t, f, g)
    gtd_new = rowdot(g_new, d).double()
    done = (max_ls > 0) & ~(f_new > (f + C1 * t * gtd)) & (gtd_new.abs() <= -C2 * gtd)
    evals = live.to(torch.int64)
    failed = torch.zeros_like(live)
    rest = torch.nonzero(live & ~done).reshape(-1)  # host sync
    if rest.numel():
        sel = lambda v: v.index_select(0, rest)  # noqa: E731
        xr, dr, gr = sel(x), sel(d), sel(g)
        search = Search(sel(f), gr, sel(gtd), sel(t), dr, sel(max_ls))
        search.f_new, search.g_new, search.gtd_new = sel(f_new), sel(g_new), sel(gtd_new)
        fresh = torch.ones(rest.numel(), dtype=torch.bool, device=x.device)
        while True:
            need = search.round(fresh, gr, skip_empty=True)
            k, search.f_new, search.g_new = evaluate_rows(need, xr + search.t.to(dtype)[:, None] * dr, search.f_new, search.g_new)
            if k == 0:
                break
            search.gtd_new = torch.where(need, rowdot(search.g_new, dr).double(), search.gtd_new)
            search.ls_iter = search.ls_iter + need.to(torch.int64)
            fresh = need
        t_r, f_r, g_r, ev_r, fail_r = search.result()
        t = t.index_copy(0, rest, t_r)
        x_t = x_t.index_copy(0, rest, xr + t_r.to(dtype)[:, None] * dr)
        f_new = f_new.index_copy(0, rest, f_r)
        g_new = g_new.index_copy(0, rest, g_r)
        evals = evals.index_add(0, rest, ev_r - 1)  # the first trial is counted above
        failed = failed.index_copy(0, rest, fail_r)
    return t, f_new, g_new, evals, failed, x_t


class Search:
    """One strong Wolfe line search per row: the locals of torch.optim.lbfgs._strong_wolfe as
    ``[W]`` tensors (``[W, n]`` for gradients), advanced one round at a time by :meth:`round`.

    A row's search starts at a point with energy ``f``, gradient ``g``, ``g.d = gtd`` and a first
    trial step ``t``; the caller evaluates the trial ``x + t d`` into ``f_new, g_new, gtd_new`` and
    calls :meth:`round` with the rows it evaluated. :func:`strong_wolfe` loops over rounds on a
    compacted sub-batch; the fixed-shape schedule of :func:`fftorch.lbfgs` runs one round per
    step on every row, with rows at different points of their searches (:meth:`restart` starts
    new searches on some rows). Either way a row's arithmetic is the same.
    """

    def __init__(self, f, g, gtd, t, d, max_ls):
        w, n = g.shape
        dev = g.device
        f64 = dict(dtype=torch.float64, device=dev)
        self.f, self.gtd, self.t, self.max_ls = f, gtd, t, max_ls
        self.d_norm = rowamax(d)
        self.f_new, self.g_new, self.gtd_new = f.clone(), g.clone(), gtd.clone()
        self.ls_iter = torch.zeros(w, dtype=torch.int64, device=dev)  # evaluations after the first trial
        self.t_prev, self.f_prev, self.gtd_prev, self.g_prev = torch.zeros(w, **f64), f, gtd, g
        self.br_t = torch.zeros(w, 2, **f64)  # bracket steps
        self.br_f = torch.zeros(w, 2, **f64)
        self.br_gtd = torch.zeros(w, 2, **f64)
        self.br_g = torch.zeros(w, 2, n, dtype=g.dtype, device=dev)
        self.low = torch.zeros(w, dtype=torch.int64, device=dev)
        self.phase = torch.full((w,), BRACKET, dtype=torch.int64, device=dev)
        self.insuf = torch.zeros(w, dtype=torch.bool, device=dev)
        self.quick = torch.zeros(w, dtype=torch.bool, device=dev)  # the first trial satisfied the conditions

    FIELDS = ("f", "gtd", "t", "max_ls", "d_norm", "f_new", "g_new", "gtd_new", "ls_iter", "t_prev", "f_prev", "gtd_prev", "g_prev",
              "br_t", "br_f", "br_gtd", "br_g", "low", "phase", "insuf", "quick")

    def restart(self, rows, f, g, gtd, t, d, max_ls) -> None:
        """Start a new search on the rows where ``rows [W]`` holds (the others keep theirs)."""
        w = lambda new, old: torch.where(rows, new, old)  # noqa: E731
        self.f, self.gtd, self.t, self.max_ls = w(f, self.f), w(gtd, self.gtd), w(t, self.t), w(max_ls, self.max_ls)
        self.d_norm = w(rowamax(d), self.d_norm)
        self.ls_iter = w(torch.zeros_like(self.ls_iter), self.ls_iter)
        self.t_prev = w(torch.zeros_like(self.t_prev), self.t_prev)
        self.f_prev, self.gtd_prev = w(f, self.f_prev), w(gtd, self.gtd_prev)
        self.g_prev = where_rows(rows, g, self.g_prev)
        self.phase = w(torch.full_like(self.phase, BRACKET), self.phase)
        self.insuf = self.insuf & ~rows
        self.quick = self.quick & ~rows

    def select(self, keep: torch.Tensor) -> None:
        """Keep the rows ``keep`` (indices), in that order."""
        for name in self.FIELDS:
            setattr(self, name, getattr(self, name).index_select(0, keep))

    def result(self):
        """``(t, f, g, evaluations, failed)`` of each row's search (meaningful once it finished):
        the bracket's low end, the evaluations it made, and ``failed`` where the search went past
        its first trial and ended on the start point (step 0: no trial was better)."""
        ar = torch.arange(self.low.numel(), device=self.low.device)
        t_out = self.br_t[ar, self.low]
        return t_out, self.br_f[ar, self.low], self.br_g[ar, self.low], self.ls_iter + 1, ~self.quick & (t_out == 0)

    def round(self, fresh: torch.Tensor, g: torch.Tensor, skip_empty: bool = False) -> torch.Tensor:
        """Take the rows where ``fresh`` holds an unprocessed evaluation of their trial through
        one pass of torch's loop (bracketing, then zoom): each row ends its search (``phase``
        FINISHED) or sets its next trial step ``t``. Returns the rows that need an evaluation at
        ``x + t d``; the caller evaluates them and adds 1 to their ``ls_iter``. ``g [W, n]`` is the
        gradient at each row's start point. ``skip_empty``: skip each of the three phases (a read
        from the device each) when no row is in it, which changes nothing but the number of
        operations (the CPU's compacted schedule; a GPU's fixed-shape one runs them all).
        """
        f, gtd, t, f_new, gtd_new = self.f, self.gtd, self.t, self.f_new, self.gtd_new
        ls_iter, max_ls, t_prev, f_prev, gtd_prev, g_prev = self.ls_iter, self.max_ls, self.t_prev, self.f_prev, self.gtd_prev, self.g_prev
        br_t, br_f, br_gtd, br_g, low, phase, insuf = self.br_t, self.br_f, self.br_gtd, self.br_g, self.low, self.phase, self.insuf
        ar = torch.arange(t.numel(), device=t.device)

        # ---- bracketing phase, rows with a fresh evaluation ------------------------------------
        br = fresh & (phase == BRACKET)
        to_zoom = extrapolate = torch.zeros_like(fresh)
        if not skip_empty or bool(br.any()):
            exhausted = br & (ls_iter >= max_ls)
            armijo_fail = (f_new > (f + C1 * t * gtd)) | ((ls_iter > 1) & (f_new >= f_prev))
            to_zoom_a = br & ~exhausted & armijo_fail
            wolfe = br & ~exhausted & ~armijo_fail & (gtd_new.abs() <= -C2 * gtd)
            to_zoom_c = br & ~exhausted & ~armijo_fail & ~wolfe & (gtd_new >= 0)
            extrapolate = br & ~exhausted & ~armijo_fail & ~wolfe & ~to_zoom_c
            to_zoom = to_zoom_a | to_zoom_c
            self.quick = self.quick | (wolfe & (ls_iter == 0))
            # bracket [t_prev, t] for zoom; [t] for Wolfe; [0, t] when exhausted
            set_pair = to_zoom | exhausted
            b0_t = torch.where(exhausted, torch.zeros_like(t), t_prev)
            b0_f = torch.where(exhausted, f, f_prev)
            b0_g = where_rows(exhausted, g, g_prev)
            br_t = torch.where(set_pair[:, None], torch.stack([b0_t, t], 1), torch.where(wolfe[:, None], t[:, None].expand(-1, 2), br_t))
            br_f = torch.where(set_pair[:, None], torch.stack([b0_f, f_new], 1), torch.where(wolfe[:, None], f_new[:, None].expand(-1, 2), br_f))
            br_gtd = torch.where(to_zoom[:, None], torch.stack([gtd_prev, gtd_new], 1), br_gtd)
            br_g = torch.where(
                set_pair[:, None, None],
                torch.stack([b0_g, self.g_new], 1),
                torch.where(wolfe[:, None, None], self.g_new[:, None, :].expand(-1, 2, -1), br_g),
            )
            low = torch.where(set_pair, torch.where(br_f[:, 0] <= br_f[:, 1], 0, 1), torch.where(wolfe, 0, low))
            phase = torch.where(to_zoom, ZOOM, torch.where(wolfe | exhausted, FINISHED, phase))
        if not skip_empty or bool(extrapolate.any()):  # extrapolation: a new trial step
            min_step = t + 0.01 * (t - t_prev)
            max_step = t * 10
            t_ext = cubic_interpolate(t_prev, f_prev, gtd_prev, t, f_new, gtd_new, min_step, max_step)
            t_prev = torch.where(extrapolate, t, t_prev)
            f_prev = torch.where(extrapolate, f_new, f_prev)
            g_prev = where_rows(extrapolate, self.g_new, g_prev)
            gtd_prev = torch.where(extrapolate, gtd_new, gtd_prev)
            t = torch.where(extrapolate, t_ext, t)

        # ---- zoom phase, rows with a fresh evaluation of a zoom trial --------------------------
        zr = fresh & (phase == ZOOM) & ~to_zoom  # rows that were already zooming
        if not skip_empty or bool(zr.any()):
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
            br_g = torch.where(from_low[..., None], br_g[ar, low][:, None, :], torch.where(from_trial[..., None], self.g_new[:, None, :], br_g))
            low = torch.where(worse, torch.where(br_f[:, 0] <= br_f[:, 1], 0, 1), low)
            phase = torch.where(wolfe_z, FINISHED, phase)

        # ---- zoom loop head: next trial point or stop ------------------------------------------
        zoom = phase == ZOOM
        if not skip_empty or bool(zoom.any()):
            stop = zoom & ((ls_iter >= max_ls) | ((br_t[:, 1] - br_t[:, 0]).abs() * self.d_norm < LS_TOLERANCE_CHANGE))
            phase = torch.where(stop, FINISHED, phase)
            zoom = zoom & ~stop
            lo_t, hi_t = br_t.amin(dim=1), br_t.amax(dim=1)
            t_z = cubic_interpolate(br_t[:, 0], br_f[:, 0], br_gtd[:, 0], br_t[:, 1], br_f[:, 1], br_gtd[:, 1], lo_t, hi_t)
            eps = 0.1 * (hi_t - lo_t)
            near = torch.minimum(hi_t - t_z, t_z - lo_t) < eps
            jump = near & (insuf | (t_z >= hi_t) | (t_z <= lo_t))
            t_j = torch.where((t_z - hi_t).abs() < (t_z - lo_t).abs(), hi_t - eps, lo_t + eps)
            t_z = torch.where(jump, t_j, t_z)
            insuf = torch.where(zoom, near & ~jump, insuf)
            t = torch.where(zoom, t_z, t)

        self.t, self.t_prev, self.f_prev, self.gtd_prev, self.g_prev = t, t_prev, f_prev, gtd_prev, g_prev
        self.br_t, self.br_f, self.br_gtd, self.br_g, self.low, self.phase, self.insuf = br_t, br_f, br_gtd, br_g, low, phase, insuf
        return extrapolate | zoom
