"""Native CPU backend: the per-seed L-BFGS of :mod:`fftorch.batch_lbfgs` on the frame-field energy, in C.

``lbfgs.c`` (beside this file, plain C, no torch headers) runs the algorithm of
:func:`fftorch.lbfgs` (torch.optim.LBFGS's: two-loop recursion, pair acceptance ``y.s > 1e-10``,
``gamma = s.y / y.y``, first step ``min(1, 1/|g|_1) * lr``, strong Wolfe with torch's cubic
interpolation, bracketing and zoom, or no line search, the same stopping tests in the same order
and the status codes of :data:`fftorch.optim.STATUS`) for the energy of
:func:`fftorch.field_objective`, one seed per OpenMP task: a seed's history stays in its
thread's cache, and nothing it computes depends on the other seeds or on the thread count (a
seed gives bitwise the same run alone, in any batch, with any number of threads).

What differs from the torch path is rounding only: dot products and the per-node gradient sums
are added in another order, and each edge's ``sin``/``cos`` of the angle difference come from
the nodes' ``sin``/``cos`` of ``2 theta`` (a vectorised polynomial within 2 ulp of libm, once
per node) by the difference formulas; energies and gradients agree with
:func:`fftorch.energy_and_grad` to 1e-16..1e-15 relative, and with a 30-digit reference to 1e-14
where float64 angle differences round (huge angles). On the 1k-5k-node meshes of
``../shared/meshes``, runs capped at 20-30 iterations take the same iterations, evaluations and
statuses as :func:`fftorch.lbfgs` with iterates within 1e-10; over full runs (hundreds of
iterations) the differences grow like between any two implementations of a non-convex descent
(counts differ by some iterations, about one seed in a hundred ends in a neighbouring minimum;
``tests/test_native.py``, ``scripts/bench_lbfgs.py --section agreement``). float32 fields keep ``x``, ``g``, ``d`` and the history in float32 but
sum the energy and the gradient in double: more accurate than the float32 torch path, so the two
part ways where float32 rounding decides a line-search test.

The library is built at first use with ``$CC`` (default ``gcc``; ``-O3 -march=native -fopenmp``,
no fast-math) into ``$FFTORCH_CACHE`` (default ``~/.cache/fftorch``), under a name keyed by a hash
of the source, the flags, the compiler binary and the CPU, written atomically (compile to a
temporary name, then ``os.replace``), so concurrent processes are safe. Without a working
compiler :func:`available` is False, :func:`unavailable_reason` says why, and
``fftorch.solve(..., backend="auto")`` uses the torch path. ``FFTORCH_NATIVE=0`` turns the
backend off.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np
import torch

from fftorch.solvers.base import LBFGSOptions, OptimizeResult

__all__ = ["available", "unavailable_reason", "build_log", "library_path", "lbfgs_field", "energy_and_grad_free", "DTYPES"]

SOURCE = Path(__file__).with_name("lbfgs.c")
ABI_VERSION = 1
DTYPES = (torch.float64, torch.float32)
LANES = 8  # rows of the energy's node classes are padded to whole vectors of this many doubles

_lock = threading.Lock()
_state: dict = {}  # "lib" and "path" once loaded; "reason" (one line) and "log" after a failure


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
    ]


# -- building and loading ---------------------------------------------------------------------------
def _cache_dir() -> Path:
    env = os.environ.get("FFTORCH_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "fftorch"


def _flag_sets() -> list[list[str]]:
    """Compiler flags, best first; later sets are fallbacks for compilers or CPUs that refuse one."""
    base = ["-O3", "-ffp-contract=off", "-fPIC", "-shared", "-std=gnu11"]
    sets = []
    if platform.machine().lower() in ("x86_64", "amd64"):
        sets.append(base + ["-march=native", "-mprefer-vector-width=512", "-fopenmp"])
    sets += [base + ["-march=native", "-fopenmp"], base + ["-fopenmp"], base]
    return sets


def _cpu_id() -> str:
    """What ``-march=native`` depends on (a cache folder may be shared between machines)."""
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [line for line in fh if line.startswith(("model name", "flags", "Features", "CPU part"))]
        return "".join(sorted(set(lines)))
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


def _compiler() -> str | None:
    cc = os.environ.get("CC", "gcc")
    return shutil.which(cc)


def _key(source: bytes, cc: str, flags: list[str]) -> str:
    st = os.stat(os.path.realpath(cc))
    h = hashlib.sha256()
    for part in (source, " ".join(flags).encode(), f"{os.path.realpath(cc)}:{st.st_size}:{st.st_mtime_ns}".encode(), _cpu_id().encode(), sys.platform.encode()):
        h.update(part)
        h.update(b"\0")
    return h.hexdigest()[:20]


def _build(cc: str, flags: list[str], out: Path) -> tuple[str | None, bool]:
    """Compile to a temporary name in ``out``'s folder, then rename.

    Returns ``(error text or None, whether the failure is the compiler's verdict)``: only a
    compiler that ran and refused is remembered (a ``.failed`` file, so that later processes skip
    these flags); a timeout or an OS error is retried by the next process.
    """
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=out.parent)
    os.close(fd)
    try:
        cmd = [cc, *flags, str(SOURCE), "-o", tmp, "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.TimeoutExpired) as exc:
            return f"{exc}\n{' '.join(cmd)}: {exc}", False
        if proc.returncode != 0:
            err = proc.stderr.strip()
            first = next((line.strip() for line in err.splitlines() if "error" in line), f"exit status {proc.returncode}")
            return f"{first}\n{' '.join(cmd)} failed:\n{err[-2000:]}", True
        os.replace(tmp, out)
        return None, False
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load():
    """The loaded library, building it if needed; raises RuntimeError with the reason otherwise."""
    with _lock:
        if "lib" in _state:
            return _state["lib"]
        if "reason" in _state:
            raise RuntimeError(_state["reason"])
        try:
            lib, path = _find_or_build()
        except RuntimeError as exc:
            text = str(exc)
            _state["log"] = text
            _state["reason"] = text.splitlines()[0] if text else "unknown"
            raise RuntimeError(_state["reason"]) from None
        _declare(lib)
        _state["lib"], _state["path"] = lib, path
        return lib


def _find_or_build():
    if os.environ.get("FFTORCH_NATIVE", "1").strip().lower() in ("0", "off", "no", "false"):
        raise RuntimeError("the native backend is disabled (FFTORCH_NATIVE=0)")
    if not SOURCE.is_file():
        raise RuntimeError(f"native source {SOURCE} not found (installed without package data?)")
    cc = _compiler()
    if cc is None:
        raise RuntimeError(f"no C compiler: {os.environ.get('CC', 'gcc')!r} not found on PATH (set CC)")
    source = SOURCE.read_bytes()
    cache = _cache_dir()
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RuntimeError(f"cannot create the cache folder {cache}: {exc} (set FFTORCH_CACHE)") from None
    errors = []
    for flags in _flag_sets():
        key = _key(source, cc, flags)
        lib_path = cache / f"fftorch_native_{key}.so"
        failed = cache / f"fftorch_native_{key}.failed"
        if not lib_path.exists():
            if failed.exists():
                errors.append(failed.read_text(errors="replace"))
                continue
            err, verdict = _build(cc, flags, lib_path)
            if err is not None:
                errors.append(err)
                if verdict:
                    try:
                        failed.write_text(err)
                    except OSError:
                        pass
                continue
        try:
            lib = ctypes.CDLL(str(lib_path))
            if lib.ff_abi_version() != ABI_VERSION:
                raise OSError(f"ABI version {lib.ff_abi_version()} != {ABI_VERSION}")
        except (OSError, AttributeError) as exc:
            errors.append(f"cannot load {lib_path.name}: {exc}")
            continue
        return lib, lib_path
    first = errors[0].splitlines()[0] if errors else "no flags to try"
    raise RuntimeError(f"cannot build the native library with {cc}: {first} (fftorch._native.build_log() has the details)\n" + "\n".join(errors))


def _declare(lib) -> None:
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    for sfx in ("f64", "f32"):
        f = getattr(lib, f"ff_lbfgs_{sfx}")
        f.restype = ctypes.c_int
        f.argtypes = [p, p, i64, p, p, p, p, p, p, p, p, ctypes.c_int, p, p]
        e = getattr(lib, f"ff_energy_{sfx}")
        e.restype = ctypes.c_int
        e.argtypes = [p, i64, p, p, p, p]


def available() -> bool:
    """Whether the native library is built (or builds now) and loads. Never raises."""
    try:
        _load()
        return True
    except RuntimeError:
        return False


def unavailable_reason() -> str:
    """Why :func:`available` is False, in one line (``""`` when it is True)."""
    return "" if available() else _state.get("reason", "unknown")


def build_log() -> str:
    """The full text of the last failed build or load (compiler commands and output; ``""`` if none)."""
    available()
    return _state.get("log", "")


def library_path() -> Path:
    """Path of the loaded shared library (builds it if needed; RuntimeError when unavailable)."""
    _load()
    return _state["path"]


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
        both = fixed_mask[i] & fixed_mask[j]
        rank = np.empty(n_nodes, dtype=np.int64)
        rank[fixed] = np.arange(fixed.size)
        self.e_fixed = float(4.0 * np.sum(np.sin(2.0 * (theta_fixed[rank[i[both]]] - theta_fixed[rank[j[both]]])) ** 2))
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
        first = np.searchsorted(own, own, "left")
        row = np.arange(own.size) - first
        c = cls_of[own]
        pos = c_nbr[c] + row * padded[c] + (own - lo[c])
        nbr_arr = np.zeros(n_terms, dtype=np.int32)  # padding lanes read theta[0]
        nbr_arr[pos] = nbr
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
        )


def _prepared(graph, dtype: torch.dtype) -> _Prepared:
    return graph._cached(("native", dtype), lambda: _Prepared(graph, dtype))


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


# -- public functions -------------------------------------------------------------------------------
def lbfgs_field(graph, x0: torch.Tensor, options: LBFGSOptions = LBFGSOptions(), *, threads: int | None = None, progress: bool = False, desc: str = "lbfgs") -> OptimizeResult:
    """Per-seed L-BFGS of the energy of ``fftorch.field_objective(graph)`` from ``x0``, in C.

    Args:
        graph: a CPU graph.
        x0: float64 or float32 ``[B, n_free]`` starting free angles (columns in ``graph.free_index``
            order), on the CPU; the field is computed in this dtype, the boundary angles cast to it.
        options: :class:`~fftorch.optim.LBFGSOptions` (both line searches).
        threads: OpenMP threads over seeds (default ``torch.get_num_threads()``); results do not
            depend on it.
        progress: a tqdm bar over finished seeds.

    Returns:
        :class:`~fftorch.optim.OptimizeResult` like :func:`fftorch.lbfgs`'s (``x`` in ``x0``'s
        dtype; ``fun``/``grad_norm`` float64; ``nit``, ``nfev``, ``status`` int64).

    Raises:
        ValueError: bad inputs, or a graph or ``x0`` not on the CPU.
        RuntimeError: the native library is not available (:func:`unavailable_reason`).
    """
    _check(graph, x0)
    lib = _load()
    prep = _prepared(graph, x0.dtype)
    if threads is None:
        threads = torch.get_num_threads()
    if not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a positive int, got {threads!r}")
    b, n = x0.shape
    x0c = x0.detach().contiguous()
    out_x = torch.empty_like(x0c)
    out_f = torch.empty(b, dtype=torch.float64)
    out_gnorm = torch.empty(b, dtype=torch.float64)
    out_nit = torch.empty(b, dtype=torch.int64)
    out_nfev = torch.empty(b, dtype=torch.int64)
    out_status = torch.empty(b, dtype=torch.int64)
    opts = _Options(
        options.history_size,
        min(options.max_iter, 2**31 - 1),
        min(options.eval_limit, 2**31 - 1),
        1 if options.line_search == "strong_wolfe" else 0,
        float(options.tolerance_grad),
        float(options.tolerance_change),
        float(options.lr),
    )
    counter = (ctypes.c_int64 * 1)(0)
    cancel = (ctypes.c_int32 * 1)(0)
    fn = lib.ff_lbfgs_f64 if x0.dtype == torch.float64 else lib.ff_lbfgs_f32
    args = (
        ctypes.byref(prep.struct),
        ctypes.byref(opts),
        b,
        _ptr(x0c),
        prep.perm.ctypes.data,
        _ptr(out_x),
        _ptr(out_f),
        _ptr(out_gnorm),
        _ptr(out_nit),
        _ptr(out_nfev),
        _ptr(out_status),
        threads,
        ctypes.addressof(counter),
        ctypes.addressof(cancel),
    )
    rc = _call_interruptible(fn, args, counter, cancel, b, desc if progress else None)
    if rc == 1:
        raise MemoryError("native L-BFGS: out of memory for the per-thread buffers")
    if rc != 0:
        raise RuntimeError(f"native L-BFGS failed with code {rc}")
    return OptimizeResult(x=out_x, fun=out_f, grad_norm=out_gnorm, nit=out_nit, nfev=out_nfev, status=out_status)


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
    lib = _load()
    prep = _prepared(graph, x.dtype)
    xc = x.detach().contiguous()
    f = torch.empty(x.shape[0], dtype=torch.float64)
    g = torch.empty_like(xc)
    fn = lib.ff_energy_f64 if x.dtype == torch.float64 else lib.ff_energy_f32
    rc = fn(ctypes.byref(prep.struct), x.shape[0], _ptr(xc), prep.perm.ctypes.data, _ptr(f), _ptr(g))
    if rc != 0:
        raise MemoryError("native energy: out of memory")
    return f, g
