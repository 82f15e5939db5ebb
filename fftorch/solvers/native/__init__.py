"""Native CPU backend: the per-seed L-BFGS of :func:`fftorch.solvers.lbfgs.lbfgs`, Adam, the
smoothing solver and truncated Newton on the frame-field energy, in C.

``lbfgs.c`` (beside this file, plain C, no torch headers) runs the algorithm of
:func:`fftorch.lbfgs` (torch.optim.LBFGS's: two-loop recursion, pair acceptance ``y.s > 1e-10``,
``gamma = s.y / y.y``, first step ``min(1, 1/|g|_1) * lr``, strong Wolfe with torch's cubic
interpolation, bracketing and zoom, or no line search, the same stopping tests in the same order
and the status codes of :data:`fftorch.solvers.base.STATUS`, checked when the library loads) for
the energy of :func:`fftorch.field_objective`, one seed per OpenMP task: a seed's history stays
in its thread's cache, and nothing it computes depends on the other seeds or on the thread count
(a seed gives bitwise the same run alone, in any batch, with any number of threads, and with
any of the library's flag sets).
``docs/lbfgs.md`` (sections 5 and 6) describes the algorithm, the arithmetic and the status codes.

The same library runs three of the other optimisers, seed by seed in the same way (bitwise the
same alone, in any batch, on any thread count), with the parameters, stops and outputs of their
torch versions: :func:`adam_field` (:func:`fftorch.solvers.adam.adam`'s steps on this energy's
gradient), :func:`smooth_field` (:func:`fftorch.solvers.smooth.smooth`'s classes and sweeps, the
neighbour sums in double, libm's ``atan2``) and :func:`newton_field`
(:func:`fftorch.solvers.newton.newton`'s CG and line search, with this energy's exact Hessian).
They differ from the torch path by rounding only: after 40-60 steps Adam's and smoothing's fields
agree to 1e-10, and a full Gauss-Seidel run stops at the same sweep at the same field to 1e-12 (it
contracts near its fixed point); Adam's constant-step hovering amplifies rounding over its 2000
steps to a few 1e-3 rad, its energies within 1e-5; Newton's CG amplifies it fast (within 1e-12
after one iteration, 1e-7 after three), so full runs end like two implementations of a non-convex
descent (at most one seed in eight in another topology; ``tests/test_native.py``).

What differs from the torch path is rounding only: dot products and the per-node gradient sums
are added in another order, and each edge's ``sin``/``cos`` of the angle difference come from
the nodes' ``sin``/``cos`` of ``2 theta`` (a vectorised polynomial within 2 ulp of libm, once
per node) by the difference formulas; energies and gradients agree with
:func:`fftorch.energy_and_grad` to 1e-16..1e-15 relative, and with a 30-digit reference to 1e-14
where float64 angle differences round (huge angles). Runs capped at 20-30 iterations take the
same iterations, evaluations and statuses as :func:`fftorch.lbfgs` with iterates within 1e-10;
over full runs (hundreds of iterations) the differences grow like between any two
implementations of a non-convex descent (counts differ by some iterations, about one seed in a
hundred ends in a neighbouring minimum; ``tests/test_native.py``). float32 fields keep ``x``,
``g``, ``d`` and the history in float32 but sum the energy and the gradient in double: more
accurate than the float32 torch path, so the two part ways where float32 rounding decides a
line-search test.

The shared library (:mod:`fftorch.solvers.native.library`) is built explicitly (:func:`build`,
``fftorch native build``) or on the first actual native solve (:func:`auto_backend`,
:func:`ensure_built`, :func:`lbfgs_field`), never by a description (:func:`available`,
:func:`status`); that module's docstring says where it goes and why it is not built at install
time. ``FFTORCH_NATIVE=0`` turns the backend off.
"""

from __future__ import annotations

import ctypes
import sys
import threading
import weakref
from dataclasses import replace

import numpy as np
import torch

