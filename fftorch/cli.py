"""Command line: ``fftorch reproduce``, ``sweep``, ``stats``, ``figure``, ``study``, ``solve``,
``mesh``, ``info``, ``native``.

Thin by design: parse, call the library, write files. Every user error prints one line
``error: ...`` on stderr and exits with status 2, without a traceback and without an output file.
Building the parser imports neither torch nor the numerical modules (each command imports what it
needs), and each command checks its arguments (output paths, mesh names, folders, graph kinds,
run methods and starts, device names) before it imports torch, so ``fftorch --help`` and argument
errors answer at once; the library checks everything again.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time

from fftorch.data import resolve_mesh_path

__all__ = ["main", "run"]

# Choice lists and defaults of the options, kept here so that building the parser (``--help``,
# argument errors) imports neither torch nor the numerical modules. tests/test_cli.py checks each
# against the library's own constant (fftorch.graph.GRAPH_KINDS, fftorch.init.INITS, ...).
GRAPH_KINDS = ("primal", "dual")  # fftorch.graph.GRAPH_KINDS
INITS = ("random", "front", "front-seq", "zero", "dedicated")  # fftorch.init.INITS
METHODS = ("dedicated", "lbfgs", "gd", "torch-lbfgs", "torch-lbfgs-seedwise", "adam", "smooth", "newton", "scipy-lbfgsb", "start")  # = fftorch.solvers.dispatch.METHODS (tested)
UNSEEDED = ("dedicated",)  # the methods that take no start: SOLVERS[name].seeded is False (tested)
BACKENDS = ("auto", "torch", "native")  # fftorch.solvers.dispatch.BACKENDS
LINE_SEARCHES = ("strong_wolfe", "none")  # values of LBFGSOptions.line_search
FORMATS = ("png", "pdf", "svg")  # fftorch.experiments.figures.FORMATS
MAX_CROSSES = 700  # fftorch.experiments.figures.MAX_CROSSES
DEFAULT_RUNS = ("dedicated", "lbfgs:random", "lbfgs:front", "lbfgs:zero")  # fftorch sweep --runs: the study's own runs, a subset of fftorch.experiments.reproduce.RUNS
STUDIES = ("history", "optimizers", "resolution", "surfaces")  # fftorch.experiments.study.STUDIES
#: the pairs study (fftorch.experiments.pairs), run by ``fftorch study pairs`` beside STUDIES
PAIRS_DISTANCES = "1,2,3,4,6,8,12,16,24"  # fftorch.experiments.pairs.DISTANCES
PAIRS_PLACEMENTS = 48  # fftorch.experiments.pairs.PLACEMENTS
MODELS = ("ring", "rocker", "duck", "disk", "gear", "plate", "annulus030", "annulus070")  # fftorch.mesh SHAPES + EXTRA_SHAPES + DOMAIN_SHAPES
#: the defaults of fftorch.solvers.base.LBFGSOptions, by attribute name
LBFGS_DEFAULTS = argparse.Namespace(history_size=10, max_iter=2000, max_eval=None, tolerance_grad=1e-7, tolerance_change=1e-9, line_search="strong_wolfe")
#: commands whose interrupted runs keep their finished rows and resume when rerun
RESUMABLE = ("sweep", "reproduce", "study")


class CLIError(Exception):
    """A user error: printed as one ``error: ...`` line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise CLIError(f"{self.prog}: {message}")


