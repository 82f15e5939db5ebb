"""Plumbing shared by the optimisers of :mod:`fftorch.solvers`: parameter checks, input checks,
objective outputs, per-seed output buffers and memory planning. Private: the contract the
optimisers implement is in :mod:`fftorch.solvers.registry`.

Memory: before allocating, a solve estimates its working set (the ``*_bytes`` functions below,
measured on ``duck_fine`` and rounded up) and compares it with :func:`available_memory`. A solver
that runs seeds in chunks takes a chunk that fits (:func:`fit_rows`; results do not depend on the
chunk); one that cannot is refused with :class:`~fftorch.solvers.base.MemoryLimitError`
(:func:`check_memory`). :func:`memory_guard` turns an allocation failure during a solve into the
same error, in one line.
"""

from __future__ import annotations

import math
import os
import re
from contextlib import contextmanager

import numpy as np
import torch

from fftorch.energy import check_graph
from fftorch.graph import Graph
from fftorch.solvers.base import GRAD, RUNNING, LBFGSOptions, MemoryLimitError, OptimizeResult

__all__ = [
    "check_params",
    "positive_int",
    "non_negative",
    "check_inputs",
    "check_options",
    "check_schedule",
    "objective_output",
    "Outputs",
    "evaluate",
    "fixed_result",
    "capped_history",
    "available_memory",
    "check_memory",
    "fit_rows",
    "memory_guard",
]


def check_params(name: str, defaults: dict, params: dict) -> dict:
    """``defaults`` updated with ``params``; a ValueError names the allowed parameters of ``name``."""
    unknown = sorted(set(params) - set(defaults))
    if unknown:
        allowed = ", ".join(defaults) if defaults else "none"
        raise ValueError(f"{name}: unknown parameter(s) {', '.join(map(repr, unknown))}; allowed: {allowed}")
    return {**defaults, **params}