from fftorch.solvers.base import LBFGSOptions, OptimizeResult
from fftorch.solvers.native import library as _library
from fftorch.solvers.native.library import (
    available,
    build,
    build_log,
    disabled,
    ensure_built,
    library_path,
    loaded_library,
    status,
    unavailable_reason,
)

__all__ = [
    "available",
    "unavailable_reason",
    "status",
    "build",
    "ensure_built",
    "auto_backend",
    "build_log",
    "library_path",
    "lbfgs_field",
    "gd_field",
    "adam_field",
    "newton_field",
    "smooth_field",
    "energy_and_grad_free",
    "DTYPES",
]

DTYPES = (torch.float64, torch.float32)
LANES = 8  # rows of the energy's node classes are padded to whole vectors of this many doubles


class _Graph(ctypes.Structure):
    _fields_ = [
        ("n_free", ctypes.c_int32),
        ("n_nodes", ctypes.c_int32),
        ("n_terms", ctypes.c_int32),
        ("n_classes", ctypes.c_int32),
        ("lanes", ctypes.c_int32),
        ("theta_fixed", ctypes.c_void_p),
        ("e_fixed", ctypes.c_double),
        ("class_start", ctypes.c_void_p),
        ("class_owned", ctypes.c_void_p),
        ("class_other", ctypes.c_void_p),
        ("class_nbr", ctypes.c_void_p),
        ("class_oth", ctypes.c_void_p),
        ("nbr", ctypes.c_void_p),
        ("other", ctypes.c_void_p),
        ("rot_c", ctypes.c_void_p),
        ("rot_s", ctypes.c_void_p),
    ]


class _Options(ctypes.Structure):
    _fields_ = [
        ("history", ctypes.c_int32),
        ("max_iter", ctypes.c_int32),
        ("max_eval", ctypes.c_int32),
        ("line_search", ctypes.c_int32),
        ("tolerance_grad", ctypes.c_double),
        ("tolerance_change", ctypes.c_double),
        ("lr", ctypes.c_double),
        ("method", ctypes.c_int32),
        ("cg_iter", ctypes.c_int32),
    ]


#: ``_Options.method``: lbfgs.c's FF_LBFGS, FF_ADAM and FF_NEWTON.
_LBFGS, _ADAM, _NEWTON = 0, 1, 2