def _build_parser() -> argparse.ArgumentParser:
    from fftorch import __version__  # the package's __init__ is light: it loads submodules on first use

    defaults = LBFGS_DEFAULTS
    p = _Parser(prog="fftorch", description="Frame-field design experiments (primal/dual graphs, L-BFGS, dedicated solver).")
    p.add_argument("--version", action="version", version=f"fftorch {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser, help="run 'fftorch COMMAND --help' for its options")

    s = sub.add_parser("solve", help="solve one mesh for a batch of seeds and write an .npz")
    s.add_argument("mesh", metavar="MESH", help="mesh file (.obj, .off, .ply, .stl) or a shipped model name (e.g. duck_coarse)")
    s.add_argument("--graph", choices=GRAPH_KINDS, default="primal", help="primal: one angle per vertex; dual: one per triangle (default primal)")
    s.add_argument(
        "--method",
        choices=METHODS,
        default="lbfgs",
        help="lbfgs: batched L-BFGS with per-seed state (default); torch-lbfgs: one torch.optim.LBFGS over the "
        "stacked seeds (couples them); torch-lbfgs-seedwise: torch.optim.LBFGS seed by seed; dedicated: the linear "
        "dedicated solver (no initial field; one field repeated for each seed); gd, adam, smooth, newton, scipy-lbfgsb: "
        "the other solvers of fftorch.solvers.SOLVERS with their default parameters (sweep runs take parameters)",
    )
    s.add_argument("--init", choices=INITS, default=None, help="initial field of the L-BFGS methods (default random; not for --method dedicated)")
    s.add_argument("--seed", type=_seed_int, default=0, help="first seed S; seeds S..S+B-1 are run (default 0)")
    s.add_argument("--batch", type=_pos_int, default=1, help="number of seeds B (default 1)")
    _add_lbfgs_args(s, defaults)
    s.add_argument("--chunk-size", type=_pos_int, default=None, help="lbfgs: seeds in flight at once (default: cache-sized on CPU, all on GPU)")
    s.add_argument(
        "--backend",
        choices=BACKENDS,
        default="auto",
        help="lbfgs, gd, adam, smooth and newton: auto (the native C backend on the CPU when it is available, see 'fftorch native status'; else "
        "torch; default), torch (fftorch.lbfgs), native (an error if it cannot run: not built, CUDA, float16)",
    )
    s.add_argument("--threads", type=_pos_int, default=None, help="native backend: CPU threads over seeds (default: torch's; results do not depend on it)")
    _add_device_args(s)
    s.add_argument("--out", required=True, metavar="FILE.npz", help="output file (written atomically)")
    s.add_argument("--quiet", action="store_true", help="print nothing on success (and no progress bar)")

    w = sub.add_parser("sweep", help="solve meshes x graphs x runs x seeds into a folder (runs.csv, resumable)")
    w.add_argument("meshes", nargs="+", metavar="MESH", help="mesh files or shipped model names")
    w.add_argument("--graphs", default="primal,dual", help="comma-separated graph kinds (default primal,dual)")
    w.add_argument(
        "--runs",
        default=",".join(DEFAULT_RUNS),
        help="comma-separated runs METHOD[params]:INIT, e.g. dedicated,lbfgs:random,lbfgs[m=5]:front,torch-lbfgs[stack=16]:random "
        f"(default {','.join(DEFAULT_RUNS)})",
    )
    w.add_argument("--seeds", type=_pos_int, default=64, help="random seeds per seeded run (default 64)")
    w.add_argument("--seed-offset", type=_nonneg_int, default=0, help="first seed (default 0)")
    w.add_argument("--batch", type=_pos_int, default=64, help="seeds per solve call (rows do not depend on it; default 64)")
    _add_backend_arg(w)
    _add_lbfgs_args(w, defaults)
    _add_device_args(w)
    w.add_argument("--out", required=True, metavar="DIR", help="output folder (rerun the same command to resume)")
    w.add_argument("--quiet", action="store_true", help="no progress bar and no summary line")

    st = sub.add_parser("stats", help="statistics of a sweep folder: summary.json, summary.md, histogram plots")
    st.add_argument("dir", metavar="DIR", help="a sweep folder (its runs.csv and config.json)")
    st.add_argument("--format", choices=FORMATS, default="png", help="plot format (default png)")

    fg = sub.add_parser("figure", help="draw the study's grid of cross fields for the meshes of a sweep folder")
    fg.add_argument("dir", metavar="DIR", help="a sweep folder (its runs.csv, config.json and saved fields)")
    fg.add_argument("--mesh", action="append", help="mesh name (repeatable; default every mesh of the sweep)")
    fg.add_argument("--runs", help="comma-separated columns (default dedicated,lbfgs:random,lbfgs:front, plus lbfgs:zero on a ring)")
    fg.add_argument("--seed", type=_nonneg_int, help="seed shown for random starts (default: each run's median-count seed)")
    fg.add_argument("--format", choices=FORMATS, default="png", help="figure format (default png)")
    fg.add_argument("--max-crosses", type=_pos_int, default=MAX_CROSSES, help=f"thin crosses to about this many per panel (default {MAX_CROSSES})")

    names = STUDIES + ("pairs",)
    sy = sub.add_parser("study", help="run an ablation (history, optimizers, resolution), the study on curved surfaces (surfaces) or the planted-pair test (pairs) and write its report")
    sy.add_argument("name", choices=names, metavar="{" + ",".join(names) + "}", help="the study to run")
    sy.add_argument("--seeds", type=_pos_int, default=None, help="random seeds per run (default: 32, 16 for resolution, 64 for surfaces; not for pairs)")
    sy.add_argument("--placements", type=_pos_int, default=None, help=f"pairs: placements per distance (default {PAIRS_PLACEMENTS})")
    sy.add_argument("--distances", default=None, help=f"pairs: comma-separated pair distances in mean edge lengths (default {PAIRS_DISTANCES})")
    sy.add_argument("--batch", type=_pos_int, default=64, help="seeds per solve call (default 64)")
    _add_backend_arg(sy)
    _add_device_args(sy)
    sy.add_argument("--out", default=None, metavar="DIR", help="output folder (default results/study_NAME; rerun to resume)")
    sy.add_argument("--quiet", action="store_true", help="no progress bar and no log lines")

    r = sub.add_parser("reproduce", help="run the study on the shipped models: sweep, statistics, figures, report.md")
    r.add_argument(
        "--meshes",
        nargs="+",
        default=None,
        metavar="MESH",
        help="judge the observations on these mesh files or shipped model names instead of the defaults "
        "(the study's models and the domains with holes)",
    )
    r.add_argument("--seeds", type=_pos_int, default=64, help="random seeds per graph and mesh (default 64)")
    r.add_argument("--seed-offset", type=_nonneg_int, default=0, help="first seed (default 0)")
    r.add_argument("--batch", type=_pos_int, default=64, help="seeds per solve call (default 64)")
    _add_backend_arg(r)
    _add_device_args(r)
    r.add_argument("--format", choices=FORMATS, default="png", help="figure format (default png)")
    r.add_argument("--out", default="results", metavar="DIR", help="output folder (default results/; rerun to resume)")
    r.add_argument("--quiet", action="store_true", help="no progress bar and no log lines")

    m = sub.add_parser("mesh", help=f"generate a model ({', '.join(MODELS)}) at an edge length")
    m.add_argument("name", metavar="NAME", help=f"the model: {', '.join(MODELS)}")
    m.add_argument("--edge-length", type=_pos_float, required=True, metavar="H", help="target edge length of the triangles (a positive number)")
    m.add_argument("--out", required=True, metavar="FILE.obj", help="output .obj file (written atomically)")

    i = sub.add_parser("info", help="validate a mesh and describe its primal and dual graphs")
    i.add_argument("mesh", metavar="MESH", help="mesh file (.obj, .off, .ply, .stl) or a shipped model name (e.g. duck_coarse)")

    n = sub.add_parser("native", help="build the native C backend of L-BFGS now, or say whether it is built")
    n.add_argument("action", choices=("build", "status"), help="build: compile the library (needs a C compiler); status: built or not, where, and why")
    n.add_argument("--force", action="store_true", help="build: compile again even when a built library is present")
    return p


def _add_lbfgs_args(p, defaults) -> None:
    p.add_argument("--max-iter", type=_pos_int32, default=defaults.max_iter, help=f"L-BFGS iteration limit per seed (default {defaults.max_iter})")
    p.add_argument("--history", type=_pos_int32, default=defaults.history_size, help=f"L-BFGS history size m (default {defaults.history_size})")
    p.add_argument("--max-eval", type=_pos_int32, default=None, help="L-BFGS evaluation limit per seed (default max-iter * 5 // 4)")
    p.add_argument("--tolerance-grad", type=_nonneg_float, default=defaults.tolerance_grad, help=f"stop when max |grad| <= G (default {defaults.tolerance_grad:g})")
    p.add_argument("--tolerance-change", type=_nonneg_float, default=defaults.tolerance_change, help=f"stop when the step or energy change < C (default {defaults.tolerance_change:g})")
    p.add_argument(
        "--line-search",
        choices=LINE_SEARCHES,
        default=defaults.line_search,
        help=f"strong_wolfe (cubic interpolation) or none (unit steps) (default {defaults.line_search})",
    )


def _add_backend_arg(p) -> None:
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="auto",
        help="backend of the lbfgs, gd, adam, smooth and newton runs: auto (the native C backend on the CPU where it runs, else torch; default), "
        "torch, native (an error if it cannot run). Each row records the backend it used; a folder may be resumed with another",
    )


