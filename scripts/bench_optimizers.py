"""The torch path's other optimisers (Adam, smoothing, Newton, SciPy's L-BFGS-B) against their
previous kernels, side by side in one run, and the column gathers behind the difference.

    python scripts/bench_optimizers.py [--section columns,solvers] [--mesh duck_coarse] [--seeds 32] [--repeats 3]

``columns``: one column gather ``x[:, index]`` and one column write ``x[:, index] = v`` of the
shapes a smoothing sweep or an edge energy makes, by advanced indexing, ``index_select``,
``torch.gather`` (:func:`fftorch._rows.take_columns`) and ``scatter_``
(:func:`fftorch._rows.put_columns`), in microseconds.

``solvers``: each optimiser from the same random starts (default parameters but a shorter budget,
so that the table takes a minute), on both graphs of ``--mesh`` (the ``optimizers`` study's
sizes), in two variants:

* ``indexing``: the kernels before issue 13's last change, put back for the run: every column
  gather and write by advanced indexing, and Adam on the edge (``"gather"``) objective with the
  energy evaluated at every step;
* ``current``: the package as it is (``torch.gather`` / ``scatter_``; Adam on the per-node form,
  its gradient alone at each step).

Both variants give the same results (bitwise except Adam's, whose objective differs in rounding;
checked here). Shown: microseconds per energy evaluation (per sweep for smoothing), the best of
``--repeats`` runs that alternate between the variants, and their ratio. Float64, the CPU's threads
as torch sets them.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch

import fftorch
from fftorch.data import resolve_mesh_path
from fftorch.solvers.registry import SOLVERS
from bench_objective import best_ms

#: Each optimiser's shorter budget for the table (its parameters; the rest are the defaults).
BUDGETS = {"adam": {"iters": 300}, "smooth": {"iters": 300}, "newton": {"max_iter": 8}, "scipy-lbfgsb": {}}
#: Modules whose column gathers and writes :func:`indexing` puts back to advanced indexing.
MODULES = ("fftorch.energy", "fftorch.solvers.objective", "fftorch.solvers.smooth", "fftorch.solvers.newton", "fftorch.topology")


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
    """The previous kernels: advanced indexing for every column gather and write, Adam on the
    edge objective with its energy at every step (restored on exit)."""
    import importlib

    saved = []
    for name in MODULES:
        module = importlib.import_module(name)
        for attr, fn in (("take_columns", _take), ("put_columns", _put)):
            if hasattr(module, attr):
                saved.append((module, attr, getattr(module, attr)))
                setattr(module, attr, fn)
    adam = importlib.import_module("fftorch.solvers.adam")
    per_node = adam.field_objective

    def edge_objective(graph, form):  # the edge form, energy and gradient at every step, as before
        objective, to_full = per_node(graph, "gather")
        objective.gradient = lambda x: objective(x)[1]
        return objective, to_full

    saved.append((adam, "field_objective", per_node))
    adam.field_objective = edge_objective
    try:
        yield
    finally:
        for module, attr, fn in reversed(saved):
            setattr(module, attr, fn)


def section_solvers(args) -> None:
    mesh = fftorch.load_mesh(resolve_mesh_path(args.mesh))
    print(f"{args.mesh}, {args.seeds} seeds, float64, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print("| graph | free nodes | optimiser | budget | evaluations | indexing us per evaluation | current us per evaluation | indexing / current | same result |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind in ("primal", "dual"):
        g = fftorch.build_graph(mesh, kind)
        x0 = fftorch.initial_field(g, "random", range(args.seeds))[:, g.free_index]
        for name, params in BUDGETS.items():
            fn = SOLVERS[name].fn
            best, results = {}, {}
            for _ in range(args.repeats):  # alternate the variants
                for variant in ("indexing", "current"):
                    with indexing() if variant == "indexing" else contextlib.nullcontext():
                        t = time.perf_counter()
                        results[variant] = r = fn(g, x0, None, **params)
                        dt = time.perf_counter() - t
                    best[variant] = min(best.get(variant, float("inf")), dt)
            a, b = results["indexing"], results["current"]
            evals = int(b.nfev.sum())
            if name == "adam":
                same = f"x within {float((a.x - b.x).abs().max()):.1e}"
            else:
                same = "bitwise" if torch.equal(a.x, b.x) and torch.equal(a.fun, b.fun) and torch.equal(a.nfev, b.nfev) else "NO"
            us = {v: 1e6 * best[v] / evals for v in best}
            budget = ", ".join(f"{k}={v}" for k, v in params.items()) or "defaults"
            print(f"| {kind} | {g.n_free} | {name} | {budget} | {evals} | {us['indexing']:.1f} | {us['current']:.1f} | {us['indexing'] / us['current']:.2f} | {same} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--section", default="columns,solvers")
    ap.add_argument("--mesh", default="duck_coarse")
    ap.add_argument("--seeds", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    for section in args.section.split(","):
        {"columns": section_columns, "solvers": section_solvers}[section](args)
        print()


if __name__ == "__main__":
    main()