# -- graph arrays -------------------------------------------------------------------------------------
class _Prepared:
    """The graph in the C layout for one field dtype (kept alive with its numpy arrays).

    Every edge with a free end is owned by one free end (the free one, or for two free ends the one
    owning fewer edges so far: a balanced orientation); free nodes are grouped into classes of equal
    (owned, not owned) counts, so that both passes of the energy run over fixed-size rows.
    """

    def __init__(self, graph, dtype: torch.dtype):
        free = graph.free_index.cpu().numpy().astype(np.int64)
        fixed_mask = graph.boundary.cpu().numpy()
        n_nodes, nf = graph.n_nodes, free.size
        fixed = np.nonzero(fixed_mask)[0]
        i, j = graph.edge_index.cpu().numpy().astype(np.int64)
        # the torch path computes with the boundary angles in the field's dtype
        theta_fixed = graph.boundary_angle.detach().cpu().to(dtype).double().numpy()[fixed]
        rho = None if graph.transport is None else graph.transport.detach().cpu().double().numpy()
        both = fixed_mask[i] & fixed_mask[j]
        rank = np.empty(n_nodes, dtype=np.int64)
        rank[fixed] = np.arange(fixed.size)
        fixed_delta = theta_fixed[rank[i[both]]] - theta_fixed[rank[j[both]]]
        if rho is not None:
            fixed_delta = fixed_delta - rho[both]
        self.e_fixed = float(4.0 * np.sum(np.sin(2.0 * fixed_delta) ** 2))
        # ownership: a free end owns each listed edge; between two free ends, the one owning less so far
        owner = np.where(fixed_mask[j], i, j)
        load = np.bincount(owner[fixed_mask[i] ^ fixed_mask[j]], minlength=n_nodes).tolist()
        two_free = np.nonzero(~fixed_mask[i] & ~fixed_mask[j])[0]
        chosen = []
        for a, b in zip(i[two_free].tolist(), j[two_free].tolist()):  # not vectorisable (sequential greedy); ~1 us an edge
            if load[a] <= load[b]:
                load[a] += 1
                chosen.append(a)
            else:
                load[b] += 1
                chosen.append(b)
        owner[two_free] = chosen
        listed = ~both
        own, nbr = owner[listed], np.where(owner[listed] == i[listed], j[listed], i[listed])
        # a surface: each listed edge's transport, oriented from its owner (delta = theta_own - theta_nbr - rho)
        turn = None if rho is None else np.where(owner[listed] == i[listed], rho[listed], -rho[listed])
        is_free_nbr = ~fixed_mask[nbr]
        n_owned = np.bincount(own, minlength=n_nodes)[free]
        n_other = np.bincount(nbr[is_free_nbr], minlength=n_nodes)[free]
        # classes by owned count only (few, long rows: the expensive pass); the cheap pass over
        # the other incidences pads each class to its largest count with the zero term
        order = np.lexsort((n_other, n_owned))  # internal free node k = column order[k] of x
        key = n_owned
        iid = np.empty(n_nodes, dtype=np.int64)
        iid[free[order]] = np.arange(nf)
        iid[fixed] = nf + np.arange(fixed.size)
        own, nbr = iid[own], iid[nbr]
        key = key[order]
        other_sorted = n_other[order]
        bounds = np.concatenate([[0], np.nonzero(np.diff(key))[0] + 1, [nf]]) if nf else np.zeros(1, dtype=np.int64)
        cls_of = np.repeat(np.arange(bounds.size - 1), np.diff(bounds))  # class of each internal free node
        lo, length = bounds[:-1], np.diff(bounds)
        padded = (length + LANES - 1) // LANES * LANES  # rows are whole vectors (lbfgs.c)
        c_owned = n_owned[order][lo] if nf else np.zeros(0, dtype=np.int64)
        c_other = np.maximum.reduceat(other_sorted, lo) if nf else np.zeros(0, dtype=np.int64)
        c_nbr = np.concatenate([[0], np.cumsum(c_owned * padded)])
        c_oth = np.concatenate([[0], np.cumsum(c_other * padded)])
        n_terms = int(c_nbr[-1])
        c_nbr, c_oth = c_nbr[:-1], c_oth[:-1]
        # owned edges: row r = rank within the owner's list (sorted by neighbour), position in the class block
        srt = np.lexsort((nbr, own))
        own, nbr = own[srt], nbr[srt]
        if turn is not None:
            turn = turn[srt]
        first = np.searchsorted(own, own, "left")
        row = np.arange(own.size) - first
        c = cls_of[own]
        pos = c_nbr[c] + row * padded[c] + (own - lo[c])
        nbr_arr = np.zeros(n_terms, dtype=np.int32)  # padding lanes read theta[0]
        nbr_arr[pos] = nbr
        self.rot_c = self.rot_s = None
        if turn is not None:  # padding lanes: no turn
            self.rot_c, self.rot_s = np.ones(n_terms), np.zeros(n_terms)
            self.rot_c[pos], self.rot_s[pos] = np.cos(2.0 * turn), np.sin(2.0 * turn)
        # edges seen from the other (free) end: the positions of their terms
        m = nbr < nf
        oth_node, oth_pos = nbr[m], pos[m]
        srt = np.lexsort((oth_pos, oth_node))
        oth_node, oth_pos = oth_node[srt], oth_pos[srt]
        row = np.arange(oth_node.size) - np.searchsorted(oth_node, oth_node, "left")
        c = cls_of[oth_node]
        other_arr = np.full(int(np.sum(c_other * padded)), n_terms, dtype=np.int32)  # padding: the zero term
        other_arr[c_oth[c] + row * padded[c] + (oth_node - lo[c])] = oth_pos
        self.perm = order.astype(np.int32)
        self.theta_fixed = np.ascontiguousarray(theta_fixed)
        self.class_start = bounds.astype(np.int32)
        self.class_owned = np.ascontiguousarray(c_owned, dtype=np.int32)
        self.class_other = np.ascontiguousarray(c_other, dtype=np.int32)
        self.class_nbr = np.ascontiguousarray(c_nbr, dtype=np.int32)
        self.class_oth = np.ascontiguousarray(c_oth, dtype=np.int32)
        self.nbr = nbr_arr
        self.other = other_arr
        self.struct = _Graph(
            nf,
            n_nodes,
            n_terms,
            bounds.size - 1,
            LANES,
            self.theta_fixed.ctypes.data,
            self.e_fixed,
            self.class_start.ctypes.data,
            self.class_owned.ctypes.data,
            self.class_other.ctypes.data,
            self.class_nbr.ctypes.data,
            self.class_oth.ctypes.data,
            self.nbr.ctypes.data,
            self.other.ctypes.data,
            None if self.rot_c is None else self.rot_c.ctypes.data,
            None if self.rot_s is None else self.rot_s.ctypes.data,
        )