def _add_device_args(p) -> None:
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64", help="floating-point type of the angles and the graph (default float64)")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:K (default cpu; under torchrun: cuda:LOCAL_RANK when CUDA is available)")


def _options(args):
    from fftorch.solvers.base import LBFGSOptions

    fields = ("history_size", "max_iter", "max_eval", "tolerance_grad", "tolerance_change", "line_search")
    return LBFGSOptions(**{f: getattr(args, "history" if f == "history_size" else f) for f in fields})


def _typed(conv, ok, what):
    def parse(text):
        try:
            value = conv(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    return parse


#: limits of integer options: L-BFGS counts go to the native backend as int32, seeds are int64
_INT32_MAX = 2**31 - 1
_INT64_MAX = 2**63 - 1

_pos_int = _typed(int, lambda v: v > 0, "a positive integer")
_nonneg_int = _typed(int, lambda v: v >= 0, "a non-negative integer")
_pos_int32 = _typed(int, lambda v: 0 < v <= _INT32_MAX, f"a positive integer <= 2**31-1 = {_INT32_MAX}")
_seed_int = _typed(int, lambda v: 0 <= v <= _INT64_MAX, f"a non-negative integer <= 2**63-1 = {_INT64_MAX}")


def _check_seed_range(first: int, count: int, first_opt: str, count_opt: str) -> None:
    """Refuse seeds ``first .. first + count - 1`` that leave int64, naming the options."""
    if first + count - 1 > _INT64_MAX:
        raise CLIError(f"{first_opt} {first} with {count_opt} {count}: the last seed {first + count - 1} exceeds 2**63-1 = {_INT64_MAX}; use {first_opt} <= {_INT64_MAX - count + 1}")
_pos_float = _typed(float, lambda v: v > 0 and v != float("inf"), "a positive number")
_nonneg_float = _typed(float, lambda v: v >= 0 and v != float("inf"), "a non-negative number")


#: what --device accepts (torch.device's spelling of a CPU or CUDA device); checked before torch loads
_DEVICE_RE = re.compile(r"(cpu|cuda)(:(0|[1-9][0-9]*))?")


def _check_device_text(text: str | None) -> None:
    """Reject a --device that is not ``cpu``, ``cuda`` or ``cuda:K`` without importing torch."""
    if text is not None and not _DEVICE_RE.fullmatch(text):
        raise CLIError(f"invalid --device {text!r}: expected cpu, cuda or cuda:K")


def _device(text: str | None):
    _check_device_text(text)
    import torch

    text = text or "cpu"
    try:
        dev = torch.device(text)
    except RuntimeError:
        raise CLIError(f"invalid --device {text!r}: expected cpu, cuda or cuda:K") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise CLIError(f"--device {text} requested but CUDA is not available on this machine")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise CLIError(f"--device {text}: only {torch.cuda.device_count()} CUDA devices")
    elif dev.type != "cpu":
        raise CLIError(f"invalid --device {text!r}: expected cpu, cuda or cuda:K")
    return dev


def _check_out(path: str, suffix: str) -> str:
    if not path.endswith(suffix):
        raise CLIError(f"--out {path}: expected a {suffix} file name")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise CLIError(f"--out {path}: folder {folder} does not exist")
    if os.path.isdir(path):
        raise CLIError(f"--out {path}: is a directory")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise CLIError(f"--out {path}: folder {folder} is not writable")
    return path


def _cmd_solve(args) -> None:
    if args.method == "dedicated" and args.init is not None:
        raise CLIError("--init does not apply to --method dedicated")
    out = _check_out(args.out, ".npz")
    _check_seed_range(args.seed, args.batch, "--seed", "--batch")
    _check_device_text(args.device)
    path = _mesh_path(args.mesh)

    import numpy as np
    import torch

    from fftorch._io import atomic_write
    from fftorch.graph import build_graph
    from fftorch.mesh import load_mesh
    from fftorch.solvers.dispatch import solve

    device = _device(args.device)
    dtype = {"float64": torch.float64, "float32": torch.float32}[args.dtype]
    options = _options(args)
    init = "random" if args.init is None else args.init  # dedicated ignores it
    t0 = time.perf_counter()
    mesh = load_mesh(path)
    graph = build_graph(mesh, args.graph, dtype=dtype, device=device)
    seeds = range(args.seed, args.seed + args.batch)
    progress = not args.quiet and sys.stderr.isatty()
    res = solve(
        graph, args.method, init, seeds, options, chunk_size=args.chunk_size or "auto", progress=progress, backend=args.backend, threads=args.threads
    )
    seconds = time.perf_counter() - t0
    sing = res.singularities
    arrays = dict(
        theta=res.theta.cpu().numpy(),
        seeds=res.seeds.cpu().numpy(),
        energy=res.energy.cpu().numpy(),
        n_singularities=sing.count.cpu().numpy(),
        n_positive=sing.n_positive.cpu().numpy(),
        n_negative=sing.n_negative.cpu().numpy(),
        index_sum=sing.index_sum.cpu().numpy(),
        twist=res.twist.cpu().numpy(),
        iterations=res.iterations.cpu().numpy(),
        evaluations=res.evaluations.cpu().numpy(),
        converged=res.converged.cpu().numpy(),
        status=np.array(res.status),
        graph=np.array(args.graph),
        method=np.array(args.method),
        init=np.array(res.init or ""),
        mesh=np.array(os.path.abspath(path)),
        boundary=graph.boundary.cpu().numpy(),
        dtype=np.array(args.dtype),
    )
    atomic_write(out, lambda fh: np.savez(fh, **arrays))  # uncompressed: random angles shrink by 20% at 15x the time
    if not args.quiet:
        print(_summary(mesh, graph, res, seconds, out))


def _summary(mesh, graph, res, seconds, out) -> str:
    import collections

    counts = res.singularities.count.tolist()
    hist = collections.Counter(counts)
    e = res.energy.double()
    run = res.method + (f" from {res.init}" if res.init else "")
    lines = [
        f"{mesh.source}: {graph.kind} graph, {_plural(graph.n_nodes, 'node')} ({graph.n_free} free), "
        f"{_plural(graph.n_edges, 'edge')}, {_plural(graph.n_holes, 'hole')}",
        f"{run}, {_plural(len(counts), 'seed')} {res.seeds[0].item()}..{res.seeds[-1].item()}, {seconds:.2f} s",
        f"energy min {e.min().item():.4f}  median {e.median().item():.4f}  max {e.max().item():.4f}",
        "singularities: " + ", ".join(f"{k} x{v}" for k, v in sorted(hist.items())),
        f"converged: {int(res.converged.sum())}/{len(counts)}  iterations median {int(res.iterations.median())}",
        f"wrote {out}",
    ]
    return "\n".join(lines)


def _cmd_mesh(args) -> None:
    out = _check_out(args.out, ".obj")
    if args.name not in MODELS:
        raise CLIError(f'unknown model "{args.name}", expected one of {", ".join(MODELS)}')

    from fftorch.mesh import generate_mesh, mesh_from_arrays, write_obj
    vertices, faces = generate_mesh(args.name, args.edge_length)
    mesh = mesh_from_arrays(vertices, faces, source=f"{args.name} (h={args.edge_length})")
    write_obj(out, mesh.vertices, mesh.faces)
    print(f"{args.name}: {_plural(mesh.n_vertices, 'vertex', 'vertices')}, {_plural(mesh.n_faces, 'triangle')} -> {out}")


def _cmd_info(args) -> None:
    path = _mesh_path(args.mesh)

    from fftorch.mesh import load_mesh  # numpy only: a missing, unreadable or invalid file is reported before torch loads

    mesh = load_mesh(path)

    from fftorch.graph import build_graph

    if mesh.is_surface:
        import numpy as np

        from fftorch.mesh import boundary_loops

        f = mesh.faces
        n_edges = len(np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0))
        loops = len(boundary_loops(f, mesh.n_vertices, mesh.vertices)[2])
        chi = mesh.n_vertices - n_edges + mesh.n_faces
        what = f"a curved surface, {'closed' if not loops else _plural(loops, 'boundary loop')}, Euler characteristic {chi}"
    else:
        what = f"{int(mesh.flipped.sum())} re-oriented"
    print(f"{mesh.source}: {_plural(mesh.n_vertices, 'vertex', 'vertices')}, {_plural(mesh.n_faces, 'triangle')} ({what}), size {mesh.size:.4g}")
    for kind in GRAPH_KINDS:
        g = build_graph(mesh, kind)
        print(
            f"  {kind}: {_plural(g.n_nodes, 'node')} ({g.n_free} free), {_plural(g.n_edges, 'edge')}, "
            f"{_plural(g.n_cycles, 'cycle')}, {_plural(g.n_holes, 'hole')}"
        )


