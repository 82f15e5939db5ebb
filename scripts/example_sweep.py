"""A seed sweep written against the library, the way a user would write their own.

    python scripts/example_sweep.py [--seeds 128] [--out results/example_sweep]

Runs L-BFGS from random starts and the dedicated solver on the duck of ../shared/meshes (or the
shipped duck_coarse when that folder is absent), both graphs, then prints, per graph, the
histogram of singularity counts, the mean with its 95% bootstrap interval and the share of seeds
that reach the dedicated solution's count. Rerunning it resumes where it stopped.
"""

import argparse
from pathlib import Path

from fftorch.experiments.stats import summarize
from fftorch.experiments.sweep import SweepConfig, read_rows, sweep

ROOT = Path(__file__).resolve().parents[1]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=128)
    p.add_argument("--out", default=str(ROOT / "results" / "example_sweep"))
    args = p.parse_args()

    duck = ROOT.parent / "shared" / "meshes" / "duck.obj"
    mesh = duck if duck.exists() else ROOT / "meshes" / "duck_coarse.obj"
    config = SweepConfig(meshes=[mesh], graphs=("primal", "dual"), runs=("dedicated", "lbfgs:random"), seeds=args.seeds)
    for _ in sweep(config, args.out, batch=64, progress=True):
        pass  # rows are written to OUT/runs.csv as batches finish; they are also yielded here

    summary = summarize(read_rows(args.out))
    for g in summary["groups"]:
        if g["method"] == "dedicated":
            continue
        lo, hi = g["ci_mean"]
        print(
            f"{g['mesh']} {g['graph']:6s} {g['run']}: {g['n']} seeds, singularities mean {g['mean']:.2f} [{lo:.2f}, {hi:.2f}], "
            f"dedicated {g['dedicated_count']}, reached by {100 * g['share_dedicated']:.0f}%"
        )
        print("   histogram: " + "  ".join(f"{c}:{n}" for c, n in g["histogram"].items()))


if __name__ == "__main__":
    main()
