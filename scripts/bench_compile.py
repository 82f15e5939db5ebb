"""torch.compile on the torch path's L-BFGS direction: what it gains, what it costs, and whether its
results stay bitwise independent of the batch (issue 13's "torch.compile where it pays").

    python scripts/bench_compile.py [--n 2506] [--rows 40] [--history 10] [--repeat 20]

The function compiled is the package's own direction (`fftorch.solvers.lbfgs`: `pair_dots`, the
`m x m` algebra of `compact_direction` and `combine`, what every iteration runs) on random pairs
with `y.s > 0`, per-row counts and spare slots, of the size of the 2.7k-vertex duck's primal graph,
float64. For each mode (eager; compiled with static shapes; compiled with dynamic shapes):

- the first call's time (tracing and code generation; the inductor cache lives in a fresh
  temporary folder, so it is a cold compile, and a second process with a warm cache is shown too);
- us per row of one call, best of --repeat;
- the largest difference to eager (relative to the largest value);
- whether row 0 is bitwise the same computed with 1, 2, 3, 7 and --rows rows (one shape each),
  with the machine's threads and with one thread.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import torch

from fftorch.solvers._common import padded
from fftorch.solvers.lbfgs import combine, compact_direction, pair_dots


def problem(rows: int, n: int, m: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    k1, n_pad = m + 1, padded(n, 8)
    s = torch.randn(rows, k1, n, generator=gen, dtype=torch.float64) / n**0.5
    y = s + 0.1 * torch.randn(rows, k1, n, generator=gen, dtype=torch.float64) / n**0.5  # y.s > 0
    hist = torch.zeros(rows, 2 * k1, n_pad, dtype=torch.float64)
    hist[:, :k1, :n], hist[:, k1:, :n] = s, y
    g = torch.randn(rows, n, generator=gen, dtype=torch.float64)
    pair = torch.zeros(rows, 2, n_pad, dtype=torch.float64)
    pair[:, 0, :n], pair[:, 1, :n] = y[:, 0], g
    sy, yy = s @ y.mT, y @ y.mT
    count = torch.randint(1, m + 1, (rows,), generator=gen)
    head = torch.randint(0, k1, (rows,), generator=gen)
    gamma = torch.rand(rows, generator=gen, dtype=torch.float64) + 0.5
    return g, hist, pair, sy, yy, count, head, gamma


def direction(g, hist, pair, sy, yy, count, head, gamma):
    dots = pair_dots(pair, hist)
    coef, c_g = compact_direction(sy, yy, dots[:, 1], count, head, gamma, sy.shape[1] - 1)
    return combine(hist, coef, c_g, g)


def rows_of(args, k):
    return tuple(a[:k].clone() for a in args)


def measure(fn, args, repeat: int):
    t = time.perf_counter()
    out = fn(*args)
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn(*args)
        best = min(best, time.perf_counter() - t)
    return first, best, out


def independent(fn, args, sizes, threads):
    """Whether row 0 has the same bits computed with each number of rows in ``sizes``."""
    saved = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        rows = [fn(*rows_of(args, k))[0] for k in sizes]
        return all(torch.equal(r, rows[-1]) for r in rows)
    finally:
        torch.set_num_threads(saved)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=2506)
    ap.add_argument("--rows", type=int, default=40)
    ap.add_argument("--history", type=int, default=10)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--mode", help=argparse.SUPPRESS)  # one mode, in a child process
    args = ap.parse_args()
    if args.mode is None:
        cache = tempfile.mkdtemp(prefix="fftorch-inductor-")
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; direction, m = {args.history}, {args.rows} rows x {args.n}, float64")
        print("| mode | first call s | us per row | max rel. difference to eager | row 0 bitwise the same with 1, 2, 3, 7 and all rows (all threads / one thread) |")
        print("|---|---|---|---|---|")
        for mode, label in (("eager", "eager"), ("static", "compiled, static shapes (cold cache)"), ("static", "compiled, static shapes (warm cache)"), ("dynamic", "compiled, dynamic shapes (cold cache)")):
            env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=cache if "warm" in label else tempfile.mkdtemp(prefix="fftorch-inductor-"))
            cmd = [sys.executable, __file__, "--mode", mode, "--n", str(args.n), "--rows", str(args.rows), "--history", str(args.history), "--repeat", str(args.repeat)]
            if "static" in label and "cold" in label:
                env["TORCHINDUCTOR_CACHE_DIR"] = cache  # fills the cache the warm row reads
            out = subprocess.run(cmd, env=env, capture_output=True, text=True)
            line = out.stdout.strip().splitlines()[-1] if out.returncode == 0 and out.stdout.strip() else f"failed: {out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.returncode}"
            print(f"| {label} | {line} |")
        return
    data = problem(args.rows, args.n, args.history)
    ref_first, ref_best, ref = measure(direction, data, args.repeat)
    if args.mode == "eager":
        fn, first, best, out = direction, ref_first, ref_best, ref
    else:
        fn = torch.compile(direction, dynamic=args.mode == "dynamic")
        first, best, out = measure(fn, data, args.repeat)
    diff = float((out - ref).abs().max() / ref.abs().max())
    sizes = (1, 2, 3, 7, args.rows)
    both = f"{'yes' if independent(fn, data, sizes, torch.get_num_threads()) else 'no'} / {'yes' if independent(fn, data, sizes, 1) else 'no'}"
    print(f"{first:.2f} | {1e6 * best / args.rows:.1f} | {diff:.1e} | {both}")


if __name__ == "__main__":
    main()
