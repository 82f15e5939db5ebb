"""Command line: ``fftorch solve``, ``fftorch mesh``, ``fftorch info``.

Thin by design: parse, call the library, write files. Every user error prints one line
``error: ...`` on stderr and exits with status 2, without a traceback and without an output file.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

__all__ = ["main"]


class CLIError(Exception):
    """A user error: printed as one ``error: ...`` line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise CLIError(f"{self.prog}: {message}")


def _build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .graph import GRAPH_KINDS
    from .init import INITS
    from .optim import LBFGSOptions
    from .solve import METHODS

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
    s.add_argument("--max-iter", type=_pos_int, default=defaults.max_iter, help=f"L-BFGS iteration limit per seed (default {defaults.max_iter})")
    s.add_argument("--history", type=_pos_int, default=defaults.history_size, help=f"L-BFGS history size m (default {defaults.history_size})")
    s.add_argument("--max-eval", type=_pos_int, default=None, help="L-BFGS evaluation limit per seed (default max-iter * 5 // 4)")
    s.add_argument("--tolerance-grad", type=_nonneg_float, default=defaults.tolerance_grad, help=f"stop when max |grad| <= G (default {defaults.tolerance_grad:g})")
    s.add_argument("--tolerance-change", type=_nonneg_float, default=defaults.tolerance_change, help=f"stop when the step or energy change < C (default {defaults.tolerance_change:g})")
    s.add_argument("--line-search", choices=("strong_wolfe", "none"), default=defaults.line_search)
    s.add_argument("--chunk-size", type=_pos_int, default=None, help="lbfgs: seeds in flight at once (default: cache-sized on CPU, all on GPU)")
    s.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    s.add_argument("--device", default="cpu", help="cpu, cuda or cuda:K (default cpu)")
    s.add_argument("--out", required=True, metavar="FILE.npz", help="output file (written atomically)")
    s.add_argument("--quiet", action="store_true", help="print nothing on success (and no progress bar)")

    m = sub.add_parser("mesh", help="generate a shipped model (ring, rocker, duck) at an edge length")
    m.add_argument("name", metavar="NAME")
    m.add_argument("--edge-length", type=_pos_float, required=True, metavar="H")
    m.add_argument("--out", required=True, metavar="FILE.obj")

    i = sub.add_parser("info", help="validate a mesh and describe its primal and dual graphs")
    i.add_argument("mesh", metavar="MESH")
    return p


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


def resolve_mesh_path(text: str) -> str:
    """A path as given, or a shipped model name (``duck_coarse``) resolved in the package's meshes/."""
    if os.path.exists(text) or os.sep in text or "." in os.path.basename(text):
        return text
    here = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "meshes", f"{text}.obj")
    return here if os.path.exists(here) else text


def _device(text: str):
    import torch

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


def atomic_write(path: str, write) -> None:
    """Call ``write(fileobj)`` on a temporary file beside ``path``, then rename it over ``path``."""
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.basename(path), dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _cmd_solve(args) -> None:
    import numpy as np
    import torch

    from .graph import build_graph
    from .mesh import load_mesh
    from .optim import LBFGSOptions
    from .solve import solve

    out = _check_out(args.out, ".npz")
    device = _device(args.device)
    dtype = {"float64": torch.float64, "float32": torch.float32}[args.dtype]
    options = LBFGSOptions(
        history_size=args.history,
        max_iter=args.max_iter,
        max_eval=args.max_eval,
        tolerance_grad=args.tolerance_grad,
        tolerance_change=args.tolerance_change,
        line_search=args.line_search,
    )
    path = resolve_mesh_path(args.mesh)
    t0 = time.perf_counter()
    mesh = load_mesh(path)
    graph = build_graph(mesh, args.graph, dtype=dtype, device=device)
    seeds = range(args.seed, args.seed + args.batch)
    progress = not args.quiet and sys.stderr.isatty()
    res = solve(graph, args.method, args.init, seeds, options, chunk_size=args.chunk_size or "auto", progress=progress)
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
    atomic_write(out, lambda fh: np.savez_compressed(fh, **arrays))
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
    from .mesh import mesh_from_arrays
    from .shapes import SHAPES, generate_mesh, write_obj

    out = _check_out(args.out, ".obj")
    if args.name not in SHAPES:
        raise CLIError(f'unknown model "{args.name}", expected one of {", ".join(SHAPES)}')
    vertices, faces = generate_mesh(args.name, args.edge_length)
    mesh = mesh_from_arrays(vertices, faces, source=f"{args.name} (h={args.edge_length})")
    write_obj(out, mesh.vertices, mesh.faces)
    print(f"{args.name}: {mesh.n_vertices} vertices, {mesh.n_faces} triangles -> {out}")


def _cmd_info(args) -> None:
    from .graph import build_graph
    from .mesh import load_mesh

    mesh = load_mesh(resolve_mesh_path(args.mesh))
    print(f"{mesh.source}: {mesh.n_vertices} vertices, {mesh.n_faces} triangles ({int(mesh.flipped.sum())} re-oriented), size {mesh.size:.4g}")
    for kind in ("primal", "dual"):
        g = build_graph(mesh, kind)
        print(f"  {kind}: {g.n_nodes} nodes ({g.n_free} free), {g.n_edges} edges, {g.n_cycles} cycles, {g.n_holes} holes")


def main(argv=None) -> int:
    from .mesh import MeshError

    try:
        parser = _build_parser()
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        {"solve": _cmd_solve, "mesh": _cmd_mesh, "info": _cmd_info}[args.command](args)
        return 0
    except (CLIError, MeshError, ValueError, TypeError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
