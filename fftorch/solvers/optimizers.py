"""Alternative optimisers of the free angles, behind one interface, for ablation studies.

Every entry of :data:`OPTIMIZERS` is called as::

    result = OPTIMIZERS[name](graph, x0, options, **params)   # -> fftorch.optim.OptimizeResult

with ``graph`` a :class:`fftorch.Graph`, ``x0 [B, n_free]`` the starting free angles (columns in
``graph.free_index`` order; the boundary stays at ``graph.boundary_angle``, as in
:func:`fftorch.field_objective`) and ``options`` a :class:`fftorch.LBFGSOptions` of which each
optimiser reads the fields named below. The result has one row per seed (``x`` in ``x0``'s dtype
and device; ``fun`` and ``grad_norm = max |grad|`` float64, of the returned ``x``; ``nit``,
``nfev``; ``status`` indexing :data:`fftorch.optim.STATUS`). An unknown parameter raises a
ValueError naming the allowed ones.

================  ==========================================  ============================  ============================
name              method                                      params (defaults)             options fields used
================  ==========================================  ============================  ============================
``lbfgs``         :func:`fftorch.lbfgs` (per-seed L-BFGS)     ``chunk_size="auto"``         all
``gd``            the same with history ``m = 0``: direction  ``chunk_size="auto"``         all but ``history_size``
                  ``-gamma g``, same line search and tests                                  (forced to 0)
``adam``          ``torch.optim.Adam`` on the stacked seeds   ``lr=0.01``, ``iters=2000``   ``tolerance_grad``
``smooth``        nonlinear smoothing: each free node to the  ``mode="gauss-seidel"``,      none
                  4-fold average of its neighbours            ``iters=5000``, ``tol=1e-9``
``newton``        truncated Newton-CG (exact sparse Hessian,  ``max_iter=200``,             ``tolerance_grad``,
                  Steihaug-style CG, Armijo backtracking)     ``cg_iter=50``                ``tolerance_change``
``scipy-lbfgsb``  SciPy L-BFGS-B seed by seed, NumPy float64  ``ftol=2.2e-9``,              ``history_size`` (maxcor),
                  (:mod:`fftorch.external`)                   ``gtol=1e-5``, ``maxls=20``   ``max_iter``
================  ==========================================  ============================  ============================

Per-seed independence: ``lbfgs``, ``gd``, ``adam``, ``smooth`` and ``newton`` keep every piece
of state per seed and no row's arithmetic reads another row, so a seed gives the same result
alone as inside any batch (tested); ``scipy-lbfgsb`` runs seed by seed by construction. The
defaults were chosen on ``../shared/meshes/duck.obj`` (both graphs, 8 random starts; see each
function's docstring for the numbers; ``scripts/compare_optimizers.py`` reruns them).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from fftorch._rows import rowamax, rowdot
from fftorch.solvers.lbfgs import CHANGE, GRAD, LS_FAILED, MAX_ITER, NON_FINITE, RUNNING
from fftorch.solvers.lbfgs import lbfgs as _lbfgs
from fftorch.energy import hessian_operator
from fftorch.solvers.scipy_lbfgsb import SCIPY_STOPPING
from fftorch.graph import Graph
from fftorch.solvers.base import LBFGSOptions, OptimizeResult
from fftorch.solvers.objective import field_objective

__all__ = ["OPTIMIZERS", "DEFAULTS", "smoothing_classes", "free_colouring"]


SMOOTH_MODES = ("jacobi", "gauss-seidel")

#: Default parameters of each optimiser (see the module docstring's table).
DEFAULTS = {
    "lbfgs": dict(chunk_size="auto"),
    "gd": dict(chunk_size="auto"),
    "adam": dict(lr=0.01, iters=2000),
    "smooth": dict(mode="gauss-seidel", iters=5000, tol=1e-9),
    "newton": dict(max_iter=200, cg_iter=50),
    "scipy-lbfgsb": dict(SCIPY_STOPPING),
}

ARMIJO_C1 = 1e-4  # newton: sufficient decrease constant
BACKTRACK = 0.5  # newton: step reduction per rejected trial
MAX_BACKTRACK = 40  # newton: trials per line search (0.5**40 ~ 1e-12)


# -- shared plumbing -------------------------------------------------------------------------------
def _params(name: str, params: dict) -> dict:
    defaults = DEFAULTS[name]
    unknown = sorted(set(params) - set(defaults))
    if unknown:
        allowed = ", ".join(defaults) if defaults else "none"
        raise ValueError(f"{name}: unknown parameter(s) {', '.join(map(repr, unknown))}; allowed: {allowed}")
    return {**defaults, **params}


def _positive_int(name: str, key: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: {key} must be a positive int, got {value!r}")
    return int(value)


def _non_negative(name: str, key: str, value, positive: bool = False) -> float:
    ok = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (positive and value == 0):
        raise ValueError(f"{name}: {key} must be a {'positive' if positive else 'non-negative'} finite number, got {value!r}")
    return float(value)


def _check(graph: Graph, x0: torch.Tensor, options) -> LBFGSOptions:
    if not isinstance(graph, Graph):
        raise TypeError(f"graph must be a fftorch.Graph, got {type(graph).__name__}")
    if not isinstance(x0, torch.Tensor) or x0.dim() != 2 or not x0.is_floating_point():
        raise ValueError(f"x0 must be a floating point tensor [B, n_free], got {getattr(x0, 'shape', type(x0))}")
    if x0.shape[0] == 0 or x0.shape[1] != graph.n_free:
        raise ValueError(f"x0 must be [B, n_free] with B >= 1 and n_free={graph.n_free}, got {list(x0.shape)}")
    if x0.device != graph.device:
        raise ValueError(f"x0 is on {x0.device} but the graph is on {graph.device}: use graph.to(x0.device)")
    if options is None:
        return LBFGSOptions()
    if not isinstance(options, LBFGSOptions):
        raise TypeError(f"options must be a fftorch.LBFGSOptions, got {type(options).__name__}")
    return options


class _Outputs:
    """Per-seed outputs, written as seeds finish (rows of the working set map to seeds)."""

    def __init__(self, x0: torch.Tensor):
        b, dev = x0.shape[0], x0.device
        self.x = x0.detach().clone()
        self.fun = torch.zeros(b, dtype=torch.float64, device=dev)
        self.grad_norm = torch.zeros(b, dtype=torch.float64, device=dev)
        self.nit = torch.zeros(b, dtype=torch.int64, device=dev)
        self.nfev = torch.zeros(b, dtype=torch.int64, device=dev)
        self.status = torch.full((b,), RUNNING, dtype=torch.int64, device=dev)

    def write(self, seeds, x, fun, grad_norm, nit, nfev, status) -> None:
        self.x.index_copy_(0, seeds, x)
        for name, value in (("fun", fun), ("grad_norm", grad_norm), ("nit", nit), ("nfev", nfev), ("status", status)):
            getattr(self, name).index_copy_(0, seeds, value.to(getattr(self, name).dtype))

    def result(self) -> OptimizeResult:
        return OptimizeResult(x=self.x, fun=self.fun, grad_norm=self.grad_norm, nit=self.nit, nfev=self.nfev, status=self.status)


def _evaluate(objective, x: torch.Tensor):
    f, g = objective(x)
    return f.detach().double(), g.detach().to(x.dtype)


# -- lbfgs and gd ---------------------------------------------------------------------------------
def lbfgs(graph: Graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """The batched per-seed L-BFGS (:func:`fftorch.lbfgs`) on the frame-field energy.

    Params:
        chunk_size: seeds in flight (default ``"auto"``; results do not depend on it).

    Uses every field of ``options`` (history 10, strong Wolfe, ``max_iter`` 2000 by default).
    """
    options = _check(graph, x0, options)
    p = _params("lbfgs", params)
    objective, _ = field_objective(graph)
    return _lbfgs(objective, x0, options, chunk_size=p["chunk_size"])


def gd(graph: Graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """Gradient descent with the batched L-BFGS's strong Wolfe line search: L-BFGS with ``m = 0``.

    The direction is ``-gamma g`` with ``gamma = s.y / y.y`` of the last step whose pair passes
    L-BFGS's acceptance test ``y.s > 1e-10`` (1 before the first), the first step
    ``min(1, 1 / |g|_1) * lr`` and later trial steps ``lr``, the strong Wolfe line search, the
    stopping tests and statuses are exactly :func:`fftorch.lbfgs`'s (this *is*
    ``fftorch.lbfgs(objective, x0, replace(options, history_size=0))``). ``gamma`` is the
    Barzilai-Borwein scaling, so this is a BB-scaled gradient descent with a Wolfe safeguard.

    Params:
        chunk_size: seeds in flight (default ``"auto"``; results do not depend on it).

    Measured on ``duck.obj`` (8 random starts, default options): it converges (every seed by the
    energy-change test) in 285-569 iterations on the primal graph and 334-631 on the dual one,
    about twice L-BFGS's (173-316, 174-195), at 1.4 evaluations per iteration (L-BFGS: 1.1).

    Uses every field of ``options`` except ``history_size`` (forced to 0).
    """
    options = _check(graph, x0, options)
    p = _params("gd", params)
    objective, _ = field_objective(graph)
    return _lbfgs(objective, x0, dataclasses.replace(options, history_size=0), chunk_size=p["chunk_size"])


# -- adam -----------------------------------------------------------------------------------------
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
    options = _check(graph, x0, options)
    p = _params("adam", params)
    lr = _non_negative("adam", "lr", p["lr"], positive=True)
    iters = _positive_int("adam", "iters", p["iters"])
    objective, _ = field_objective(graph)
    b, dev = x0.shape[0], x0.device
    out = _Outputs(x0)
    x = x0.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([x], lr=lr, foreach=False)
    active = torch.ones(b, dtype=torch.bool, device=dev)
    grad = torch.zeros_like(x0)
    for k in range(iters + 1):  # loop over iterations, vectorised over seeds
        idx = torch.nonzero(active).reshape(-1)  # one host sync per iteration
        if idx.numel() == 0:
            break
        xa = x.detach().index_select(0, idx)
        f, g = _evaluate(objective, xa)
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


# -- smooth ---------------------------------------------------------------------------------------
def free_colouring(graph: Graph) -> torch.Tensor:
    """Greedy colouring of the free nodes (no two adjacent free nodes share a colour), cached.

    Long ``[N]`` on the graph's device: the colour of each free node (0, 1, ...), -1 on fixed
    nodes. Greedy in a fixed pseudo-random node order (NumPy generator seeded 0), computed in
    parallel rounds (Jones-Plassmann): each round colours the uncoloured nodes that precede all
    their uncoloured neighbours in the order, each with the smallest colour its coloured neighbours
    do not use, which is the sequential greedy colouring in that order. Deterministic.
    """

    def make():
        i, j = graph.edge_index.cpu().numpy()
        free = ~graph.boundary.cpu().numpy()
        n = graph.n_nodes
        keep = free[i] & free[j]
        src, dst = np.concatenate([i[keep], j[keep]]), np.concatenate([j[keep], i[keep]])
        prio = np.random.default_rng(0).permutation(n)
        colour = np.where(free, -1, -2)
        width = int(np.bincount(src, minlength=n).max(initial=0)) + 1
        while (colour == -1).any():  # rounds (O(log n) for random priorities), vectorised over nodes
            unc = colour == -1
            beaten = np.zeros(n, dtype=bool)
            e = unc[src] & unc[dst] & (prio[src] > prio[dst])
            beaten[dst[e]] = True
            pick = unc & ~beaten
            used = np.zeros((n, width), dtype=bool)
            e = pick[dst] & (colour[src] >= 0)
            used[dst[e], colour[src[e]]] = True
            colour[pick] = np.argmin(used[pick], axis=1)  # the first unused colour
        return torch.from_numpy(np.where(colour >= 0, colour, -1)).to(graph.device)

    return graph._cached("free_colouring", make)


def smoothing_classes(graph: Graph, mode: str = "gauss-seidel") -> tuple:
    """The update classes of :func:`smooth`, cached on the graph.

    A tuple of ``(nodes [k], src [m], dst [m])`` long tensors: the free nodes updated together,
    and the directed edges ``src -> nodes[dst]`` into them (every neighbour, fixed ones included),
    sorted by ``dst``. ``"jacobi"``: one class, all free nodes; ``"gauss-seidel"``: one class per
    colour of :func:`free_colouring` (an independent set, so updating it at once is exact
    Gauss-Seidel in a colour-by-colour order).
    """
    if mode not in SMOOTH_MODES:
        raise ValueError(f'Invalid smoothing mode "{mode}". Must be one of {set(SMOOTH_MODES)}')

    def make():
        n = graph.n_nodes
        if mode == "jacobi":
            label = torch.where(graph.boundary, -1, 0)
        else:
            label = free_colouring(graph)
        i, j = graph.edge_index
        src, dst = torch.cat([i, j]), torch.cat([j, i])  # [2E] both directions
        classes = []
        for c in range(int(label.max().item()) + 1):  # loop over colours (a handful)
            nodes = torch.nonzero(label == c).reshape(-1)
            local = torch.full((n,), -1, dtype=torch.int64, device=graph.device)
            local[nodes] = torch.arange(nodes.numel(), device=graph.device)
            into = local[dst] >= 0
            d, s = local[dst[into]], src[into]
            order = torch.argsort(d * n + s)
            classes.append((nodes, s[order], d[order]))
        return tuple(classes)

    return graph._cached(f"smoothing_classes_{mode}", make)


def smooth(graph: Graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """Local nonlinear smoothing: every free node set to the 4-fold average of its neighbours.

    One iteration (a sweep) replaces each free angle by ``arg(sum_j exp(4 i theta_j)) / 4`` over
    all its neighbours ``j`` (fixed ones included), chosen among the four equivalent angles as the
    one nearest the old value (the step is ``arg(z_i exp(-4 i theta_i)) / 4`` in ``(-pi/4, pi/4]``,
    so the field stays continuous; the energy is unchanged by quarter turns). Where the sum is ~0
    (``|z| <= 64 eps deg``, ``deg`` the node's degree) the average is undefined and the old angle
    is kept.

    * ``mode="gauss-seidel"`` (default): the free nodes are greedily coloured once
      (:func:`free_colouring`, cached on the graph) and one colour class is updated at a time,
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

    ``options`` is not used (accepted for the common interface).
    """
    options = _check(graph, x0, options)
    p = _params("smooth", params)
    if p["mode"] not in SMOOTH_MODES:
        raise ValueError(f'smooth: Invalid mode "{p["mode"]}". Must be one of {set(SMOOTH_MODES)}')
    iters = _positive_int("smooth", "iters", p["iters"])
    tol = max(_non_negative("smooth", "tol", p["tol"]), 10 * torch.finfo(x0.dtype).eps)
    classes = smoothing_classes(graph, p["mode"])
    objective, to_full = field_objective(graph)
    eps = torch.finfo(x0.dtype).eps
    deg = torch.bincount(graph.edge_index.reshape(-1), minlength=graph.n_nodes).to(x0.dtype)  # [N]
    guards = [(64 * eps * deg[nodes]).square() for nodes, _, _ in classes]  # [k] per class, on |z|^2
    out = _Outputs(x0)
    seeds = torch.arange(x0.shape[0], device=x0.device)
    theta = to_full(x0.detach())  # [W, N] the working set
    c, s = torch.cos(4 * theta), torch.sin(4 * theta)  # [W, N]
    nit = 0
    free = graph.free_index
    while seeds.numel():
        nit += 1
        change = torch.zeros(seeds.numel(), dtype=x0.dtype, device=x0.device)
        for (nodes, src, dst), guard in zip(classes, guards):  # loop over colour classes
            w, k = theta.shape[0], nodes.numel()
            zc = torch.zeros(w, k, dtype=theta.dtype, device=theta.device).index_add_(1, dst, c[:, src])  # [W, k]
            zs = torch.zeros(w, k, dtype=theta.dtype, device=theta.device).index_add_(1, dst, s[:, src])
            # z rotated by the old angle: w = z exp(-4i theta_i); its argument / 4 is the step in
            # (-pi/4, pi/4], and Im w = sum_j sin(4 theta_j - 4 theta_i) = -grad_i / 8
            ci, si = c[:, nodes], s[:, nodes]
            re, im = zc * ci + zs * si, zs * ci - zc * si
            step = _atan2(im, re) / 4
            step = torch.where(zc * zc + zs * zs > guard, step, torch.zeros_like(step))
            new = theta[:, nodes] + step
            theta[:, nodes] = new
            c[:, nodes] = torch.cos(4 * new)
            s[:, nodes] = torch.sin(4 * new)
            change = torch.maximum(change, step.abs().amax(dim=1))
        done = change <= tol
        last = nit >= iters
        if last or bool(done.any()):
            fin = torch.ones_like(done) if last else done
            idx = torch.nonzero(fin).reshape(-1)
            x = theta[idx][:, free]
            f, g = _evaluate(objective, x)
            status = torch.where(done[idx], CHANGE, MAX_ITER)
            status = torch.where(torch.isfinite(f) & torch.isfinite(rowamax(g)), status, NON_FINITE)
            k = torch.full_like(idx, nit)
            out.write(seeds[idx], x, f, rowamax(g), k, k + 1, status)
            keep = torch.nonzero(~fin).reshape(-1)
            seeds, theta, c, s = seeds[keep], theta[keep], c[keep], s[keep]
    return out.result()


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


# -- newton ---------------------------------------------------------------------------------------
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

    How the defaults were chosen (``duck.obj``, 8 random starts): with ``cg_iter`` 25, 50, 100 or
    400 the runs end at the same energies (mean 358.90 primal, 360.60 dual) after 68-119 and
    50-85 Newton iterations (0.6-0.9 s for 8 seeds); CG mostly stops on the forcing term or on
    negative curvature well before 50 steps; ``cg_iter=10`` needs more iterations on the dual
    graph (68-116). ``max_iter=200`` is well above the 119 needed there.

    Uses ``options.tolerance_grad`` and ``options.tolerance_change``.
    """
    options = _check(graph, x0, options)
    p = _params("newton", params)
    max_iter = _positive_int("newton", "max_iter", p["max_iter"])
    cg_iter = _positive_int("newton", "cg_iter", p["cg_iter"])
    objective, to_full = field_objective(graph)
    free = graph.free_index
    out = _Outputs(x0)
    dev, dt = x0.device, x0.dtype
    slack = 16 * torch.finfo(dt).eps
    seeds = torch.arange(x0.shape[0], device=dev)
    x = x0.detach().clone()
    f, g = _evaluate(objective, x)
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
            v_full[:, free] = v
            return op(v_full)[:, free]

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
            ft, gt = _evaluate(objective, xt)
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
        gmax = rowamax(g)
        step = rowamax(d) * t
        status = torch.full((w,), RUNNING, dtype=torch.int64, device=dev)
        tests = [
            (no_descent, CHANGE),
            (failed, LS_FAILED),
            (nit >= max_iter, MAX_ITER),
            (gmax <= options.tolerance_grad, GRAD),
            (step <= options.tolerance_change, CHANGE),
            ((f - f_prev).abs() < options.tolerance_change, CHANGE),
        ]
        decided = torch.zeros(w, dtype=torch.bool, device=dev)
        for cond, code in tests:
            hit = ~decided & cond
            status = torch.where(hit, code, status)
            decided = decided | hit
        status = torch.where(torch.isfinite(f) & torch.isfinite(gmax), status, NON_FINITE)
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
        hd = hvp(d)
        dhd = rowdot(d, hd)
        neg = active & (dhd <= 0)
        if j > 0:
            p = torch.where(neg[:, None], z, p)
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
        if not bool(active.any()):  # one host sync per CG step
            break
    return torch.where(active[:, None], z, p)  # rows that used every CG step take the last iterate


# -- scipy-lbfgsb ---------------------------------------------------------------------------------
def scipy_lbfgsb(graph: Graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **params) -> OptimizeResult:
    """SciPy's L-BFGS-B, one seed at a time, on the vectorised NumPy energy (:mod:`fftorch.external`).

    The external reference: ``maxcor = options.history_size``, ``maxiter = options.max_iter`` and
    SciPy's own stopping rule, the one ``scripts/scipy_baseline.py`` uses (``ftol`` on the relative
    energy reduction, ``gtol`` on ``max |grad|``, ``maxls`` line-search steps; ``maxfun`` SciPy's
    15000). Runs in float64 on the CPU whatever ``x0``'s dtype and device; ``x`` comes back in
    ``x0``'s, ``fun``/``grad_norm`` are of SciPy's float64 solution. SciPy's outcome maps to a
    status by :func:`fftorch.external.scipy_status` (``converged_grad``, ``converged_change``,
    ``max_iter``, ``max_eval``, else ``line_search_failed``; ``non_finite``). Seeds are
    independent by construction.

    Params:
        ftol: default 2.2e-9 (SciPy's).
        gtol: default 1e-5 (SciPy's; compare ``options.tolerance_grad`` = 1e-7 of the others).
        maxls: default 20 (SciPy's).

    Uses ``options.history_size`` (>= 1) and ``options.max_iter``.
    """
    from fftorch.solvers.scipy_lbfgsb import scipy_lbfgsb_runs, scipy_status

    options = _check(graph, x0, options)
    p = _params("scipy-lbfgsb", params)
    if options.history_size < 1:
        raise ValueError(f"scipy-lbfgsb: L-BFGS-B needs history_size (maxcor) >= 1, got {options.history_size}")
    stopping = dict(
        ftol=_non_negative("scipy-lbfgsb", "ftol", p["ftol"]),
        gtol=_non_negative("scipy-lbfgsb", "gtol", p["gtol"]),
        maxls=_positive_int("scipy-lbfgsb", "maxls", p["maxls"]),
    )
    x_np = x0.detach().cpu().double().numpy()
    runs = scipy_lbfgsb_runs(graph, x_np, history=options.history_size, max_iter=options.max_iter, **stopping)
    final = [(float(r.fun), r.jac) for r in runs]  # SciPy's fun and jac are those of r.x
    f64 = dict(dtype=torch.float64, device=x0.device)
    i64 = dict(dtype=torch.int64, device=x0.device)
    return OptimizeResult(
        x=torch.from_numpy(np.stack([r.x for r in runs])).to(dtype=x0.dtype, device=x0.device),
        fun=torch.tensor([f for f, _ in final], **f64),
        grad_norm=torch.tensor([np.abs(gr).max(initial=0.0) for _, gr in final], **f64),
        nit=torch.tensor([r.nit for r in runs], **i64),
        nfev=torch.tensor([r.nfev for r in runs], **i64),
        status=torch.tensor([scipy_status(r, f, gr) for r, (f, gr) in zip(runs, final)], **i64),
    )


#: name -> ``fn(graph, x0 [B, n_free], options: LBFGSOptions | None = None, **params) -> OptimizeResult``.
OPTIMIZERS = {
    "lbfgs": lbfgs,
    "gd": gd,
    "adam": adam,
    "smooth": smooth,
    "newton": newton,
    "scipy-lbfgsb": scipy_lbfgsb,
}
