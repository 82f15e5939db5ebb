"""Command line: ``fftorch reproduce``, ``sweep``, ``stats``, ``figure``, ``solve``, ``mesh``, ``info``.

Thin by design: parse, call the library, write files. Every user error prints one line
``error: ...`` on stderr and exits with status 2, without a traceback and without an output file.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from fftorch._io import atomic_write
from fftorch.data import resolve_mesh_path

__all__ = ["main"]


class CLIError(Exception):
    """A user error: printed as one ``error: ...`` line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise CLIError(f"{self.prog}: {message}")


def _build_parser() -> argparse.ArgumentParser:
    from fftorch import __version__
    from fftorch.graph import GRAPH_KINDS
    from fftorch.init import INITS
    from fftorch.solvers.base import LBFGSOptions
    from fftorch.experiments.figures import FORMATS, MAX_CROSSES
    from fftorch.experiments.reproduce import RUNS as DEFAULT_RUNS
    from fftorch.experiments.study import STUDIES
    from fftorch.solvers.solve import BACKENDS, METHODS

    defaults = LBFGSOptions()
    p = _Parser(prog="fftorch", description="Frame-field design experiments (primal/dual graphs, L-BFGS, dedicated solver).")
    p.add_argument("--version", action="version", version=f"fftorch {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    s = sub.add_parser("solve", help="solve one mesh for a batch of seeds and write an .npz")
    s.add_argument("mesh", metavar="MESH", help="mesh file (.obj, .off, .ply, .stl) or a shipped model name (e.g. duck_coarse)")
    s.add_argument("--graph", choices=GRAPH_KINDS, default="primal")
    s.add_argument(
        "--method",
        choices=METHODS,
        default="lbfgs",
        help="lbfgs: batched L-BFGS with per-seed state (default); torch-lbfgs: one torch.optim.LBFGS over the "
        "stacked seeds (couples them); torch-lbfgs-seedwise: torch.optim.LBFGS seed by seed; dedicated",
    )
    s.add_argument("--init", choices=INITS, default="random", help="initial field for lbfgs (default: random)")
    s.add_argument("--seed", type=_nonneg_int, default=0, help="first seed S; seeds S..S+B-1 are run (default 0)")
    s.add_argument("--batch", type=_pos_int, default=1, help="number of seeds B (default 1)")
    _add_lbfgs_args(s, defaults)
    s.add_argument("--chunk-size", type=_pos_int, default=None, help="lbfgs: seeds in flight at once (default: cache-sized on CPU, all on GPU)")
    s.add_argument(
        "--backend",
        choices=BACKENDS,
        default="auto",
        help="lbfgs: auto (native C backend on the CPU when it builds, else torch; default), torch (fftorch.lbfgs), "
        "native (an error if it cannot run: no compiler, CUDA, float16)",
    )
    s.add_argument("--threads", type=_pos_int, default=None, help="native backend: CPU threads over seeds (default: torch's)")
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
    _add_lbfgs_args(w, defaults)
    _add_device_args(w)
    w.add_argument("--out", required=True, metavar="DIR", help="output folder (rerun the same command to resume)")
    w.add_argument("--quiet", action="store_true", help="no progress bar and no summary line")

    st = sub.add_parser("stats", help="statistics of a sweep folder: summary.json, summary.md, histogram plots")
    st.add_argument("dir", metavar="DIR")
    st.add_argument("--format", choices=FORMATS, default="png", help="plot format (default png)")

    fg = sub.add_parser("figure", help="draw the study's grid of cross fields for the meshes of a sweep folder")
    fg.add_argument("dir", metavar="DIR")
    fg.add_argument("--mesh", action="append", help="mesh name (repeatable; default every mesh of the sweep)")
    fg.add_argument("--runs", help="comma-separated columns (default dedicated,lbfgs:random,lbfgs:front, plus lbfgs:zero on a ring)")
    fg.add_argument("--seed", type=_nonneg_int, help="seed shown for random starts (default: each run's median-count seed)")
    fg.add_argument("--format", choices=FORMATS, default="png")
    fg.add_argument("--max-crosses", type=_pos_int, default=MAX_CROSSES, help=f"thin crosses to about this many per panel (default {MAX_CROSSES})")

    sy = sub.add_parser("study", help="run an ablation (history, optimizers, resolution) and write its report")
    sy.add_argument("name", choices=STUDIES, metavar="{" + ",".join(STUDIES) + "}")
    sy.add_argument("--seeds", type=_pos_int, default=None, help="random seeds per run (default: 32, or 16 for resolution)")
    sy.add_argument("--batch", type=_pos_int, default=64, help="seeds per solve call (default 64)")
    _add_device_args(sy)
    sy.add_argument("--out", default=None, metavar="DIR", help="output folder (default results/study_NAME)")
    sy.add_argument("--quiet", action="store_true")

    r = sub.add_parser("reproduce", help="run the study on the shipped models: sweep, statistics, figures, report.md")
    r.add_argument("--seeds", type=_pos_int, default=64, help="random seeds per graph and mesh (default 64)")
    r.add_argument("--seed-offset", type=_nonneg_int, default=0)
    r.add_argument("--batch", type=_pos_int, default=64, help="seeds per solve call (default 64)")
    _add_device_args(r)
    r.add_argument("--format", choices=FORMATS, default="png", help="figure format (default png)")
    r.add_argument("--out", default="results", metavar="DIR", help="output folder (default results/)")
    r.add_argument("--quiet", action="store_true")

    m = sub.add_parser("mesh", help="generate a model (ring, rocker, duck, disk) at an edge length")
    m.add_argument("name", metavar="NAME")
    m.add_argument("--edge-length", type=_pos_float, required=True, metavar="H")
    m.add_argument("--out", required=True, metavar="FILE.obj")

    i = sub.add_parser("info", help="validate a mesh and describe its primal and dual graphs")
    i.add_argument("mesh", metavar="MESH")
    return p


def _add_lbfgs_args(p, defaults) -> None:
    p.add_argument("--max-iter", type=_pos_int, default=defaults.max_iter, help=f"L-BFGS iteration limit per seed (default {defaults.max_iter})")
    p.add_argument("--history", type=_pos_int, default=defaults.history_size, help=f"L-BFGS history size m (default {defaults.history_size})")
    p.add_argument("--max-eval", type=_pos_int, default=None, help="L-BFGS evaluation limit per seed (default max-iter * 5 // 4)")
    p.add_argument("--tolerance-grad", type=_nonneg_float, default=defaults.tolerance_grad, help=f"stop when max |grad| <= G (default {defaults.tolerance_grad:g})")
    p.add_argument("--tolerance-change", type=_nonneg_float, default=defaults.tolerance_change, help=f"stop when the step or energy change < C (default {defaults.tolerance_change:g})")
    p.add_argument("--line-search", choices=("strong_wolfe", "none"), default=defaults.line_search)


def _add_device_args(p) -> None:
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:K (default cpu; under torchrun: cuda:LOCAL_RANK when CUDA is available)")


def _options(args):
    from fftorch.solvers.base import LBFGSOptions

    return LBFGSOptions(
        history_size=args.history,
        max_iter=args.max_iter,
        max_eval=args.max_eval,
        tolerance_grad=args.tolerance_grad,
        tolerance_change=args.tolerance_change,
        line_search=args.line_search,
    )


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


_pos_int = _typed(int, lambda v: v > 0, "a positive integer")
_nonneg_int = _typed(int, lambda v: v >= 0, "a non-negative integer")
_pos_float = _typed(float, lambda v: v > 0 and v != float("inf"), "a positive number")
_nonneg_float = _typed(float, lambda v: v >= 0 and v != float("inf"), "a non-negative number")


def _device(text: str | None):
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
    return path


def _cmd_solve(args) -> None:
    import numpy as np
    import torch

    from fftorch.graph import build_graph
    from fftorch.mesh.validate import load_mesh
    from fftorch.solvers.solve import solve

    out = _check_out(args.out, ".npz")
    device = _device(args.device)
    dtype = {"float64": torch.float64, "float32": torch.float32}[args.dtype]
    options = _options(args)
    path = resolve_mesh_path(args.mesh)
    t0 = time.perf_counter()
    mesh = load_mesh(path)
    graph = build_graph(mesh, args.graph, dtype=dtype, device=device)
    seeds = range(args.seed, args.seed + args.batch)
    progress = not args.quiet and sys.stderr.isatty()
    res = solve(
        graph, args.method, args.init, seeds, options, chunk_size=args.chunk_size or "auto", progress=progress, backend=args.backend, threads=args.threads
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
        f"{mesh.source}: {graph.kind} graph, {graph.n_nodes} nodes ({graph.n_free} free), {graph.n_edges} edges, {graph.n_holes} holes",
        f"{run}, {len(counts)} seed(s) {res.seeds[0].item()}..{res.seeds[-1].item()}, {seconds:.2f} s",
        f"energy min {e.min().item():.4f}  median {e.median().item():.4f}  max {e.max().item():.4f}",
        "singularities: " + ", ".join(f"{k} x{v}" for k, v in sorted(hist.items())),
        f"converged: {int(res.converged.sum())}/{len(counts)}  iterations median {int(res.iterations.median())}",
        f"wrote {out}",
    ]
    return "\n".join(lines)


def _cmd_mesh(args) -> None:
    from fftorch.mesh.validate import mesh_from_arrays
    from fftorch.mesh.generate import EXTRA_SHAPES, SHAPES, generate_mesh, write_obj

    out = _check_out(args.out, ".obj")
    if args.name not in SHAPES + EXTRA_SHAPES:
        raise CLIError(f'unknown model "{args.name}", expected one of {", ".join(SHAPES + EXTRA_SHAPES)}')
    vertices, faces = generate_mesh(args.name, args.edge_length)
    mesh = mesh_from_arrays(vertices, faces, source=f"{args.name} (h={args.edge_length})")
    write_obj(out, mesh.vertices, mesh.faces)
    print(f"{args.name}: {mesh.n_vertices} vertices, {mesh.n_faces} triangles -> {out}")


def _cmd_info(args) -> None:
    from fftorch.graph import build_graph
    from fftorch.mesh.validate import load_mesh

    mesh = load_mesh(resolve_mesh_path(args.mesh))
    print(f"{mesh.source}: {mesh.n_vertices} vertices, {mesh.n_faces} triangles ({int(mesh.flipped.sum())} re-oriented), size {mesh.size:.4g}")
    for kind in ("primal", "dual"):
        g = build_graph(mesh, kind)
        print(f"  {kind}: {g.n_nodes} nodes ({g.n_free} free), {g.n_edges} edges, {g.n_cycles} cycles, {g.n_holes} holes")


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
    return path


def _cmd_sweep(args) -> None:
    import torch

    from fftorch.experiments.distributed import distributed_sweep, in_torchrun
    from fftorch.experiments.sweep import SweepConfig, sweep

    out = _check_dir(args.out)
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
        meshes=tuple(resolve_mesh_path(m) for m in args.meshes),
        graphs=tuple(_split(args.graphs, "graphs")),
        runs=tuple(_split(args.runs, "runs")),
        seeds=args.seeds,
        seed_offset=args.seed_offset,
        dtype=args.dtype,
        device_type=device_type,
        options=_options(args),
    )
    t0 = time.perf_counter()
    progress = not args.quiet and sys.stderr.isatty()
    if device is None:
        n = distributed_sweep(config, out, batch=args.batch, device_type=device_type, progress=progress, log=(lambda *a: None) if args.quiet else print)
        if not args.quiet and os.environ.get("RANK") == "0":
            print(f"{n} new rows in {time.perf_counter() - t0:.1f} s; {os.path.join(out, 'runs.csv')}")
        return
    n = sum(1 for _ in sweep(config, out, batch=args.batch, device=device, progress=progress))
    if not args.quiet:
        print(f"{n} new rows in {time.perf_counter() - t0:.1f} s; {os.path.join(out, 'runs.csv')}")


