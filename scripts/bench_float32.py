"""float32 against float64 fields and history on the torch path: the same topology distribution?
and what float32 gains. Both dtypes from the same seeds, side by side in one run.

    python scripts/bench_float32.py [--mesh duck_coarse] [--seeds 256]

For each graph: L-BFGS (backend torch, default options: in float32 most seeds stop with
``line_search_failed`` once the energy's rounding hides further decrease) from seeds 0..N-1 in
each dtype; the mean singularity count with its bootstrap
interval, the paired difference float32 - float64 seed by seed (BCa interval, and a TOST within
0.5 singularities), the share of seeds ending with the same count, and the wall times.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import fftorch
from fftorch.experiments.stats import bootstrap_mean_ci, paired_diff_ci, tost


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mesh", default="duck_coarse")
    ap.add_argument("--seeds", type=int, default=256)
    args = ap.parse_args()
    mesh = fftorch.load_mesh(args.mesh)
    print(f"{args.mesh}, {args.seeds} seeds, backend torch, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print("| graph | float64 mean [CI] | float32 mean [CI] | float32 - float64, paired [BCa CI] | TOST 0.5 p | same count | float64 s | float32 s | speed-up |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind in ("primal", "dual"):
        g = fftorch.build_graph(mesh, kind)
        counts, secs = {}, {}
        for dtype in (torch.float64, torch.float32):
            gd = g.to(dtype=dtype)
            t = time.perf_counter()
            r = fftorch.solve(gd, "lbfgs", "random", seeds=range(args.seeds), backend="torch")
            secs[dtype] = time.perf_counter() - t
            counts[dtype] = r.singularities.count.numpy().astype(float)
        a, b = counts[torch.float64], counts[torch.float32]
        ca, cb = bootstrap_mean_ci(np.sort(a)), bootstrap_mean_ci(np.sort(b))
        d = paired_diff_ci(b, a)
        eq = tost(b, a, 0.5)
        print(
            f"| {kind} | {a.mean():.2f} [{ca[0]:.2f}, {ca[1]:.2f}] | {b.mean():.2f} [{cb[0]:.2f}, {cb[1]:.2f}] | "
            f"{d['diff']:+.2f} [{d['ci'][0]:+.2f}, {d['ci'][1]:+.2f}] | {eq['p']:.2g} | {100 * np.mean(a == b):.0f}% | "
            f"{secs[torch.float64]:.1f} | {secs[torch.float32]:.1f} | {secs[torch.float64] / secs[torch.float32]:.2f} |"
        )


if __name__ == "__main__":
    main()
