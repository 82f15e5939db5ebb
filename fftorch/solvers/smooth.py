"""Local nonlinear smoothing (``SOLVERS["smooth"]``): each free node to the 4-fold average of its
neighbours, by colour classes (Gauss-Seidel) or all at once (Jacobi)."""

from __future__ import annotations

import math

import torch

from fftorch._rows import put_columns, rowamax, take_columns
from fftorch.graph import Graph
from fftorch.graph_derived import SMOOTH_MODES
from fftorch.solvers._common import Outputs, check_inputs, check_params, evaluate, fixed_result, non_negative, positive_int
from fftorch.solvers.base import CHANGE, MAX_ITER, NON_FINITE, LBFGSOptions, OptimizeResult
from fftorch.solvers.objective import field_objective

__all__ = ["smooth", "SMOOTH_MODES", "SMOOTH_PARAMS"]

#: Parameters of :func:`smooth` and their defaults.
SMOOTH_PARAMS = dict(mode="gauss-seidel", iters=5000, tol=1e-9)


def smooth(graph: Graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """Local nonlinear smoothing: every free node set to the 4-fold average of its neighbours.

    One iteration (a sweep) replaces each free angle by ``arg(sum_j exp(4 i theta_j)) / 4`` over
    all its neighbours ``j`` (fixed ones included), chosen among the four equivalent angles as the
    one nearest the old value (the step is ``arg(z_i exp(-4 i theta_i)) / 4`` in ``(-pi/4, pi/4]``,
    so the field stays continuous; the energy is unchanged by quarter turns). Where the sum is ~0
    (``|z| <= 64 eps deg``, ``deg`` the node's degree) the average is undefined and the old angle
    is kept.

    * ``mode="gauss-seidel"`` (default): the free nodes are greedily coloured once
      (:meth:`fftorch.Graph.free_colouring`, memoised on the graph) and one colour class is updated at a time,
      reading the newest values. Each node update is the exact minimiser of the energy over that
      node with its neighbours fixed (``E_i = const - 2 Re(conj(z) exp(4 i theta_i))``), so the
      energy never increases: block coordinate descent.
    * ``mode="jacobi"``: all free nodes at once from the previous sweep's values. Not monotone; it
      can oscillate in a two-cycle where the graph is (nearly) bipartite, which the dual graph of a
      regular triangulation (a honeycomb) is: on ``duck.obj``'s dual graph it does not converge in
      5000 sweeps (mean energy 2613 against 371 for Gauss-Seidel); on the primal graph it
      converges, in about twice as many sweeps as Gauss-Seidel.

    A fixed point is a critical point of the energy: ``theta_i = arg(z_i) / 4`` means
    ``Im(z_i exp(-4 i theta_i)) = sum_j sin(4 (theta_j - theta_i)) = 0`` at every free node, which is
    ``dE/dtheta_i = 8 sum_j sin(4 (theta_i - theta_j)) = 0`` (a kept angle where ``z_i = 0`` also
    has zero gradient). Conversely, a critical point is a fixed point where every free node sits
    at the minimum of its own terms (``Re(z_i exp(-4 i theta_i)) > 0``); at a node where it is
    negative (a local maximum) the update turns the node by ``pi/4``.

    Each seed stops when its largest angle change in a sweep is ``<= tol`` (``converged_change``),
    else after ``iters`` sweeps (``max_iter``); a stopped seed leaves the working set. ``nfev``
    counts sweeps plus the final energy evaluation (a sweep reads every edge once, like one energy
    evaluation). Convergence is linear with a rate that degrades with mesh size (like any
    Gauss-Seidel on a Laplacian), so thousands of sweeps are normal.

    Params:
        mode: ``"gauss-seidel"`` (default) or ``"jacobi"``.
        iters: sweep limit (default 5000).
        tol: largest angle change per sweep to stop at (default 1e-9; never below
            ``10 * finfo(dtype).eps``, i.e. about 1.2e-6 in float32, where 1e-9 is below rounding).

    How the defaults were chosen (``duck.obj``, 8 random starts, one CPU thread): Gauss-Seidel with
    ``tol=1e-9`` (``LBFGSOptions.tolerance_change``'s default) stops after 984-1828 sweeps on the
    primal graph and 2250-3493 on the dual one (2-4 s for 8 seeds), with ``max |grad|`` 2e-7 and
    1e-7, so ``iters=5000`` leaves room; ``tol=1e-12`` takes 1.3-1.5 times the sweeps for the same
    energies to 5 digits, ``tol=1e-6`` stops at ``max |grad|`` 1e-4.

    ``options`` is not used (accepted for the common interface). A graph with no free node takes
    no sweep (``nit`` 0, ``converged_grad``, like the other solvers).
    """
    options = check_inputs(graph, x0, options)
    p = check_params("smooth", SMOOTH_PARAMS, params)
    if p["mode"] not in SMOOTH_MODES:
        raise ValueError(f'smooth: Invalid mode "{p["mode"]}". Must be one of {set(SMOOTH_MODES)}')
    iters = positive_int("smooth", "iters", p["iters"])
    tol = max(non_negative("smooth", "tol", p["tol"]), 10 * torch.finfo(x0.dtype).eps)
    objective, to_full = field_objective(graph)
    if graph.n_free == 0:  # nothing to smooth: no sweep
        return fixed_result(objective, x0)
    classes = graph.smoothing_classes(p["mode"])
    eps = torch.finfo(x0.dtype).eps
    deg = torch.bincount(graph.edge_index.reshape(-1), minlength=graph.n_nodes).to(x0.dtype)  # [N]
    guards = [(64 * eps * deg[nodes]).square() for nodes, _, _ in classes]  # [k] per class, on |z|^2
    turns = [_class_transport(graph, nodes, src, dst, x0.dtype) for nodes, src, dst in classes]
    out = Outputs(x0)
    seeds = torch.arange(x0.shape[0], device=x0.device)
    theta = to_full(x0.detach())  # [W, N] the working set
    c, s = torch.cos(4 * theta), torch.sin(4 * theta)  # [W, N]
    nit = 0
    free = graph.free_index
    while seeds.numel():
        nit += 1
        change = torch.zeros(seeds.numel(), dtype=x0.dtype, device=x0.device)
        for (nodes, src, dst), guard, turn in zip(classes, guards, turns):  # loop over colour classes
            w, k = theta.shape[0], nodes.numel()
            cj, sj = take_columns(c, src), take_columns(s, src)
            if turn is not None:  # a surface: the neighbours' crosses carried over, exp(4i (theta_j + rho_ij))
                cj, sj = cj * turn[0] - sj * turn[1], sj * turn[0] + cj * turn[1]
            zc = torch.zeros(w, k, dtype=theta.dtype, device=theta.device).index_add_(1, dst, cj)  # [W, k]
            zs = torch.zeros(w, k, dtype=theta.dtype, device=theta.device).index_add_(1, dst, sj)
            # z rotated by the old angle: w = z exp(-4i theta_i); its argument / 4 is the step in
            # (-pi/4, pi/4], and Im w = sum_j sin(4 theta_j - 4 theta_i) = -grad_i / 8
            ci, si = take_columns(c, nodes), take_columns(s, nodes)
            re, im = zc * ci + zs * si, zs * ci - zc * si
            step = _atan2(im, re) / 4
            step = torch.where(zc * zc + zs * zs > guard, step, torch.zeros_like(step))
            new = take_columns(theta, nodes) + step
            put_columns(theta, nodes, new)
            put_columns(c, nodes, torch.cos(4 * new))
            put_columns(s, nodes, torch.sin(4 * new))
            change = torch.maximum(change, step.abs().amax(dim=1))
        done = change <= tol
        last = nit >= iters
        if last or bool(done.any()):
            fin = torch.ones_like(done) if last else done
            idx = torch.nonzero(fin).reshape(-1)
            x = take_columns(theta[idx], free)
            f, g = evaluate(objective, x)
            status = torch.where(done[idx], CHANGE, MAX_ITER)
            status = torch.where(torch.isfinite(f) & torch.isfinite(rowamax(g)), status, NON_FINITE)
            k = torch.full_like(idx, nit)
            out.write(seeds[idx], x, f, rowamax(g), k, k + 1, status)
            keep = torch.nonzero(~fin).reshape(-1)
            seeds, theta, c, s = seeds[keep], theta[keep], c[keep], s[keep]
    return out.result()


def _class_transport(graph, nodes, src, dst, dtype):
    """On a surface, ``(cos 4 rho_ij, sin 4 rho_ij)`` ``[m]`` for the class's directed edges
    ``j = src -> i = nodes[dst]`` (``rho_ji = -rho_ij``); None on a planar graph."""
    if not graph.is_surface:
        return None
    i = nodes[dst]
    rho = graph.transport[graph.edge_ids(i, src)].to(torch.float64)
    rho = torch.where(i < src, rho, -rho)
    return torch.cos(4.0 * rho).to(dtype), torch.sin(4.0 * rho).to(dtype)


def _atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``atan2(y, x)`` in ``(-pi, pi]`` from ``atan(y / x)`` and the quadrant.

    ``torch.atan2``'s SIMD and scalar code paths round differently (about 1.6% of random float64
    inputs differ in the last bit on this CPU), so where a row's entries fall in the vectorised
    loop, which depends on the batch size, would change a seed's result; ``atan`` and division
    agree on both paths, which keeps every row independent of the others. ``atan2(0, 0)`` is NaN
    here (callers guard it).
    """
    x = x + 0.0  # -0 -> +0, so that x >= 0 picks the right half-plane
    base = torch.atan(y / x)  # (-pi/2, pi/2); +-pi/2 for x = 0
    return torch.where(x >= 0, base, torch.where(y >= 0, base + math.pi, base - math.pi))