class _SmoothGraph(ctypes.Structure):
    _fields_ = [
        ("n_free", ctypes.c_int32),
        ("n_nodes", ctypes.c_int32),
        ("n_classes", ctypes.c_int32),
        ("max_class", ctypes.c_int32),
        ("theta_fixed", ctypes.c_void_p),
        ("class_start", ctypes.c_void_p),
        ("row_start", ctypes.c_void_p),
        ("col", ctypes.c_void_p),
        ("rot_c", ctypes.c_void_p),
        ("rot_s", ctypes.c_void_p),
    ]


class _PreparedSmooth:
    """The smoothing solver's graph in the C layout (lbfgs.c's ``ff_smooth_graph``) for one field
    dtype and mode: the update classes of :meth:`fftorch.Graph.smoothing_classes`, their nodes in
    consecutive internal ids, each node's neighbours in the torch path's summation order."""

    def __init__(self, graph, dtype: torch.dtype, mode: str):
        classes = [tuple(t.cpu().numpy().astype(np.int64) for t in c) for c in graph.smoothing_classes(mode)]
        fixed = np.nonzero(graph.boundary.cpu().numpy())[0]
        order = np.concatenate([c[0] for c in classes] + [fixed]).astype(np.int64)
        iid = np.empty(graph.n_nodes, dtype=np.int64)
        iid[order] = np.arange(order.size)
        nf = graph.n_free
        sizes = [c[0].size for c in classes]
        cols, counts, rot = [], [], []
        rho_all = None if graph.transport is None else graph.transport.detach().cpu().double()
        for nodes, src, dst in classes:  # loop over classes (a handful)
            cols.append(iid[src])
            counts.append(np.bincount(dst, minlength=nodes.size))
            if rho_all is not None:
                i = torch.from_numpy(nodes[dst])
                rho = rho_all[graph.edge_ids(i.to(graph.device), torch.from_numpy(src).to(graph.device)).cpu()].numpy()
                rot.append(np.where(nodes[dst] < src, rho, -rho))
        col_of = np.empty(graph.n_nodes, dtype=np.int64)
        col_of[graph.free_index.cpu().numpy()] = np.arange(nf)
        self.perm = col_of[order[:nf]].astype(np.int32)
        self.theta_fixed = graph.boundary_angle.detach().cpu().to(dtype).double().numpy()[fixed].copy()
        self.class_start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int32)
        self.row_start = np.concatenate([[0], np.cumsum(np.concatenate(counts) if counts else [])]).astype(np.int32)
        self.col = np.ascontiguousarray(np.concatenate(cols) if cols else np.zeros(0), dtype=np.int32)
        self.rot_c = self.rot_s = None
        if rot:
            r = np.concatenate(rot)
            self.rot_c, self.rot_s = np.cos(4.0 * r), np.sin(4.0 * r)
        self.struct = _SmoothGraph(
            nf,
            graph.n_nodes,
            len(classes),
            max(sizes, default=0),
            self.theta_fixed.ctypes.data,
            self.class_start.ctypes.data,
            self.row_start.ctypes.data,
            self.col.ctypes.data,
            None if self.rot_c is None else self.rot_c.ctypes.data,
            None if self.rot_s is None else self.rot_s.ctypes.data,
        )