def _cmd_stats(args) -> None:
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
    summary = summarize(rows)
    write_summary(args.dir, summary)
    plots = draw_histograms(summary, args.dir, fmt=args.format)
    print(f"wrote {os.path.join(args.dir, 'summary.json')}, summary.md and {len(plots)} histogram plot(s) in {os.path.join(args.dir, 'figures')}")


def _cmd_figure(args) -> None:
    from fftorch.experiments.figures import draw_fields
    from fftorch.experiments.sweep import config_from_folder

    from fftorch.experiments.sweep import parse_run

    config = config_from_folder(args.dir)
    meshes = args.mesh or list(config.mesh_names)
    unknown = [m for m in meshes if m not in config.mesh_names]
    if unknown:
        raise CLIError(f'{args.dir}: no mesh "{unknown[0]}" in this sweep (meshes: {", ".join(config.mesh_names)})')
    columns = [parse_run(c).text for c in _split(args.runs, "runs")] if args.runs else None
    for mesh in meshes:
        path = draw_fields(args.dir, mesh, columns=columns, seed=args.seed, fmt=args.format, max_crosses=args.max_crosses)
        print(f"wrote {path}")


def _cmd_study(args) -> None:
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
        progress=not args.quiet and sys.stderr.isatty(),
        log=(lambda *a: None) if args.quiet else print,
    )


