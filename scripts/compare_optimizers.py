"""Every optimiser of fftorch.solvers.registry on one mesh, both graphs, from the same random starts.

    python scripts/compare_optimizers.py [MESH] [--seeds N] [--graphs primal,dual] [--run NAME[:k=v,...] ...] [--threads T]

Prints one Markdown row per (graph, run): mean and median final energy, mean singularity count,
iterations (min-max), mean evaluations, statuses, largest final ``max |grad|`` and seconds. The
defaults of the solvers (``fftorch.solvers.registry.SOLVERS[name].defaults``) were chosen with it (issue 6), as

    OPENBLAS_NUM_THREADS=1 python scripts/compare_optimizers.py --threads 1

(SciPy's L-BFGS-B calls OpenBLAS, whose threads can fight torch's: on the shared 2-core machine
the same SciPy runs took 0.3 s or 5-12 s without ``OPENBLAS_NUM_THREADS=1``.)
"""

from __future__ import annotations

import argparse
import ast
import collections
import sys
import time
from pathlib import Path

import torch

import fftorch
from fftorch.data import resolve_mesh_path
from fftorch.solvers.objective import field_objective
from fftorch.solvers.registry import SOLVERS

HERE = Path(__file__).resolve().parent
#: the seeded optimisers compared by default (the registry's others: torch-lbfgs couples the seeds,
#: torch-lbfgs-seedwise is the reference of lbfgs, dedicated takes no start)
OPTIMIZERS = ["lbfgs", "gd", "adam", "smooth", "newton", "scipy-lbfgsb"]
DEFAULT_MESH = HERE.parent.parent / "shared" / "meshes" / "duck.obj"


def parse_run(text: str):
    """``"newton:cg_iter=10,max_iter=50"`` -> ("newton", {"cg_iter": 10, "max_iter": 50})."""
    name, _, rest = text.partition(":")
    params = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        try:
            params[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            params[key] = value
    return name, params


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mesh", nargs="?", default=str(DEFAULT_MESH))
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--graphs", default="primal,dual")
    p.add_argument("--run", action="append", help="NAME[:key=value,...] (default: every optimiser with its defaults)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    runs = [parse_run(r) for r in (args.run or list(OPTIMIZERS))]
    mesh = fftorch.load_mesh(resolve_mesh_path(args.mesh))
    print("| graph | run | mean energy | median energy | mean singularities | iterations | mean nfev | statuses | max grad | seconds |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for kind in args.graphs.split(","):
        graph = fftorch.build_graph(mesh, kind)
        _, to_full = field_objective(graph)
        x0 = fftorch.initial_field(graph, "random", range(args.seeds))[:, graph.free_index]
        for name, params in runs:
            t = time.perf_counter()
            r = SOLVERS[name].fn(graph, x0, None, **params)
            seconds = time.perf_counter() - t
            count = fftorch.singularities(to_full(r.x), graph).count.double().mean().item()
            statuses = ", ".join(f"{k}: {v}" for k, v in sorted(collections.Counter(r.status_names()).items()))
            label = name + (":" + ",".join(f"{k}={v}" for k, v in params.items()) if params else "")
            print(
                f"| {kind} | {label} | {r.fun.mean():.2f} | {r.fun.median():.2f} | {count:.2f} | {int(r.nit.min())}-{int(r.nit.max())} | "
                f"{r.nfev.double().mean():.0f} | {statuses} | {r.grad_norm.max():.1e} | {seconds:.2f} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
