"""SciPy L-BFGS-B seed by seed on a vectorised NumPy energy: the baseline a user would reach for.

    python scripts/scipy_baseline.py MESH [--graph primal|dual] [--seeds N] [--seed-offset S]

Same random starts as fftorch (``fftorch.initial_field(graph, "random", seeds)``), history 10
(``maxcor``), SciPy's default stopping rule (``ftol=2.2e-9``, ``gtol=1e-5``, ``maxls=20``) and the
same iteration limit as fftorch's default. The energy and gradient use ``np.sin`` per edge and two
``np.bincount`` scatters (both in :mod:`fftorch.solvers.scipy_lbfgsb`). Prints seeds per second for the whole
process.
"""

from __future__ import annotations

import argparse
import sys
import time

T0 = time.perf_counter()

import numpy as np  # noqa: E402

import fftorch  # noqa: E402
from fftorch.data import resolve_mesh_path  # noqa: E402
from fftorch.solvers.scipy_lbfgsb import numpy_objective, scipy_lbfgsb_runs  # noqa: E402,F401  (numpy_objective: re-exported for scripts/bench_lbfgs.py)


def run_scipy(graph, x0: np.ndarray, max_iter: int = 2000, history: int = 10):
    """Run L-BFGS-B on every row of ``x0``; returns (x [B, n], fun [B], nit [B], nfev [B])."""
    runs = scipy_lbfgsb_runs(graph, x0, history=history, max_iter=max_iter)  # seed by seed
    return np.stack([r.x for r in runs]), np.array([r.fun for r in runs]), np.array([r.nit for r in runs]), np.array([r.nfev for r in runs])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mesh")
    p.add_argument("--graph", default="primal", choices=("primal", "dual"))
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--seed-offset", type=int, default=0)
    args = p.parse_args(argv)
    graph = fftorch.build_graph(fftorch.load_mesh(resolve_mesh_path(args.mesh)), args.graph)
    seeds = range(args.seed_offset, args.seed_offset + args.seeds)
    x0 = fftorch.initial_field(graph, "random", seeds)[:, graph.free_index].numpy()
    t = time.perf_counter()
    _, fun, nit, nfev = run_scipy(graph, x0)
    solve = time.perf_counter() - t
    total = time.perf_counter() - T0
    print(f"scipy L-BFGS-B: {args.seeds} seeds, solve {solve:.2f} s, process {total:.2f} s, {args.seeds / total:.2f} seeds/s (process), "
          f"mean nit {nit.mean():.0f}, mean nfev {nfev.mean():.0f}, mean energy {fun.mean():.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