def _cmd_reproduce(args) -> None:
    from fftorch.experiments.reproduce import reproduce

    device = _device(args.device)
    out = _check_dir(args.out)
    command = "fftorch " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["reproduce"] else "fftorch reproduce"
    reproduce(
        out,
        seeds=args.seeds,
        seed_offset=args.seed_offset,
        batch=args.batch,
        device=device,
        dtype=args.dtype,
        fmt=args.format,
        progress=not args.quiet and sys.stderr.isatty(),
        command=command,
        log=(lambda *a: None) if args.quiet else print,
    )


def _warning_line(message, category, filename, lineno, file=None, line=None):
    print(f"warning: {message}", file=sys.stderr)


def main(argv=None) -> int:
    import warnings

    from fftorch.mesh.validate import MeshError

    warnings.showwarning = _warning_line
    try:
        parser = _build_parser()
        args = parser.parse_args(argv)
        if args.command is None:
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
        }
        commands[args.command](args)
        return 0
    except (CLIError, MeshError, ValueError, TypeError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted (finished rows are kept; rerun the same command to resume)", file=sys.stderr)
        return 130


def run() -> None:
    """The ``fftorch`` command: :func:`main`, then an immediate exit with its code.

    With torch loaded the interpreter's normal teardown takes about 0.5 s (it frees every module's
    objects one by one). By the time :func:`main` returns, every file it wrote is closed, so the
    command flushes the standard streams and ends the process at once (``os._exit``); a stream
    that cannot be flushed (a closed pipe) gives exit code 120, as Python's own exit does.
    The objects that exist at start (torch's modules, about a million) are moved out of the
    garbage collector's reach first (``gc.freeze``): they live as long as the process anyway, and
    every later full collection would walk them all. ``os._exit`` skips ``atexit`` handlers, so
    the command exits normally under coverage measurement or with ``FFTORCH_FAST_EXIT=0``.
    """
    import gc

    gc.freeze()
    code = main()
    if os.environ.get("FFTORCH_FAST_EXIT", "1") == "0" or "coverage" in sys.modules:
        sys.exit(code)
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):
        code = code or 120
    os._exit(code)


if __name__ == "__main__":
    run()
