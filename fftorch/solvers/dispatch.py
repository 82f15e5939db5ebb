"""One call from a graph to solved fields: :func:`solve` runs any method of the registry
(:data:`fftorch.solvers.registry.SOLVERS`) from an initialisation, the one dispatcher of the package."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import torch

from fftorch._heap import kept_heap
from fftorch.energy import check_graph, energy
from fftorch.graph import Graph
from fftorch.init import INITS, _seeds_list, initial_field
from fftorch.solvers import native as _native
from fftorch.solvers._common import (
    capped_history,
    check_memory,
    check_options,
    check_schedule,
    fit_rows,
    memory_guard,
    native_thread_bytes,
    seeds_text,
    solve_bytes,
)
from fftorch.solvers.base import LBFGSOptions
from fftorch.solvers.objective import field_objective
from fftorch.solvers.registry import RUNTIME, SOLVERS, get_solver
from fftorch.topology import Singularities, hole_turning, singularities, twist

__all__ = ["METHODS", "BACKENDS", "SolveResult", "solve", "lbfgs_from"]

#: Every method :func:`solve` runs: the names of :data:`fftorch.solvers.registry.SOLVERS`.
#: ``lbfgs``: batched L-BFGS with per-seed state (:func:`fftorch.lbfgs`); ``torch-lbfgs``: ONE
#: torch.optim.LBFGS over the stacked ``[B, n]`` seeds (coupled; per-seed with ``B = 1``);
#: ``torch-lbfgs-seedwise``: torch.optim.LBFGS run seed by seed (the slow reference); the others
#: are described in :mod:`fftorch.solvers.registry`.
METHODS = tuple(SOLVERS)

#: Backends of the methods with a native implementation (``lbfgs``, ``gd``, ``adam``, ``smooth``, ``newton``):
#: ``torch`` is the torch path (any device); ``native`` the C implementation of the same algorithm on the
#: frame-field energy (:mod:`fftorch.solvers.native`, CPU, float64/float32, OpenMP over seeds);
#: ``auto`` takes ``native`` where it applies and is built, else ``torch``.
BACKENDS = ("auto", "torch", "native")


@dataclass(frozen=True)
class SolveResult:
    """Solved fields for a batch of seeds on one graph.

    Attributes:
        method: the method's name (:data:`METHODS`).
        init: the initialisation (``None`` for a method that takes none: ``dedicated``).
        theta: ``[B, N]`` angles (radians, node order of the graph).
        seeds: long ``[B]``.
        energy: ``[B]``.
        iterations, evaluations: long ``[B]`` (0 and 0 for ``dedicated``).
        status: list of ``B`` status names (:data:`fftorch.solvers.base.STATUS`; ``"solved"`` for
            dedicated).
        converged: bool ``[B]``.
        singularities: the :class:`~fftorch.topology.Singularities` of the final fields.
        twist: long ``[B, H]`` per-hole twists (:func:`~fftorch.topology.twist`).
        hole_turning: long ``[B, H]`` per-hole turning around each hole, in quarter turns
            (:func:`~fftorch.topology.hole_turning`); None on a surface, where it is not defined.
        backend: the backend that ran, ``"native"`` or ``"torch"``, for a method with a backend
            choice (``lbfgs``, ``gd``, ``adam``, ``smooth``, ``newton``); ``None`` for the others.
    """

    method: str
    init: str | None
    theta: torch.Tensor
    seeds: torch.Tensor
    energy: torch.Tensor
    iterations: torch.Tensor
    evaluations: torch.Tensor
    status: list
    converged: torch.Tensor
    singularities: Singularities
    twist: torch.Tensor
    backend: str | None = None
    hole_turning: torch.Tensor | None = None


def solve(
    graph: Graph,
    method: str = "lbfgs",
    init: str | None = "random",
    seeds: int | Iterable[int] = 0,
    options: LBFGSOptions | None = None,
    *,
    backend: str = "auto",
    chunk_size: int | None | str = "auto",
    progress: bool = False,
    schedule: str = "auto",
    threads: int | None = None,
    **params,
) -> SolveResult:
    """Solve the frame-field problem on ``graph`` for the given seeds, with any method.

    Args:
        graph: the graph (its dtype and device are used throughout).
        method: one of :data:`METHODS` (the names of :data:`~fftorch.solvers.registry.SOLVERS`;
            an unknown name raises a ValueError listing them). ``"dedicated"`` ignores ``init``
            and the seeds' values (one identical row per seed).
        init: one of :data:`fftorch.init.INITS`, the start of the seeded methods (``None`` is
            accepted for ``dedicated``).
        seeds: an int or an iterable of non-negative ints.
        options: :class:`~fftorch.solvers.base.LBFGSOptions` (default settings when None); each
            method reads the fields the registry's table names.
        backend: one of :data:`BACKENDS`, for a method with a native implementation (``lbfgs``,
            ``gd``, ``adam``, ``smooth``, ``newton``):
            ``"auto"`` runs the native C backend when the graph is on the CPU, the dtype is
            float64/float32 and the library is present or can be built now
            (:func:`fftorch.solvers.native.auto_backend`), else the torch path, saying so once
            on stderr; ``"native"`` insists (a ValueError says why it cannot run);
            ``"torch"`` is the torch path. Both run the same algorithm; they differ by rounding
            only. :attr:`SolveResult.backend` says which ran.
        chunk_size: seeds in flight at once for ``lbfgs``/``gd`` on the torch path (see
            :func:`fftorch.lbfgs`; results do not depend on it); other methods ignore it.
        progress: a tqdm progress bar, for ``lbfgs``/``gd``; other methods ignore it.
        schedule: ``"auto"``, ``"compact"`` or ``"masked"``: how ``lbfgs``, ``gd`` and ``newton``
            advance their rows on the torch path (:func:`fftorch.lbfgs`; ``"auto"``: compact on
            the CPU, masked, with no host sync inside a step, elsewhere). Results do not depend on
            it (bitwise on the CPU); the native backend and the other methods ignore it.
        threads: CPU threads of the native backend (default ``torch.get_num_threads()``); results
            do not depend on it.
        params: the method's own parameters (``SOLVERS[method].defaults``, e.g. ``lr``/``iters``
            for ``adam``); an unknown one raises a ValueError naming the allowed ones.

    An argument of the wrong type raises a TypeError naming it (``graph must be a fftorch.Graph,
    got Mesh``). Memory is planned before anything is allocated: a request whose fields or
    working set would not fit in the memory available
    (:func:`fftorch.solvers._common.available_memory`) is refused with
    :class:`~fftorch.solvers.base.MemoryLimitError` (a MemoryError and a ValueError; one line
    saying how much it needs for what, and how much is available); ``lbfgs``/``gd`` take fewer
    seeds in flight, and the native backend fewer threads, where that makes it fit (the results do
    not change); an allocation failure during the solve raises the same error. A history longer
    than ``max_iter`` runs as ``max_iter`` (no run stores more pairs; the same result).
    """
    check_graph(graph)
    for name, value in (("method", method), ("backend", backend)):
        if not isinstance(value, str):
            raise TypeError(f"{name} must be a string, got {type(value).__name__}")
    if init is not None and not isinstance(init, str):
        raise TypeError(f"init must be a string or None, got {type(init).__name__}")
    options = check_options(options)
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int)):
        raise TypeError(f"threads must be a positive int or None, got {type(threads).__name__}")
    if threads is not None and threads < 1:
        raise ValueError(f"threads must be a positive int or None, got {threads}")
    solver = get_solver(method)
    if backend not in BACKENDS:
        raise ValueError(f'Invalid backend "{backend}". Must be one of {set(BACKENDS)}')
    if backend == "native" and solver.native is None:
        natives = " or ".join(f'"{name}"' for name, s in SOLVERS.items() if s.native is not None)
        raise ValueError(f'backend "native" runs method {natives} only, got method "{method}"')
    if not (init is None and not solver.seeded) and init not in INITS:
        raise ValueError(f'Invalid init "{init}". Must be one of {set(INITS)}')
    check_schedule(schedule, graph.device)  # here too: the native backend and other methods ignore it
    runtime = {k: v for k, v in dict(chunk_size=chunk_size, progress=progress, schedule=schedule).items() if k in solver.defaults}
    unknown = sorted(set(params) - set(solver.defaults))  # RUNTIME keys are solve()'s own keywords
    if unknown:
        allowed = ", ".join(k for k in solver.defaults if k not in RUNTIME) or "none"
        raise ValueError(f"{method}: unknown parameter(s) {', '.join(map(repr, unknown))}; allowed: {allowed}")
    seed_list = _seeds_list(seeds)
    b = len(seed_list)
    device = graph.device
    check_memory(solve_bytes(graph, b), method, f"{seeds_text(b)} x {graph.n_nodes} nodes", device)
    with memory_guard(method), kept_heap(device):
        return _solve(graph, method, solver, init, seed_list, options, backend, threads, params, runtime, progress)


def _solve(graph, method, solver, init, seed_list, options, backend, threads, params, runtime, progress) -> SolveResult:
    """:func:`solve` after its argument checks."""
    b = len(seed_list)
    device = graph.device
    used = None
    if not solver.seeded:
        theta = solver.fn(graph, **params).theta.unsqueeze(0).repeat(b, 1)
        zeros = torch.zeros(b, dtype=torch.int64, device=device)
        iterations, evaluations, status = zeros, zeros.clone(), ["solved"] * b
        converged = torch.ones(b, dtype=torch.bool, device=device)
        init = None
    else:
        theta0 = initial_field(graph, init, seed_list)
        _, to_full = field_objective(graph)
        x0 = theta0[:, graph.free_index]
        if solver.native is not None:
            used = "native" if _use_native(backend, graph, x0.dtype) else "torch"
        if used == "native":
            native_options, threads = _native_plan(graph, x0, options, threads, method)
            res = solver.native(graph, x0, native_options, threads=threads, chunk_size=runtime.get("chunk_size", "auto"), progress=progress, **params)
        else:
            res = solver.fn(graph, x0, options, **params, **runtime)
        theta = to_full(res.x)
        iterations, evaluations, status, converged = res.nit, res.nfev, res.status_names(), res.converged
    non_finite = ~torch.isfinite(theta).all(dim=1)
    if bool(non_finite.any()):  # a solver's failure (finite starts, bounded energy): refused, not counted
        bad = torch.tensor(seed_list)[non_finite.cpu()].tolist()
        raise ValueError(f"{method}: the solved fields of {seeds_text(len(bad))} ({', '.join(map(str, bad[:5]))}{', ...' if len(bad) > 5 else ''}) hold NaN or inf angles; their topology is undefined")
    return SolveResult(
        method=method,
        init=init,
        theta=theta,
        seeds=torch.tensor(seed_list, dtype=torch.int64),
        energy=energy(theta, graph).detach(),
        iterations=iterations,
        evaluations=evaluations,
        status=status,
        converged=converged,
        singularities=singularities(theta, graph),
        twist=twist(theta, graph),
        backend=used,
        hole_turning=None if graph.is_surface else hole_turning(theta, graph),
    )


def _native_plan(graph: Graph, x0: torch.Tensor, options: LBFGSOptions, threads: int | None, method: str = "lbfgs"):
    """The options and thread count the native backend runs with: the history capped at
    ``max_iter`` (the same result), and at most as many threads (each holds one seed's buffers,
    :func:`~fftorch.solvers._common.native_thread_bytes`, which knows each method's) as fit in the
    memory available (results do not depend on the thread count); refused when not even one fits."""
    options = capped_history(options)
    b, n = x0.shape
    m = options.history_size
    wanted = min(threads if threads is not None else torch.get_num_threads(), b)
    per_thread = native_thread_bytes(graph, m, x0.element_size(), method)
    # x0's contiguous copy, x, fun, grad_norm, nit, nfev, status (and smoothing's final gradient)
    outputs = b * ((3 if method == "smooth" else 2) * n * x0.element_size() + 4 * 8)
    what = (lambda k: f"history {m} x {seeds_text(k)} x {n} nodes") if method == "lbfgs" else (lambda k: f"{seeds_text(k)} x {n} nodes")
    threads = fit_rows(wanted, per_thread, outputs, x0.device, f"{method} (native)", what)
    return options, threads


def _use_native(backend: str, graph: Graph, dtype: torch.dtype) -> bool:
    """Whether a method with a native implementation runs it; ``backend="native"`` raises when it
    cannot. ``"auto"`` is :func:`fftorch.solvers.native.auto_backend` (which builds the library on
    the first native solve, and says once on stderr when it falls back to the torch path)."""
    if backend == "torch":
        return False
    if backend == "auto":
        return _native.auto_backend(graph, dtype) == "native"
    if graph.device.type != "cpu":
        raise ValueError(f'backend "native" runs on the CPU; the graph is on {graph.device} (use backend "torch" or "auto")')
    if dtype not in _native.DTYPES:
        raise ValueError(f'backend "native" supports float64 and float32 fields, got {dtype}')
    try:
        _native.ensure_built()
    except RuntimeError as exc:
        raise ValueError(f'backend "native" is not available: {exc}') from None
    return True


def lbfgs_from(graph: Graph, theta0: torch.Tensor, options: LBFGSOptions | None = None, *, backend: str = "auto"):
    """L-BFGS from given full fields ``theta0 [B, N]`` (their boundary values are replaced by
    the graph's): ``(theta [B, N], OptimizeResult)``. For starts that no init of
    :func:`solve` makes (a planted singularity pair, a mapped field); ``backend`` as in
    :func:`solve`."""
    check_graph(graph)
    if backend not in BACKENDS:
        raise ValueError(f'Invalid backend "{backend}". Must be one of {set(BACKENDS)}')
    solver = SOLVERS["lbfgs"]
    x0 = theta0[:, graph.free_index]
    options = options or LBFGSOptions()
    if _use_native(backend, graph, x0.dtype):
        res = solver.native(graph, x0, options)
    else:
        res = solver.fn(graph, x0, options)
    _, to_full = field_objective(graph)
    return to_full(res.x), res
