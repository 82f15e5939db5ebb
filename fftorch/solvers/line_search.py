"""The strong Wolfe line search of :func:`fftorch.lbfgs`, per seed (``docs/lbfgs.md`` sections 1.4 and 4).

This is torch.optim.LBFGS's ``_strong_wolfe`` (cubic interpolation, bracketing, then zoom; ``c1 =
1e-4``, ``c2 = 0.9``) run for many rows at once: every row has its own step, bracket and phase, and
the rows that need a new trial point are evaluated together. No arithmetic on a row reads another
row (reductions go through :func:`fftorch._rows.rowdot`/:func:`~fftorch._rows.rowamax`). Line-search
scalars (energies, ``g.d``, steps) are float64 whatever the field dtype.

``evaluate_rows(mask [W], x_trial [W, n], f_buf [W], g_buf [W, n]) -> int`` is the caller's
evaluator: it evaluates the rows where ``mask`` holds, writes their energy and gradient into the
buffers, and returns how many rows it evaluated.
"""

from __future__ import annotations

import torch

from fftorch._rows import rowamax, rowdot

__all__ = ["C1", "C2", "LS_TOLERANCE_CHANGE", "cubic_interpolate", "strong_wolfe", "where_rows"]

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
    """Strong Wolfe line search for every live row; returns ``(t, f, g, evaluations, failed)``.

    Args:
        evaluate_rows: the evaluator (module docstring).
        x, d, g: ``[W, n]`` points, directions and gradients (the field dtype).
        f, t, gtd: float64 ``[W]`` energies, first trial steps and ``g.d``.
        live: bool ``[W]``, the rows that search (the others keep ``f``, ``g`` and ``t``).
        max_ls: long ``[W]``, evaluations each row may still spend.

    The first trial is evaluated for all live rows at once. Rows whose first trial satisfies
    the strong Wolfe conditions (most of them, on the frame-field energy) are done; the others
    continue in :func:`_wolfe_machine` on a compacted sub-batch.
    """
    dtype = x.dtype
    f_new, g_new = f.clone(), g.clone()
    evaluate_rows(live, x + t.to(dtype)[:, None] * d, f_new, g_new)
    gtd_new = rowdot(g_new, d).double()
    done = (max_ls > 0) & ~(f_new > (f + C1 * t * gtd)) & (gtd_new.abs() <= -C2 * gtd)
    evals = live.to(torch.int64)
    failed = torch.zeros_like(live)
    rest = torch.nonzero(live & ~done).reshape(-1)  # host sync
    if rest.numel():
        sel = lambda v: v.index_select(0, rest)  # noqa: E731
        t_r, f_r, g_r, ev_r, fail_r = _wolfe_machine(
            evaluate_rows, sel(x), sel(d), sel(f), sel(g), sel(gtd), sel(t), sel(max_ls), sel(f_new), sel(g_new), sel(gtd_new)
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
        b0_g = where_rows(exhausted, g, g_prev)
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
        t_ext = cubic_interpolate(t_prev, f_prev, gtd_prev, t, f_new, gtd_new, min_step, max_step)
        t_prev = torch.where(extrapolate, t, t_prev)
        f_prev = torch.where(extrapolate, f_new, f_prev)
        g_prev = where_rows(extrapolate, g_new, g_prev)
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
        t_z = cubic_interpolate(br_t[:, 0], br_f[:, 0], br_gtd[:, 0], br_t[:, 1], br_f[:, 1], br_gtd[:, 1], lo_t, hi_t)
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