# graph -> {(dtype, smoothing mode or None): _Prepared or _PreparedSmooth}: the C layouts of each
# graph, built once per field dtype. Weak keys
# (a Graph hashes by identity), so an entry goes with its graph; a copy from graph.to() is a new key.
_PREPARED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _prepared(graph, dtype: torch.dtype, mode: str | None = None):
    """The C layout of ``graph`` for ``dtype``: L-BFGS's (:class:`_Prepared`), or with a smoothing
    ``mode`` the smoothing solver's (:class:`_PreparedSmooth`); built once each."""
    per_graph = _PREPARED.setdefault(graph, {})
    key = (dtype, mode)
    if key not in per_graph:
        per_graph[key] = _Prepared(graph, dtype) if mode is None else _PreparedSmooth(graph, dtype, mode)
    return per_graph[key]


def _check(graph, x: torch.Tensor) -> None:
    if graph.device.type != "cpu":
        raise ValueError(f"the native backend runs on the CPU; the graph is on {graph.device}")
    if not isinstance(x, torch.Tensor) or x.dim() != 2 or x.dtype not in DTYPES:
        raise ValueError(f"x must be a float64 or float32 tensor [B, n_free], got {getattr(x, 'dtype', type(x))} {list(getattr(x, 'shape', []))}")
    if x.device.type != "cpu":
        raise ValueError(f"the native backend runs on the CPU; x is on {x.device}")
    if x.shape[1] != graph.n_free:
        raise ValueError(f"x must be [B, n_free] with n_free={graph.n_free}, got {list(x.shape)}")
    if x.shape[0] == 0:
        raise ValueError("x must hold at least one seed")


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


# -- choosing the backend ---------------------------------------------------------------------------
def auto_backend(graph, dtype: torch.dtype) -> str:
    """The backend ``solve(..., "lbfgs", backend="auto")`` runs: ``"native"`` or ``"torch"``.

    ``"native"`` where it applies (a CPU graph, a float64/float32 field) and its library is present
    or builds now (the first native solve of a machine compiles it, a few seconds, once; see
    :mod:`fftorch.solvers.native.library`); else ``"torch"``. Where it applies but cannot run (no
    compiler, a build error), the first such call of the process says so on stderr, once; a CUDA
    graph, a float16 field or ``FFTORCH_NATIVE=0`` take the torch path silently (nothing to fix).
    """
    if graph.device.type != "cpu" or dtype not in DTYPES:
        return "torch"
    try:
        ensure_built()
    except RuntimeError as exc:
        if not disabled():
            _note_fallback(str(exc))
        return "torch"
    return "native"


def _note_fallback(reason: str) -> None:
    """Say once per process, in one line on stderr, that ``backend="auto"`` takes the torch path,
    why, and what fixes it: a compiler first where none was found, else a build."""
    with _library._lock:  # the library module's flag: said once whoever says it
        if _library._state.get("warned"):
            return
        _library._state["warned"] = True
    reason = reason.splitlines()[0] if reason else "unknown"
    fix = "install a C compiler (gcc) and run `fftorch native build`" if "no C compiler" in reason else "run `fftorch native build`"
    print(f"fftorch: native backend unavailable ({reason}); using the torch path — {fix}", file=sys.stderr, flush=True)


