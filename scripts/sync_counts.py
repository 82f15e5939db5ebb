"""Host syncs and ATen ops per iteration of each torch-path optimiser (issue 13's GPU-readiness
measure), counted on the CPU with fftorch.solvers._sync.OpCounter.

    python scripts/sync_counts.py [--mesh duck_coarse] [--graph dual] [--batches 4,16]

The torch path throughout (backend torch: the native backend would run lbfgs, gd, adam, smooth and
newton on the CPU; the CPU's compacted schedule and
the fixed-shape one a GPU runs, `schedule="masked"`). A solver is GPU-ready by this measure when it makes at most one sync per iteration and its ops
per iteration do not grow with B. Iterations are the largest per-seed count (the loop's length).
"""

from __future__ import annotations

import argparse

import fftorch
from fftorch.solvers._sync import OpCounter
from fftorch.solvers.base import LBFGSOptions

SOLVERS = (
    ("lbfgs", {}),
    ("lbfgs", {"schedule": "masked"}),
    ("gd", {}),
    ("gd", {"schedule": "masked"}),
    ("adam", {"iters": 200}),
    ("smooth", {"iters": 200}),
    ("newton", {"max_iter": 20}),
    ("newton", {"max_iter": 20, "schedule": "masked"}),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mesh", default="duck_coarse")
    ap.add_argument("--graph", default="dual", choices=("primal", "dual"))
    ap.add_argument("--batches", default="4,16")
    args = ap.parse_args()
    batches = [int(b) for b in args.batches.split(",")]
    g = fftorch.build_graph(fftorch.load_mesh(args.mesh), args.graph)
    print(f"{args.mesh} {args.graph}: {g.n_nodes} nodes; L-BFGS paths max_iter 30")
    print("| solver | B | iterations | syncs/iteration | ATen ops/iteration | most frequent syncs |")
    print("|---|---|---|---|---|---|")
    for name, params in SOLVERS:
        for b in batches:
            with OpCounter() as c:
                r = fftorch.solve(g, name, "random", seeds=range(b), options=LBFGSOptions(max_iter=30), backend="torch", **params)
            it = max(int(r.iterations.max()), 1)
            top = ", ".join(f"{k} {v}" for k, v in c.syncs.most_common(3))
            label = f"{name} ({params['schedule']})" if "schedule" in params else name
            print(f"| {label} | {b} | {it} | {c.n_syncs / it:.1f} | {c.n_ops / it:.0f} | {top} |")


if __name__ == "__main__":
    main()