def _cmd_native(args) -> None:
    from fftorch.solvers import native

    if args.action == "status":
        for key, value in _status_items(native.status()):
            print(f"{key}: {'-' if value is None or value == '' else value}")
        return
    try:
        path = native.build(force=args.force)
    except Exception as exc:  # the compiler's own message, whatever the exception type
        raise CLIError(f"native backend build failed: {exc}") from None
    print(f"built {path}")


def _status_items(status) -> list[tuple[str, object]]:
    """``(key, value)`` pairs of :func:`fftorch.solvers.native.status`'s answer (a mapping or a text)."""
    if isinstance(status, dict):
        return list(status.items())
    return [("status", status)]


def _plural(n: int, word: str, plural: str | None = None) -> str:
    """``"1 hole"``, ``"0 holes"``, ``"2 holes"``; ``plural`` where adding "s" is wrong."""
    return f"{n} {word if n == 1 else plural or word + 's'}"


def _mesh_path(text: str) -> str:
    """The file of a MESH argument: a path as given, or a shipped model name
    (:func:`fftorch.data.resolve_mesh_path`, which imports neither torch nor numpy).

    A bare name (no folder, no suffix) that is neither a file nor a shipped model is an error that
    suggests the close shipped names; other missing paths are left to the mesh reader's ``no such
    file`` error.
    """
    try:
        return resolve_mesh_path(text)
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def _split(text: str, what: str) -> list[str]:
    items = [t.strip() for t in _split_runs(text)]
    if not items or any(not t for t in items):
        raise CLIError(f"--{what} {text!r}: expected a comma-separated list")
    return items