def positive_int(name: str, key: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: {key} must be a positive int, got {value!r}")
    return int(value)


def non_negative(name: str, key: str, value, positive: bool = False) -> float:
    ok = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (positive and value == 0):
        raise ValueError(f"{name}: {key} must be a {'positive' if positive else 'non-negative'} finite number, got {value!r}")
    return float(value)


def check_inputs(graph: Graph, x0: torch.Tensor, options) -> LBFGSOptions:
    """Check the common arguments ``(graph, x0 [B, n_free], options)``; returns the options
    (the defaults when ``None``)."""
    check_graph(graph)
    if not isinstance(x0, torch.Tensor):
        raise TypeError(f"x0 must be a floating point tensor [B, n_free], got {type(x0).__name__}")
    if x0.dim() != 2 or not x0.is_floating_point():
        raise ValueError(f"x0 must be a floating point tensor [B, n_free], got {getattr(x0, 'shape', type(x0))}")
    if x0.shape[0] == 0 or x0.shape[1] != graph.n_free:
        raise ValueError(f"x0 must be [B, n_free] with B >= 1 and n_free={graph.n_free}, got {list(x0.shape)}")
    if x0.device != graph.device:
        raise ValueError(f"x0 is on {x0.device} but the graph is on {graph.device}: use graph.to(x0.device)")
    return check_options(options)


#: How the torch path's lbfgs, gd and newton advance their rows (:func:`fftorch.lbfgs`).
SCHEDULES = ("auto", "compact", "masked")


def check_schedule(schedule, device, name: str = "") -> str:
    """``schedule`` resolved for ``device`` (``"auto"``: ``"compact"`` on the CPU, ``"masked"``
    elsewhere); a ValueError for anything but one of :data:`SCHEDULES`."""
    if not isinstance(schedule, str) or schedule not in SCHEDULES:
        raise ValueError(f'{name + ": " if name else ""}Invalid schedule {schedule!r}. Must be one of {{"auto", "compact", "masked"}}')
    if schedule == "auto":
        return "compact" if torch.device(device).type == "cpu" else "masked"
    return schedule


def check_options(options) -> LBFGSOptions:
    """``options``, or the defaults when ``None``; a TypeError for anything but an LBFGSOptions."""
    if options is None:
        return LBFGSOptions()
    if not isinstance(options, LBFGSOptions):
        raise TypeError(f"options must be a fftorch.LBFGSOptions, got {type(options).__name__}")
    return options


def capped_history(options: LBFGSOptions) -> LBFGSOptions:
    """``options`` with ``history_size`` at most ``max_iter``. Iteration ``k`` stores at most one
    pair, so a run keeps fewer than ``max_iter`` pairs: a longer history only allocates slots that
    are never written, and the cap leaves every run the same (on the torch path up to the last
    bits of the direction's ``m x m`` solves, whose size is the history's; tested)."""
    if options.history_size > options.max_iter:
        from dataclasses import replace

        return replace(options, history_size=options.max_iter)
    return options


def objective_output(out, x: torch.Tensor):
    """``(fun [k], grad [k, n])`` of an objective evaluated at ``x [k, n]``, checked; a TypeError
    or ValueError says what came back instead (a ``[k, 1]`` fun is refused, not broadcast)."""
    k, n = x.shape
    if not isinstance(out, (tuple, list)) or len(out) != 2:
        got = f"a tuple of {len(out)}" if isinstance(out, (tuple, list)) else type(out).__name__
        raise TypeError(f"objective must return (fun [{k}], grad [{k}, {n}]), got {got}")
    f, g = out
    if not isinstance(f, torch.Tensor) or not isinstance(g, torch.Tensor):
        raise TypeError(f"objective must return (fun [{k}], grad [{k}, {n}]) as tensors, got ({type(f).__name__}, {type(g).__name__})")
    if f.shape != (k,) or g.shape != x.shape:
        raise ValueError(f"objective must return fun [{k}] and grad [{k}, {n}] for x [{k}, {n}], got fun {list(f.shape)} and grad {list(g.shape)}")
    if f.device != x.device or g.device != x.device:
        raise ValueError(f"objective returned fun on {f.device} and grad on {g.device} for x on {x.device}")
    return f, g


class Outputs:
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


def evaluate(objective, x: torch.Tensor):
    """``objective(x)`` as (float64 ``fun``, ``grad`` in ``x``'s dtype), detached and checked
    (:func:`objective_output`)."""
    f, g = objective_output(objective(x), x)
    return f.detach().double(), g.detach().to(x.dtype)


def fixed_result(objective, x0: torch.Tensor) -> OptimizeResult:
    """The result of a problem with nothing to optimise (``x0 [B, 0]``: a graph with no free node):
    ``x0``, the objective there (one evaluation), ``grad_norm`` 0, no iteration, ``converged_grad``
    (what :func:`fftorch.lbfgs` reports: the empty gradient is within any tolerance)."""
    b, dev = x0.shape[0], x0.device
    f, _ = evaluate(objective, x0.detach())
    i64 = dict(dtype=torch.int64, device=dev)
    return OptimizeResult(
        x=x0.detach().clone(),
        fun=f,
        grad_norm=torch.zeros(b, dtype=torch.float64, device=dev),
        nit=torch.zeros(b, **i64),
        nfev=torch.ones(b, **i64),
        status=torch.full((b,), GRAD, **i64),
    )


# -- memory ------------------------------------------------------------------------------------------
#: Share of :func:`available_memory` a solve plans to fill; the rest is headroom for what the
#: estimates leave out (allocator slack, Python objects, other threads).
MEMORY_SHARE = 0.9


def _read_int(path: str) -> int | None:
    try:
        with open(path) as fh:
            text = fh.read().strip()
        return int(text)
    except (OSError, ValueError):  # missing, unreadable, or "max"
        return None


def _stat_value(path: str, key: str) -> int:
    try:
        with open(path) as fh:
            for line in fh:
                name, _, value = line.partition(" ")
                if name == key:
                    return int(value)
    except (OSError, ValueError):
        pass
    return 0


def _meminfo_available() -> int | None:
    """``MemAvailable`` of ``/proc/meminfo``, else ``SC_AVPHYS_PAGES * SC_PAGE_SIZE``, in bytes."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def _cgroup_room() -> int | None:
    """Bytes left under this process's cgroup memory limit (limit - usage + reclaimable inactive
    page cache), cgroup v2 or v1; ``None`` without a limit."""
    dirs = []
    try:
        with open("/proc/self/cgroup") as fh:
            for line in fh:
                if line.startswith("0::"):
                    dirs.append("/sys/fs/cgroup" + line[3:].strip().rstrip("/"))
    except OSError:
        pass
    for d in [*dirs, "/sys/fs/cgroup"]:  # v2
        limit = _read_int(f"{d}/memory.max")
        if limit is not None:
            used = _read_int(f"{d}/memory.current") or 0
            return max(0, limit - used + _stat_value(f"{d}/memory.stat", "inactive_file"))
    d = "/sys/fs/cgroup/memory"  # v1 (an unlimited group reports a huge limit)
    limit = _read_int(f"{d}/memory.limit_in_bytes")
    if limit is not None and limit < 2**60:
        used = _read_int(f"{d}/memory.usage_in_bytes") or 0
        return max(0, limit - used + _stat_value(f"{d}/memory.stat", "total_inactive_file"))
    return None


def _address_space_room() -> int | None:
    """Bytes left under this process's address-space limit (``ulimit -v``, ``RLIMIT_AS``): the
    limit minus ``VmSize``; ``None`` without a limit."""
    try:
        import resource

        limit = resource.getrlimit(resource.RLIMIT_AS)[0]
    except (ImportError, OSError, ValueError):
        return None
    if limit == resource.RLIM_INFINITY or limit <= 0:
        return None
    size = 0
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmSize:"):
                    size = int(line.split()[1]) * 1024  # "VmSize:   777388 kB"
    except (OSError, ValueError, IndexError):
        pass
    return max(0, limit - size)


def available_memory(device) -> int | None:
    """Bytes a solve on ``device`` can allocate now, or ``None`` when unknown (no check is made).

    CPU: ``MemAvailable`` (``/proc/meminfo``, or ``os.sysconf``), or the room left under the
    cgroup limit or the address-space limit (``ulimit -v``) where that is lower. CUDA: ``torch.cuda.mem_get_info`` plus what torch's caching
    allocator holds unused.
    """
    device = torch.device(device)
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(free + torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device))
    if device.type != "cpu":
        return None
    values = [v for v in (_meminfo_available(), _cgroup_room(), _address_space_room()) if v is not None]
    return min(values) if values else None


def size_text(nbytes: float) -> str:
    """``nbytes`` for a message: GiB from 1 GiB up, else MiB."""
    if nbytes >= 2**30:
        return f"{nbytes / 2**30:.1f} GiB"
    return f"{nbytes / 2**20:.1f} MiB"


def seeds_text(k: int) -> str:
    return f"{k} seed" if k == 1 else f"{k} seeds"


def check_memory(need: int, what: str, detail: str, device) -> None:
    """Refuse (:class:`MemoryLimitError`) a working set of ``need`` bytes that does not fit in
    ``MEMORY_SHARE`` of :func:`available_memory`; ``detail`` says what it is for."""
    avail = available_memory(device)
    if avail is not None and need > MEMORY_SHARE * avail:
        raise MemoryLimitError(f"{what} needs about {size_text(need)} for {detail}, {size_text(avail)} available")


def fit_rows(rows: int, per_row: int, fixed: int, device, what: str, detail) -> int:
    """The most rows (seeds in flight), at most ``rows``, whose working set ``fixed + k * per_row``
    fits in ``MEMORY_SHARE`` of :func:`available_memory` (``rows`` when that is unknown). Refuses
    (:class:`MemoryLimitError`) when not even one row fits; ``detail(k)`` describes ``k`` rows."""
    avail = available_memory(device)
    if avail is None:
        return rows
    budget = MEMORY_SHARE * avail - fixed
    k = min(rows, int(budget // per_row)) if budget > 0 else 0
    if k < 1:
        raise MemoryLimitError(f"{what} needs about {size_text(fixed + per_row)} for {detail(1)} (one at a time), {size_text(avail)} available")
    return k


_ALLOC_BYTES = re.compile(r"allocate (\d+) bytes")
_ALLOC_SIZE = re.compile(r"[Tt]ried to allocate ([\d.]+ [KMGT]?i?B)")


@contextmanager
def memory_guard(what: str):
    """Turn an allocation failure inside the block (``MemoryError``, ``torch.OutOfMemoryError``,
    torch's CPU allocator's ``RuntimeError``) into one :class:`MemoryLimitError` line."""
    try:
        yield
    except MemoryLimitError:
        raise
    except (MemoryError, RuntimeError) as exc:
        text = str(exc)
        oom = isinstance(exc, (MemoryError, torch.OutOfMemoryError)) or "can't allocate memory" in text
        if not oom:
            raise
        sized = _ALLOC_BYTES.search(text)
        size = size_text(int(sized.group(1))) if sized else (_ALLOC_SIZE.search(text) or [None, None])[1]
        why = f"an allocation of {size} failed" if size else (text.splitlines()[0][:200] if text else type(exc).__name__)
        raise MemoryLimitError(f"{what}: out of memory ({why}); use fewer seeds or a smaller history") from None


def field_eval_bytes(graph: Graph, itemsize: int) -> int:
    """Temporaries of one evaluation of the energy and gradient, per seed (``[E]`` edge terms and
    ``[N]`` full fields)."""
    return (5 * graph.n_edges + 3 * graph.n_nodes) * itemsize


ALIGN_BYTES = 64  # every row of the L-BFGS history buffers starts on this boundary (fftorch.solvers.lbfgs)


def padded(n: int, itemsize: int) -> int:
    """``n`` rounded up to a multiple of ``ALIGN_BYTES / itemsize``: the row length of the L-BFGS
    history (and, with ``itemsize`` 8, the positions of its float64 ``m x m`` algebra)."""
    per = max(ALIGN_BYTES // itemsize, 1)
    return -(-max(n, 1) // per) * per


def lbfgs_row_bytes(n: int, m: int, itemsize: int) -> int:
    """:func:`fftorch.lbfgs`'s working set per seed in flight: the history's ``m + 1`` slots of
    ``S`` and ``Y`` and the new ``y, g`` (``2 m + 4`` padded rows), about 16 ``[n]`` state and
    line-search buffers, the float64 dot products of the pairs and the direction's ``m x m``
    algebra (about 10 matrices, ``m`` padded to a multiple of 8)."""
    return (2 * m + 20) * padded(n, itemsize) * itemsize + (2 * (m + 1) ** 2 + 10 * padded(m, 8) ** 2 + 16) * 8


def torch_lbfgs_row_bytes(n: int, m: int, itemsize: int) -> int:
    """``torch.optim.LBFGS``'s working set per seed of a stack: its history lists (``2 m n``, with
    the allocator's slack ``4 m n`` as measured) and about 40 ``[n]`` buffers."""
    return (4 * m + 40) * n * itemsize