# -- public functions -------------------------------------------------------------------------------
def lbfgs_field(
    graph,
    x0: torch.Tensor,
    options: LBFGSOptions | None = None,
    *,
    threads: int | None = None,
    progress: bool = False,
    chunk_size: int | None | str = "auto",
    desc: str = "lbfgs",
) -> OptimizeResult:
    """Per-seed L-BFGS of the energy of ``fftorch.field_objective(graph)`` from ``x0``, in C.

    Args:
        graph: a CPU graph.
        x0: float64 or float32 ``[B, n_free]`` starting free angles (columns in ``graph.free_index``
            order), on the CPU; the field is computed in this dtype, the boundary angles cast to it.
        options: :class:`~fftorch.solvers.base.LBFGSOptions` (both line searches); None for the
            defaults.
        threads: OpenMP threads over seeds (default ``torch.get_num_threads()``); results do not
            depend on it.
        progress: a tqdm bar over finished seeds.
        chunk_size: checked as :func:`fftorch.lbfgs` checks it (a positive int, None or
            ``"auto"``), then unused: each thread holds one seed's state, whatever the batch.

    Returns:
        :class:`~fftorch.solvers.base.OptimizeResult` like :func:`fftorch.lbfgs`'s (``x`` in ``x0``'s
        dtype; ``fun``/``grad_norm`` float64; ``nit``, ``nfev``, ``status`` int64).

    Raises:
        ValueError: bad inputs, or a graph or ``x0`` not on the CPU.
        RuntimeError: the backend is off or its library cannot be built (:func:`ensure_built`
            builds it on the first call).
    """
    _check_chunk_size(chunk_size)
    options = LBFGSOptions() if options is None else options
    opts = _Options(
        options.history_size,
        min(options.max_iter, 2**31 - 1),
        min(options.eval_limit, 2**31 - 1),
        1 if options.line_search == "strong_wolfe" else 0,
        float(options.tolerance_grad),
        float(options.tolerance_change),
        float(options.lr),
        _LBFGS,
        0,
    )
    return _run(graph, x0, opts, threads, progress, desc)


def _check_chunk_size(chunk_size) -> None:
    if chunk_size != "auto" and chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f'chunk_size must be a positive int, None or "auto", got {chunk_size!r}')


def _threads(threads) -> int:
    """OpenMP threads over seeds: ``threads``, by default ``torch.get_num_threads()``."""
    if threads is None:
        threads = torch.get_num_threads()
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
        raise ValueError(f"threads must be a positive int, got {threads!r}")
    return threads


def _run(graph, x0: torch.Tensor, opts: _Options, threads: int | None, progress: bool, desc: str) -> OptimizeResult:
    """One call of lbfgs.c's ``ff_solve`` (the method of ``opts``) over the seeds of ``x0``."""
    _check(graph, x0)
    ensure_built()
    lib = loaded_library()
    prep = _prepared(graph, x0.dtype)
    b = x0.shape[0]
    out_x, out_f, out_gnorm = torch.empty(x0.shape, dtype=x0.dtype), torch.empty(b, dtype=torch.float64), torch.empty(b, dtype=torch.float64)
    out_nit, out_nfev, out_status = (torch.empty(b, dtype=torch.int64) for _ in range(3))
    fn = lib.ff_solve_f64 if x0.dtype == torch.float64 else lib.ff_solve_f32
    what = {_ADAM: "Adam", _NEWTON: "Newton"}.get(opts.method, "L-BFGS")
    _call(fn, (ctypes.byref(prep.struct), ctypes.byref(opts)), x0, prep.perm, (out_x, out_f, out_gnorm, out_nit, out_nfev, out_status), threads, progress, desc, what)
    return OptimizeResult(x=out_x, fun=out_f, grad_norm=out_gnorm, nit=out_nit, nfev=out_nfev, status=out_status)


