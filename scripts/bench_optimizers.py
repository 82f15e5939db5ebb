"""The torch path's other optimisers (Adam, smoothing, Newton, SciPy's L-BFGS-B) against their
previous kernels, side by side in one run, the column gathers behind the difference, and Adam,
smoothing and Newton on the native backend against the torch path.

    python scripts/bench_optimizers.py [--section columns,solvers,layout,native] [--mesh duck_coarse]
        [--seeds 32] [--repeats 3] [--baseline REV]

``columns``: one column gather ``x[:, index]`` and one column write ``x[:, index] = v`` of the
shapes a smoothing sweep or an edge energy makes, by advanced indexing, ``index_select``,
``torch.gather`` (:func:`fftorch._rows.take_columns`) and ``scatter_``
(:func:`fftorch._rows.put_columns`), in microseconds.

``solvers``: Newton and SciPy's L-BFGS-B from the same random starts (default parameters but a
shorter budget for Newton, so that the table takes a minute), on both graphs of ``--mesh`` (the
``optimizers`` study's sizes), in two variants:

* ``indexing``: every column gather and write by advanced indexing, as before
  :mod:`fftorch._rows`' column helpers, put back for the run;
* ``current``: the package as it is (``torch.gather`` / ``scatter_``).

``layout``: Adam and smoothing, whose state is now node-major (``[n, W]``: Adam's node-major
gradient, smoothing's class blocks of rows and CSR sums), against their own modules at the git
revision ``--baseline`` (default ``fda361c``, the last with the row-per-seed layout), loaded from
``git show`` into the current package for the run, the same budgets.

``native``: Adam, smoothing and Newton with their default parameters (the full runs the
``optimizers`` study makes), on the torch path (``SOLVERS[name].fn``) and on the native C backend
(``SOLVERS[name].native``), alternating; their agreement is shown instead of a bitwise check (the
two differ by rounding): the seeds with the same status and step count, with the same singularity
count, the largest angle difference and the largest relative energy difference.

The variants of ``solvers`` and ``layout`` give bitwise the same results (checked here). Shown: microseconds per energy
evaluation (per sweep for smoothing; Newton's include its CG Hessian products), the best of
``--repeats`` runs that alternate between the variants, and their ratio. Float64, the CPU's threads
as torch sets them.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import subprocess
import sys
import time
from pathlib import Path

import torch

import fftorch
from fftorch.data import resolve_mesh_path
from fftorch.solvers.objective import field_objective
from fftorch.solvers.registry import SOLVERS
from bench_objective import best_ms

#: Each optimiser's shorter budget for the tables (its parameters; the rest are the defaults).
BUDGETS = {"adam": {"iters": 300}, "smooth": {"iters": 300}, "newton": {"max_iter": 8}, "scipy-lbfgsb": {}}
#: The optimisers of each comparing section.
SECTION_SOLVERS = {"solvers": ("newton", "scipy-lbfgsb"), "layout": ("adam", "smooth")}
#: Modules whose column gathers and writes :func:`indexing` puts back to advanced indexing.
MODULES = ("fftorch.energy", "fftorch.solvers.objective", "fftorch.solvers.newton", "fftorch.topology")
ROOT = Path(__file__).resolve().parent.parent


def best_us(fn, repeats: int) -> float:
    return 1e3 * best_ms(fn, repeats, inner=50)


def section_columns(args) -> None:
    print("| rows x columns | gathered | x[:, index] us | index_select us | gather us | indexing / gather | written | x[:, index] = v us | scatter_ us | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    gen = torch.Generator().manual_seed(0)
    for rows, n, m, k in ((32, 1631, 1926, 642), (32, 815, 1213, 204), (1, 2506, 7400, 600), (128, 5013, 14500, 1700)):
        x = torch.rand(rows, n, dtype=torch.float64, generator=gen)
        index = torch.randint(0, n, (m,), generator=gen)
        cols = torch.randperm(n, generator=gen)[:k]
        v = torch.rand(rows, k, dtype=torch.float64, generator=gen)
        ex, ec = index.expand(rows, -1), cols.expand(rows, -1)
        assert torch.equal(x[:, index], torch.gather(x, 1, ex))

        def put_index():
            x[:, cols] = v

        t = {"index": [], "select": [], "gather": [], "put": [], "scatter": []}
        for _ in range(args.repeats):
            t["index"].append(best_us(lambda: x[:, index], 1))
            t["select"].append(best_us(lambda: x.index_select(1, index), 1))
            t["gather"].append(best_us(lambda: torch.gather(x, 1, ex), 1))
            t["put"].append(best_us(put_index, 1))
            t["scatter"].append(best_us(lambda: x.scatter_(1, ec, v), 1))
        b = {key: min(val) for key, val in t.items()}
        print(
            f"| {rows} x {n} | {m} | {b['index']:.1f} | {b['select']:.1f} | {b['gather']:.1f} | {b['index'] / b['gather']:.1f} | "
            f"{k} | {b['put']:.1f} | {b['scatter']:.1f} | {b['put'] / b['scatter']:.1f} |"
        )


def _take(x, index):
    return x[:, index]


def _put(x, index, values):
    x[:, index] = values
    return x


@contextlib.contextmanager
def indexing():
    """Advanced indexing for every column gather and write (restored on exit)."""
    import importlib

    saved = []
    for name in MODULES:
        module = importlib.import_module(name)
        for attr, fn in (("take_columns", _take), ("put_columns", _put)):
            if hasattr(module, attr):
                saved.append((module, attr, getattr(module, attr)))
                setattr(module, attr, fn)
    try:
        yield
    finally:
        for module, attr, fn in saved:
            setattr(module, attr, fn)


def revision_solver(name: str, rev: str):
    """The solver function ``name`` from its module ``fftorch/solvers/{name}.py`` at git revision
    ``rev`` (``git show``), run against the current package."""
    try:
        source = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:fftorch/solvers/{name}.py"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        sys.exit(f"bench_optimizers.py: cannot read fftorch/solvers/{name}.py at {rev} (a git clone is needed): {e}")
    spec = importlib.util.spec_from_loader(f"baseline_{name}", loader=None)
    module = importlib.util.module_from_spec(spec)
    exec(compile(source, f"{rev}:fftorch/solvers/{name}.py", "exec"), module.__dict__)
    return getattr(module, name)


def section_compare(args, section: str) -> None:
    mesh = fftorch.load_mesh(resolve_mesh_path(args.mesh))
    before = "indexing" if section == "solvers" else args.baseline
    print(f"{args.mesh}, {args.seeds} seeds, float64, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print(f"| graph | free nodes | optimiser | budget | evaluations | {before} us per evaluation | current us per evaluation | {before} / current | same result |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind in ("primal", "dual"):
        g = fftorch.build_graph(mesh, kind)
        x0 = fftorch.initial_field(g, "random", range(args.seeds))[:, g.free_index]
        for name in SECTION_SOLVERS[section]:
            params = BUDGETS[name]
            fn = SOLVERS[name].fn
            old = fn if section == "solvers" else revision_solver(name, args.baseline)
            best, results = {}, {}
            for _ in range(args.repeats):  # alternate the variants
                for variant, run in (("before", old), ("current", fn)):
                    with indexing() if variant == "before" and section == "solvers" else contextlib.nullcontext():
                        t = time.perf_counter()
                        results[variant] = r = run(g, x0, None, **params)
                        dt = time.perf_counter() - t
                    best[variant] = min(best.get(variant, float("inf")), dt)
            a, b = results["before"], results["current"]
            evals = int(b.nfev.sum())
            same = all(torch.equal(getattr(a, k), getattr(b, k)) for k in ("x", "fun", "grad_norm", "nit", "nfev", "status"))
            us = {v: 1e6 * best[v] / evals for v in best}
            budget = ", ".join(f"{k}={v}" for k, v in params.items()) or "defaults"
            print(f"| {kind} | {g.n_free} | {name} | {budget} | {evals} | {us['before']:.1f} | {us['current']:.1f} | {us['before'] / us['current']:.2f} | {'bitwise' if same else 'NO'} |")


def section_native(args) -> None:
    mesh = fftorch.load_mesh(resolve_mesh_path(args.mesh))
    print(f"{args.mesh}, {args.seeds} seeds, default parameters, float64, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print("| graph | free nodes | optimiser | evaluations | torch path s (us per evaluation) | native s (us per evaluation) | torch / native | same status and steps | same singularity count | max angle difference | max relative energy difference |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for kind in ("primal", "dual"):
        g = fftorch.build_graph(mesh, kind)
        x0 = fftorch.initial_field(g, "random", range(args.seeds))[:, g.free_index]
        _, to_full = field_objective(g)
        for name in ("adam", "smooth", "newton"):
            best, results = {}, {}
            for _ in range(args.repeats):  # alternate the backends
                for variant, run in (("torch", SOLVERS[name].fn), ("native", SOLVERS[name].native)):
                    t = time.perf_counter()
                    results[variant] = run(g, x0, None)
                    best[variant] = min(best.get(variant, float("inf")), time.perf_counter() - t)
            a, b = results["torch"], results["native"]
            same = int(((a.status == b.status) & (a.nit == b.nit)).sum())
            us = {v: 1e6 * best[v] / int(results[v].nfev.sum()) for v in best}
            cells = [f"{best[v]:.2f} ({us[v]:.1f})" for v in ("torch", "native")]
            de = float(((a.fun - b.fun).abs() / a.fun).max())
            topo = int((fftorch.singularities(to_full(a.x), g).count == fftorch.singularities(to_full(b.x), g).count).sum())
            print(f"| {kind} | {g.n_free} | {name} | {int(b.nfev.sum())} | {cells[0]} | {cells[1]} | {best['torch'] / best['native']:.2f} | {same} of {args.seeds} | {topo} of {args.seeds} | {float((a.x - b.x).abs().max()):.1e} | {de:.1e} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--section", default="columns,solvers,layout,native")
    ap.add_argument("--mesh", default="duck_coarse")
    ap.add_argument("--seeds", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", default="fda361c", help="git revision of the layout section's baseline (default fda361c)")
    args = ap.parse_args()
    sections = args.section.split(",")
    unknown = [s for s in sections if s not in ("columns", "solvers", "layout", "native")]
    if unknown:
        ap.error(f"unknown section {unknown[0]!r} (columns, solvers, layout, native)")
    for section in sections:
        if section == "columns":
            section_columns(args)
        elif section == "native":
            section_native(args)
        else:
            section_compare(args, section)
        print()


if __name__ == "__main__":
    main()
