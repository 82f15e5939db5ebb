"""Local nonlinear smoothing (``SOLVERS["smooth"]``): each free node to the 4-fold average of its
neighbours, by colour classes (Gauss-Seidel) or all at once (Jacobi)."""

from __future__ import annotations

import math
import warnings

import torch

from fftorch._rows import rowamax
from fftorch.graph import Graph
from fftorch.graph_derived import SMOOTH_MODES
from fftorch.solvers._common import Outputs, check_inputs, check_params, evaluate, fixed_result, non_negative, positive_int
from fftorch.solvers.base import CHANGE, MAX_ITER, NON_FINITE, LBFGSOptions, OptimizeResult
from fftorch.solvers.objective import field_objective

__all__ = ["smooth", "smooth_params", "SMOOTH_MODES", "SMOOTH_PARAMS"]

#: Parameters of :func:`smooth` and their defaults.
SMOOTH_PARAMS = dict(mode="gauss-seidel", iters=5000, tol=1e-9)


def smooth_params(params: dict, dtype: torch.dtype) -> tuple[str, int, float]:
    """``(mode, iters, tol)`` from :func:`smooth`'s parameters, checked, ``tol`` floored at
    ``10 eps`` of ``dtype``; the native backend's smoothing checks them here too."""
    p = check_params("smooth", SMOOTH_PARAMS, params)
    if p["mode"] not in SMOOTH_MODES:
        raise ValueError(f'smooth: Invalid mode "{p["mode"]}". Must be one of {set(SMOOTH_MODES)}')
    iters = positive_int("smooth", "iters", p["iters"])
    return p["mode"], iters, max(non_negative("smooth", "tol", p["tol"]), 10 * torch.finfo(dtype).eps)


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

    The working set is node-major, ``[N, W]`` with each class's nodes in consecutive rows, so a
    class reads and writes one block of rows in place, and its neighbour sums are one sparse CSR
    product per class (on a surface after carrying the neighbours' crosses over). The sums keep
    ``index_add_``'s order, so the results are bit for bit those of the row-per-seed version with
    ``index_add_`` it replaced (``tests/test_optimizers.py``), in 1.3 to 1.6 times less time per
    sweep on the coarse duck (``python scripts/bench_optimizers.py --section layout``). The sweeps
    have no atomic sum, so on CUDA the same batch should give the same ``x``, ``fun``, ``nit`` and
    ``status`` twice; ``grad_norm`` comes from the edge form's gradient, which scatters with
    ``index_add_``, and may move in its last bits there.

    How the defaults were chosen (``duck.obj``, 8 random starts, one CPU thread): Gauss-Seidel with
    ``tol=1e-9`` (``LBFGSOptions.tolerance_change``'s default) stops after 984-1828 sweeps on the
    primal graph and 2250-3493 on the dual one (2-4 s for 8 seeds), with ``max |grad|`` 2e-7 and
    1e-7, so ``iters=5000`` leaves room; ``tol=1e-12`` takes 1.3-1.5 times the sweeps for the same
    energies to 5 digits, ``tol=1e-6`` stops at ``max |grad|`` 1e-4.

    ``options`` is not used (accepted for the common interface). A graph with no free node takes
    no sweep (``nit`` 0, ``converged_grad``, like the other solvers).
    """
    options = check_inputs(graph, x0, options)
    mode, iters, tol = smooth_params(params, x0.dtype)
    objective, to_full = field_objective(graph)
    if graph.n_free == 0:  # nothing to smooth: no sweep
        return fixed_result(objective, x0)
    classes = graph.smoothing_classes(mode)
    eps = torch.finfo(x0.dtype).eps
    deg = torch.bincount(graph.edge_index.reshape(-1), minlength=graph.n_nodes).to(x0.dtype)  # [N]
    # Node-major working set, the nodes of each class in consecutive rows (class after class,
    # then the fixed nodes): row r holds node order[r]'s angle for every seed in flight, so a class
    # reads and writes a block of rows in place. The arithmetic is entry by entry the same as on
    # ``[W, N]`` with index_add_: the neighbour sums are sparse CSR products whose rows keep each
    # node's neighbours in index_add_'s order (ascending node index), and the sum starts from 0.
    order = torch.cat([nodes for nodes, _, _ in classes] + [graph.boundary.nonzero().reshape(-1)])
    row = torch.empty_like(order)
    row[order] = torch.arange(order.numel(), device=order.device)
    blocks = []
    top = 0
    for nodes, src, dst in classes:
        k = nodes.numel()
        blocks.append((top, top + k, _class_sums(graph, nodes, src, dst, row[src], x0.dtype), (64 * eps * deg[nodes]).square()[:, None]))
        top += k
    out = Outputs(x0)
    seeds = torch.arange(x0.shape[0], device=x0.device)
    theta = to_full(x0.detach()).T[order].contiguous()  # [N, W] in class order
    cs = torch.cat([torch.cos(4 * theta), torch.sin(4 * theta)], dim=1)  # [N, 2W]: cos 4theta | sin 4theta
    free_rows = row[graph.free_index]
    nit = 0
    while seeds.numel():
        nit += 1
        w = theta.shape[1]
        change = torch.zeros(w, dtype=x0.dtype, device=x0.device)
        for a, b, sums, guard in blocks:  # loop over colour classes
            z = sums(cs, w)  # [k, 2W]: sum_j exp(4i theta_j) over each node's neighbours
            zc, zs = z[:, :w], z[:, w:]
            # z rotated by the old angle, z exp(-4i theta_i) = re + i im: its argument / 4 is the
            # step in (-pi/4, pi/4], and Im = sum_j sin(4 theta_j - 4 theta_i) = -grad_i / 8
            ci, si = cs[a:b, :w], cs[a:b, w:]
            re, im = zc * ci + zs * si, zs * ci - zc * si
            step = _atan2(im, re) / 4
            step = torch.where(zc * zc + zs * zs > guard, step, 0.0)
            new = theta[a:b] + step
            theta[a:b] = new
            new4 = 4 * new
            cs[a:b, :w] = torch.cos(new4)
            cs[a:b, w:] = torch.sin(new4)
            change = torch.maximum(change, step.abs().amax(dim=0))
        done = change <= tol
        last = nit >= iters
        if last or bool(done.any()):
            fin = torch.ones_like(done) if last else done
            idx = torch.nonzero(fin).reshape(-1)
            x = theta.index_select(0, free_rows).index_select(1, idx).T.contiguous()  # [k, n]
            f, g = evaluate(objective, x)
            status = torch.where(done[idx], CHANGE, MAX_ITER)
            status = torch.where(torch.isfinite(f) & torch.isfinite(rowamax(g)), status, NON_FINITE)
            k = torch.full_like(idx, nit)
            out.write(seeds[idx], x, f, rowamax(g), k, k + 1, status)
            keep = torch.nonzero(~fin).reshape(-1)
            seeds, theta, cs = seeds[keep], theta.index_select(1, keep), cs.index_select(1, torch.cat([keep, keep + w]))
    return out.result()


def _class_sums(graph, nodes, src, dst, rows, dtype):
    """The neighbour sums of one class: ``sums(cs [N, 2W], W) -> [k, 2W]``, the real and imaginary
    parts of ``z_i = sum_j exp(4i theta_j)`` over the neighbours ``j = src`` of each of the
    class's ``k`` nodes ``i = nodes[dst]`` (sorted by ``dst``, then by ``src``), read from the
    rows ``rows`` (``src``'s rows) of the working set ``cs``.

    On a planar graph one sparse product, ``[k, N]`` of ones. On the CPU each row keeps its
    entries in ``src``'s order, index_add_'s order (the CPU product adds them as stored, from 0):
    the same sums bit for bit, though the rows' columns are then not sorted, which
    ``check_invariants`` would refuse. Elsewhere the columns are sorted, as cuSPARSE expects. On a
    surface the neighbours' crosses are carried over first, ``exp(4i (theta_j + rho_ij))``
    (``rho_ji = -rho_ij``), then summed in ``src``'s order by a product over the class's directed
    edges (sorted columns on every device).
    """
    k, m, dev = nodes.numel(), src.numel(), src.device
    crow = torch.cat([dst.new_zeros(1), torch.bincount(dst, minlength=k).cumsum(0)])
    ones = torch.ones(m, dtype=dtype, device=dev)
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        if not graph.is_surface:
            if dev.type != "cpu":  # cuSPARSE expects each row's columns sorted (the order is not claimed there)
                rows = rows[torch.argsort(dst * graph.n_nodes + rows)]
            adjacency = torch.sparse_csr_tensor(crow, rows, ones, (k, graph.n_nodes))
            return lambda cs, w: adjacency @ cs
        incidence = torch.sparse_csr_tensor(crow, torch.arange(m, device=dev), ones, (k, m))
    i = nodes[dst]
    rho = graph.transport[graph.edge_ids(i, src)].to(torch.float64)
    rho = torch.where(i < src, rho, -rho)
    tc, ts = torch.cos(4.0 * rho).to(dtype)[:, None], torch.sin(4.0 * rho).to(dtype)[:, None]

    def sums(cs, w):
        nbr = cs.index_select(0, rows)  # [m, 2W]
        cj, sj = nbr[:, :w], nbr[:, w:]
        return incidence @ torch.cat([cj * tc - sj * ts, sj * tc + cj * ts], dim=1)

    return sums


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
