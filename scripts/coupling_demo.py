"""Stacking seeds in one torch.optim.LBFGS couples them: singularity counts, stacked vs per-seed.

    python scripts/coupling_demo.py [--mesh duck_coarse] [--seeds 32] [--graphs primal,dual]

Runs the same random starts (seeds 0..N-1) through (a) ONE torch.optim.LBFGS over the stacked
[N, n] parameter (``fftorch solve --method torch-lbfgs``) and (b) the batched L-BFGS with per-seed
state (``--method lbfgs``), with the same settings, and prints the distribution of singularity
counts, iterations and energies of each.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time

import fftorch
from fftorch.data import resolve_mesh_path


def histogram(values) -> str:
    return ", ".join(f"{k}: {v}" for k, v in sorted(collections.Counter(values).items()))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mesh", default="duck_coarse")
    p.add_argument("--seeds", type=int, default=32)
    p.add_argument("--graphs", default="primal,dual")
    args = p.parse_args(argv)
    mesh = fftorch.load_mesh(resolve_mesh_path(args.mesh))
    seeds = range(args.seeds)
    print(f"{mesh.source}, seeds 0..{args.seeds - 1}, default LBFGSOptions {fftorch.LBFGSOptions()}\n")
    print("| graph | run | singularity counts (count: seeds) | mean | iterations (min-max) | mean energy | seeds whose count differs | seconds |")
    print("|---|---|---|---|---|---|---|---|")
    for kind in args.graphs.split(","):
        graph = fftorch.build_graph(mesh, kind)
        runs = {}
        for method, label in (("lbfgs", "per-seed (batched)"), ("torch-lbfgs", "stacked torch.optim.LBFGS")):
            t = time.perf_counter()
            r = runs[method] = fftorch.solve(graph, method, "random", seeds)
            dt = time.perf_counter() - t
            c = r.singularities.count.tolist()
            it = r.iterations.tolist()
            differs = int((r.singularities.count != runs["lbfgs"].singularities.count).sum())
            print(
                f"| {kind} | {label} | {histogram(c)} | {sum(c) / len(c):.2f} | {min(it)}-{max(it)} | "
                f"{r.energy.mean().item():.2f} | {differs} | {dt:.1f} |"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
