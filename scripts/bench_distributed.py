"""One sweep, three ways, side by side: 1 process (torch threads = cores), 1 process with 1 thread,
and torchrun with K processes (1 thread each, torchrun's default).

    python scripts/bench_distributed.py [--nproc 2] [--seeds 64] [--meshes rocker_coarse,duck_coarse]

Every variant writes to a fresh folder under a temporary directory; the rows are checked equal
across variants (timings aside). Prints wall times (whole processes, imports included) and
throughput ratios. On a 2-core CPU expect little or no gain from 2 processes: one process
already uses both cores through PyTorch's threads.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fftorch.experiments.sweep import COLUMNS, read_rows  # noqa: E402


def run(cmd, env):
    t = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if p.returncode:
        sys.exit(f"failed: {' '.join(cmd)}\n{p.stderr}")
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nproc", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=64)
    ap.add_argument("--meshes", default="rocker_coarse,duck_coarse")
    ap.add_argument("--runs", default="lbfgs:random")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    sweep_args = ["sweep", *args.meshes.split(","), "--runs", args.runs, "--seeds", str(args.seeds), "--batch", "64", "--quiet", "--device", args.device]
    cores = os.cpu_count()
    with tempfile.TemporaryDirectory() as tmp:
        variants = [
            (f"1 process, {cores} threads", [sys.executable, "-m", "fftorch", *sweep_args], {}),
            ("1 process, 1 thread", [sys.executable, "-m", "fftorch", *sweep_args], {"OMP_NUM_THREADS": "1"}),
            (
                f"torchrun {args.nproc} processes, 1 thread each",
                [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={args.nproc}", "-m", "fftorch", *sweep_args],
                {},
            ),
        ]
        times, rows = [], []
        for k, (name, cmd, extra) in enumerate(variants):
            out = os.path.join(tmp, f"v{k}")
            times.append(run(cmd + ["--out", out], dict(os.environ, **extra)))
            rows.append([tuple(r[c] for c in COLUMNS if c != "seconds") for r in read_rows(out)])
        same = all(r == rows[0] for r in rows)
    n = len(rows[0])
    print(f"{n} rows ({args.meshes}; both graphs; {args.runs}; {args.seeds} seeds); rows identical across variants: {same}")
    print("| variant | wall s | rows/s | vs 1 process |")
    print("|---|---|---|---|")
    for (name, _, _), t in zip(variants, times):
        print(f"| {name} | {t:.1f} | {n / t:.2f} | {times[0] / t:.2f} |")


if __name__ == "__main__":
    main()