def _call(fn, lead: tuple, x0: torch.Tensor, perm: np.ndarray, outs: tuple, threads, progress: bool, desc: str, what: str) -> None:
    """A C entry point of lbfgs.c over the seeds of ``x0``: ``fn(*lead, B, x0, perm, *outs,
    threads, progress counter, cancel flag)``, interruptible (:func:`_call_interruptible`); its
    return code raised as an exception."""
    x0c = x0.detach().contiguous()
    counter = (ctypes.c_int64 * 1)(0)
    cancel = (ctypes.c_int32 * 1)(0)
    args = (*lead, x0.shape[0], _ptr(x0c), perm.ctypes.data, *(_ptr(t) for t in outs), _threads(threads), ctypes.addressof(counter), ctypes.addressof(cancel))
    rc = _call_interruptible(fn, args, counter, cancel, x0.shape[0], desc if progress else None)
    if rc == 1:
        raise MemoryError(f"native {what}: out of memory for the per-thread buffers")
    if rc != 0:
        raise RuntimeError(f"native {what} failed with code {rc}")


def gd_field(graph, x0: torch.Tensor, options: LBFGSOptions | None = None, **kwargs) -> OptimizeResult:
    """Gradient descent with L-BFGS's line search, in C: :func:`lbfgs_field` with history 0, which
    is what :func:`fftorch.solvers.lbfgs.gd` runs on the torch path (the same algorithm; the two
    differ by rounding). ``kwargs`` as :func:`lbfgs_field`'s."""
    options = LBFGSOptions() if options is None else options
    kwargs.setdefault("desc", "gd")
    return lbfgs_field(graph, x0, replace(options, history_size=0), **kwargs)


def adam_field(
    graph,
    x0: torch.Tensor,
    options: LBFGSOptions | None = None,
    *,
    threads: int | None = None,
    progress: bool = False,
    chunk_size: int | None | str = "auto",
    desc: str = "adam",
    **params,
) -> OptimizeResult:
    """Adam from ``x0``, in C: the algorithm of :func:`fftorch.solvers.adam.adam` (the same
    parameters ``lr`` and ``iters``, the same stops and outputs) on the energy of
    :func:`lbfgs_field`; the two differ by rounding (the gradient's, and the step's in the last
    bits). One seed per OpenMP task,
    so a seed gives bitwise the same run alone, in any batch, on any thread count. ``options``:
    ``tolerance_grad`` only; the other keywords as :func:`lbfgs_field`'s."""
    from fftorch.solvers._common import check_inputs
    from fftorch.solvers.adam import adam_params

    options = check_inputs(graph, x0, options)
    _check_chunk_size(chunk_size)
    lr, iters = adam_params(params)
    opts = _Options(0, min(iters, 2**31 - 1), 0, 0, float(options.tolerance_grad), 0.0, float(lr), _ADAM, 0)
    return _run(graph, x0, opts, threads, progress, desc)


def newton_field(
    graph,
    x0: torch.Tensor,
    options: LBFGSOptions | None = None,
    *,
    threads: int | None = None,
    progress: bool = False,
    chunk_size: int | None | str = "auto",
    desc: str = "newton",
    **params,
) -> OptimizeResult:
    """Truncated Newton from ``x0``, in C: the algorithm of :func:`fftorch.solvers.newton.newton`
    (the same parameters ``max_iter`` and ``cg_iter``, the same CG, line search, stops and outputs;
    ``schedule`` is checked, then unused) with the exact Hessian of this energy (``32 cos 4d`` per
    edge, from the nodes' sin and cos of ``2 theta``); the two differ by rounding. One seed per
    OpenMP task, so a seed gives bitwise the same run alone, in any batch, on any thread count.
    ``options``: ``tolerance_grad`` and ``tolerance_change``; the other keywords as
    :func:`lbfgs_field`'s."""
    from fftorch.solvers._common import check_inputs
    from fftorch.solvers.newton import newton_params

    options = check_inputs(graph, x0, options)
    _check_chunk_size(chunk_size)
    max_iter, cg_iter, _ = newton_params(params, "cpu")
    opts = _Options(0, min(max_iter, 2**31 - 1), 0, 0, float(options.tolerance_grad), float(options.tolerance_change), 0.0, _NEWTON, min(cg_iter, 2**31 - 1))
    return _run(graph, x0, opts, threads, progress, desc)