def _split_runs(text: str) -> list[str]:
    """Split on commas outside brackets (``lbfgs[m=5,max_iter=9]:random,dedicated``)."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    parts.append(cur)
    return parts


def _check_dir(path: str) -> str:
    if os.path.exists(path) and not os.path.isdir(path):
        raise CLIError(f"--out {path}: exists and is not a folder")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise CLIError(f"--out {path}: folder {parent} does not exist")
    where = path if os.path.isdir(path) else parent
    if not os.access(where, os.W_OK | os.X_OK):
        raise CLIError(f"--out {path}: folder {os.path.abspath(where)} is not writable")
    return path


def _check_runs(runs: list[str]) -> None:
    """The cheap part of :func:`fftorch.experiments.runs.parse_run` before torch loads: the syntax,
    the method (:data:`METHODS`, the registry's) and the start (:data:`INITS`; none for
    :data:`UNSEEDED`). The parameters in brackets are left to the library, which parses every run
    again."""
    from fftorch.experiments.run_text import split_run

    for text in runs:
        split_run(text, METHODS, UNSEEDED, INITS, CLIError)


def _check_graphs(graphs: list[str]) -> None:
    """Graph kinds against :data:`GRAPH_KINDS` (the library's message), before torch loads."""
    for kind in graphs:
        if kind not in GRAPH_KINDS:
            raise CLIError(f'invalid graph "{kind}", expected {" or ".join(GRAPH_KINDS)}')


def _check_sweep_folder(path: str) -> None:
    """A sweep folder has a ``config.json`` (the library's message), checked before torch loads."""
    if not os.path.isfile(os.path.join(path, "config.json")):
        raise CLIError(f"{path}: not a sweep folder (no config.json)")


def _cmd_sweep(args) -> None:
    # argument errors first, without torch (the library checks everything again)
    out = _check_dir(args.out)
    _check_device_text(args.device)
    meshes = tuple(_mesh_path(m) for m in args.meshes)
    graphs = tuple(_split(args.graphs, "graphs"))
    runs = tuple(_split(args.runs, "runs"))
    _check_runs(runs)
    _check_graphs(graphs)

    import torch

    from fftorch.experiments.distributed import distributed_sweep, in_torchrun
    from fftorch.experiments.sweep import SweepConfig, sweep

    if in_torchrun():
        if args.device is None:
            device_type = "cuda" if torch.cuda.is_available() else "cpu"
        else:
            device_type = _device(args.device).type  # ranks use cuda:LOCAL_RANK
        device = None
    else:
        device = _device(args.device)
        device_type = device.type
    config = SweepConfig(
        meshes=meshes,
        graphs=graphs,
        runs=runs,
        seeds=args.seeds,
        seed_offset=args.seed_offset,
        dtype=args.dtype,
        device_type=device_type,
        options=_options(args),
    )
    t0 = time.perf_counter()
    progress = not args.quiet and sys.stderr.isatty()
    if device is None:
        log = (lambda *a: None) if args.quiet else print
        n = distributed_sweep(config, out, batch=args.batch, device_type=device_type, backend=args.backend, progress=progress, log=log)
        if not args.quiet and os.environ.get("RANK") == "0":
            print(f"{n} new rows in {time.perf_counter() - t0:.1f} s; {os.path.join(out, 'runs.csv')}")
        return
    n = sum(1 for _ in sweep(config, out, batch=args.batch, device=device, backend=args.backend, progress=progress))
    if not args.quiet:
        print(f"{n} new rows in {time.perf_counter() - t0:.1f} s; {os.path.join(out, 'runs.csv')}")


def _cmd_stats(args) -> None:
    _check_sweep_folder(args.dir)

    import math

    from fftorch.experiments.figures import draw_histograms
    from fftorch.experiments.stats import summarize, write_summary
    from fftorch.experiments.sweep import config_from_folder, plan, read_rows

    config = config_from_folder(args.dir)
    rows = read_rows(args.dir)
    if not rows:
        raise CLIError(f"{args.dir}: runs.csv has no rows")
    planned = sum(len(u.seeds) for u in plan(config))
    if len(rows) < planned:
        print(f"warning: {args.dir}: incomplete sweep ({len(rows)} of {planned} rows); statistics of the rows so far", file=sys.stderr)
    nonfinite = sum(1 for r in rows if not math.isfinite(r["energy"]))
    if nonfinite:
        print(f"warning: {os.path.join(args.dir, 'runs.csv')}: {_plural(nonfinite, 'row')} with an energy that is not finite, left out of the energy quantiles", file=sys.stderr)
    summary = summarize(rows)
    write_summary(args.dir, summary)
    plots = draw_histograms(summary, args.dir, fmt=args.format)
    print(f"wrote {os.path.join(args.dir, 'summary.json')}, summary.md and {_plural(len(plots), 'histogram plot')} in {os.path.join(args.dir, 'figures')}")


def _cmd_figure(args) -> None:
    _check_sweep_folder(args.dir)
    runs = _split(args.runs, "runs") if args.runs else None
    if runs:
        _check_runs(runs)

    from fftorch.experiments.figures import draw_fields
    from fftorch.experiments.sweep import config_from_folder, parse_run

    config = config_from_folder(args.dir)
    meshes = args.mesh or list(config.mesh_names)
    unknown = [m for m in meshes if m not in config.mesh_names]
    if unknown:
        raise CLIError(f'{args.dir}: no mesh "{unknown[0]}" in this sweep (meshes: {", ".join(config.mesh_names)})')
    columns = [parse_run(c).text for c in runs] if runs else None
    for mesh in meshes:
        path = draw_fields(args.dir, mesh, columns=columns, seed=args.seed, fmt=args.format, max_crosses=args.max_crosses)
        print(f"wrote {path}")


def _pair_distances(text: str) -> tuple:
    """``--distances`` as positive numbers, checked before torch loads."""
    try:
        values = tuple(float(t) for t in _split(text, "distances"))
    except ValueError:
        raise CLIError(f"--distances {text!r}: expected comma-separated positive numbers") from None
    if any(not 0 < v < float("inf") for v in values):
        raise CLIError(f"--distances {text!r}: expected comma-separated positive numbers")
    return values


def _cmd_study(args) -> None:
    _check_device_text(args.device)
    if args.name == "pairs":
        if args.seeds is not None:
            raise CLIError("study pairs: --seeds is not an option of this study; use --placements")
        if (args.device or "cpu") != "cpu" or args.dtype != "float64":
            raise CLIError("study pairs runs in float64 on the CPU: drop --device and --dtype")
        distances = _pair_distances(args.distances or PAIRS_DISTANCES)
        if args.out is None:
            os.makedirs("results", exist_ok=True)
        out = _check_dir(args.out or os.path.join("results", "study_pairs"))

        from fftorch.experiments.pairs import run_pairs

        run_pairs(out, distances=distances, placements=args.placements or PAIRS_PLACEMENTS, log=(lambda *a: None) if args.quiet else print)
        return
    if args.placements is not None or args.distances is not None:
        raise CLIError(f"study {args.name}: --placements and --distances are options of study pairs only")

    from fftorch.experiments.study import run_study

    device = _device(args.device)
    if args.out is None:
        os.makedirs("results", exist_ok=True)
    out = _check_dir(args.out or os.path.join("results", f"study_{args.name}"))
    run_study(
        args.name,
        out,
        seeds=args.seeds,
        batch=args.batch,
        device=device,
        dtype=args.dtype,
        backend=args.backend,
        progress=not args.quiet and sys.stderr.isatty(),
        log=(lambda *a: None) if args.quiet else print,
    )


def _cmd_reproduce(args) -> None:
    _check_device_text(args.device)
    out = _check_dir(args.out)

    from fftorch.experiments.reproduce import reproduce

    device = _device(args.device)
    command = "fftorch " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["reproduce"] else "fftorch reproduce"
    kwargs = {} if args.meshes is None else {"meshes": args.meshes}
    reproduce(
        out,
        **kwargs,
        seeds=args.seeds,
        seed_offset=args.seed_offset,
        batch=args.batch,
        device=device,
        dtype=args.dtype,
        fmt=args.format,
        backend=args.backend,
        progress=not args.quiet and sys.stderr.isatty(),
        command=command,
        log=(lambda *a: None) if args.quiet else print,
    )


def _line(text: str) -> None:
    """One line on stderr in one write, so lines of processes sharing it (torchrun ranks) never
    interleave (a write of less than PIPE_BUF bytes is atomic)."""
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


def _warning_line(message, category, filename, lineno, file=None, line=None):
    _line(f"warning: {message}")


def main(argv=None) -> int:
    """Run the command of ``argv`` (default ``sys.argv[1:]``); returns the exit status.

    0 on success, 2 for a user error (one ``error: ...`` line on stderr), 130 when interrupted.
    Torch and the numerical modules are imported only by the commands that need them, so
    ``--help`` and argument errors answer at once.
    """
    import warnings

    warnings.showwarning = _warning_line
    command = None
    try:
        parser = _build_parser()
        args = parser.parse_args(argv)
        command = args.command
        if command is None:
            parser.print_help()
            return 2
        commands = {
            "solve": _cmd_solve,
            "mesh": _cmd_mesh,
            "info": _cmd_info,
            "sweep": _cmd_sweep,
            "stats": _cmd_stats,
            "figure": _cmd_figure,
            "reproduce": _cmd_reproduce,
            "study": _cmd_study,
            "native": _cmd_native,
        }
        commands[command](args)
        return 0
    except (CLIError, ValueError, TypeError, OSError) as exc:  # fftorch.mesh.MeshError is a ValueError
        _line(f"error: {exc}")
        return 2
    except MemoryError as exc:  # a MemoryLimitError says what was needed; a bare one says nothing
        _line(f"error: {exc or 'out of memory'} (ask for fewer seeds at once or a shorter history)")
        return 2
    except KeyboardInterrupt:
        if command in RESUMABLE:
            _line("error: interrupted (finished rows are kept; rerun the same command to resume)")
        else:
            _line("error: interrupted")
        return 130


def run() -> None:
    """The ``fftorch`` console command (and ``python -m fftorch``): exit with :func:`main`'s status."""
    sys.exit(main())


if __name__ == "__main__":
    run()