def native_thread_bytes(graph: Graph, m: int, itemsize: int, method: str = "lbfgs") -> int:
    """The native backend's buffers per thread for ``method`` (``lbfgs.c``'s ``work_alloc``):
    ``m + 1`` history slots of ``S`` and ``Y`` (``lbfgs``; ``gd`` and ``adam`` keep history 0's,
    ``newton`` history 1's for its CG vectors), 7 ``[n]`` vectors, the float64 node and edge-term
    arrays, and for ``newton`` the edge curvatures and a product's operand; ``smooth`` (its own
    ``ff_smooth``) is counted as ``adam`` (an overestimate)."""
    n, nodes = graph.n_free, graph.n_nodes
    m = m if method == "lbfgs" else 1 if method == "newton" else 0
    hessian = 8 * (2 * graph.n_edges + nodes + 16) if method == "newton" else 0
    return (2 * (m + 1) + 7) * n * itemsize + (4 * (nodes + 8) + 2 * graph.n_edges + 8 * n) * 8 + hessian


def init_bytes(graph: Graph, b: int) -> int:
    """:func:`fftorch.initial_field`'s allocations for ``b`` seeds (float64 draws and field, the
    result in the graph's dtype)."""
    itemsize = torch.empty(0, dtype=graph.dtype).element_size()
    return b * ((8 + itemsize) * graph.n_nodes + 16 * graph.n_free)


def solve_bytes(graph: Graph, b: int) -> int:
    """:func:`fftorch.solve`'s allocations for ``b`` seeds outside the solver's own working set:
    the start, the free angles, the result's fields, and the temporaries of the energy and the
    topology of the results."""
    itemsize = torch.empty(0, dtype=graph.dtype).element_size()
    n, nodes = graph.n_free, graph.n_nodes
    post = max(field_eval_bytes(graph, itemsize), (4 * int(graph.cycle_src.numel()) + 2 * nodes) * itemsize + 24 * graph.n_cycles)
    return init_bytes(graph, b) + b * ((2 * nodes + 2 * n) * itemsize + post)