def smooth_field(
    graph,
    x0: torch.Tensor,
    options: LBFGSOptions | None = None,
    *,
    threads: int | None = None,
    progress: bool = False,
    chunk_size: int | None | str = "auto",
    desc: str = "smooth",
    **params,
) -> OptimizeResult:
    """Local nonlinear smoothing from ``x0``, in C: the algorithm of
    :func:`fftorch.solvers.smooth.smooth` (the same parameters ``mode``, ``iters`` and ``tol``, the
    same classes, stops and outputs); the two differ by rounding (sin and cos of ``4 theta``,
    ``atan2``, the neighbour sums in double). ``fun`` and ``grad_norm`` are those of
    :func:`energy_and_grad_free` at the result. One seed per OpenMP task, so a seed gives bitwise
    the same run alone, in any batch, on any thread count. ``options`` is not used; the other
    keywords as :func:`lbfgs_field`'s."""
    from fftorch._rows import rowamax
    from fftorch.solvers._common import check_inputs
    from fftorch.solvers.base import NON_FINITE
    from fftorch.solvers.smooth import smooth_params

    check_inputs(graph, x0, options)
    _check_chunk_size(chunk_size)
    mode, iters, tol = smooth_params(params, x0.dtype)
    _check(graph, x0)
    ensure_built()
    lib = loaded_library()
    prep = _prepared(graph, x0.dtype, mode)
    b = x0.shape[0]
    out_x, out_nit, out_status = torch.empty(x0.shape, dtype=x0.dtype), torch.empty(b, dtype=torch.int64), torch.empty(b, dtype=torch.int64)
    fn = lib.ff_smooth_f64 if x0.dtype == torch.float64 else lib.ff_smooth_f32
    _call(fn, (ctypes.byref(prep.struct), min(iters, 2**31 - 1), float(tol)), x0, prep.perm, (out_x, out_nit, out_status), threads, progress, desc, "smoothing")
    f, g = energy_and_grad_free(graph, out_x)
    gmax = rowamax(g)
    status = torch.where(torch.isfinite(f) & torch.isfinite(gmax), out_status, NON_FINITE)
    return OptimizeResult(x=out_x, fun=f, grad_norm=gmax, nit=out_nit, nfev=out_nit + 1, status=status)


def _call_interruptible(fn, args, counter, cancel, total: int, desc: str | None) -> int:
    """Run the C call in a worker thread (ctypes drops the GIL): the main thread keeps a progress
    bar and turns Ctrl-C into a cancel flag that the C loop checks every iteration."""
    out = {}

    def work():
        out["rc"] = fn(*args)

    th = threading.Thread(target=work, name="fftorch-native", daemon=True)
    bar = None
    if desc is not None:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc=desc, unit="seed", dynamic_ncols=True, leave=False)
    try:
        th.start()
        shown = 0
        while th.is_alive():
            th.join(0.2 if bar is not None else 0.5)
            if bar is not None and counter[0] != shown:
                bar.update(counter[0] - shown)
                shown = counter[0]
    except BaseException:
        cancel[0] = 1
        th.join()
        raise
    finally:
        if bar is not None:
            bar.close()
    return out["rc"]


def energy_and_grad_free(graph, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The native energy ``[B]`` (float64) and gradient ``[B, n_free]`` (``x``'s dtype) of free angles
    ``x`` with the boundary at ``graph.boundary_angle``: what :func:`lbfgs_field` minimises (the
    same function as ``fftorch.field_objective(graph)[0]``, up to rounding)."""
    _check(graph, x)
    ensure_built()
    lib = loaded_library()
    prep = _prepared(graph, x.dtype)
    xc = x.detach().contiguous()
    f = torch.empty(x.shape[0], dtype=torch.float64)
    g = torch.empty_like(xc)
    fn = lib.ff_energy_f64 if x.dtype == torch.float64 else lib.ff_energy_f32
    rc = fn(ctypes.byref(prep.struct), x.shape[0], _ptr(xc), prep.perm.ctypes.data, _ptr(f), _ptr(g))
    if rc != 0:
        raise MemoryError("native energy: out of memory")
    return f, g
