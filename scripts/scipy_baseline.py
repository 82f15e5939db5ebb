"""SciPy L-BFGS-B seed by seed on a vectorised NumPy energy: the baseline a user would reach for.

    python scripts/scipy_baseline.py MESH [--graph primal|dual] [--seeds N] [--seed-offset S]

Same random starts as fftorch (``fftorch.initial_field(graph, "random", seeds)``), history 10
(``maxcor``), SciPy's default stopping rule (``ftol=2.2e-9``, ``gtol=1e-5``, ``maxls=20``) and the
same iteration limit as fftorch's default. The energy and gradient use ``np.sin`` per edge and two
``np.bincount`` scatters. Prints seeds per second for the whole process.
"""

from __future__ import annotations

import argparse
import sys
import time

T0 = time.perf_counter()

import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

import fftorch  # noqa: E402
from fftorch.cli import resolve_mesh_path  # noqa: E402


def numpy_objective(graph):
    """``(fun, grad)`` of the free angles, NumPy float64, for one seed."""
    i, j = graph.edge_index.cpu().numpy()
    free = graph.free_index.cpu().numpy()
    n = graph.n_nodes
    base = graph.boundary_angle.cpu().double().numpy().copy()

    def fg(x):
        theta = base.copy()
        theta[free] = x
        d4 = 4.0 * (theta[i] - theta[j])
        e = 4.0 * np.sum(np.sin(0.5 * d4) ** 2)
        ge = 8.0 * np.sin(d4)
        grad = np.bincount(i, ge, n) - np.bincount(j, ge, n)
        return e, grad[free]

    return fg


def run_scipy(graph, x0: np.ndarray, max_iter: int = 2000, history: int = 10):
    """Run L-BFGS-B on every row of ``x0``; returns (x [B, n], fun [B], nit [B], nfev [B])."""
    fg = numpy_objective(graph)
    out = []
    for row in x0:  # seed by seed: this is the baseline being measured
        r = scipy.optimize.minimize(fg, row, jac=True, method="L-BFGS-B", options=dict(maxcor=history, maxiter=max_iter, ftol=2.2e-9, gtol=1e-5))
        out.append((r.x, r.fun, r.nit, r.nfev))
    xs, fs, its, evs = zip(*out)
    return np.stack(xs), np.array(fs), np.array(its), np.array(evs)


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
