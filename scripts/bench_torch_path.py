"""Where a torch-path L-BFGS iteration goes: energy, direction, line search, bookkeeping, and the
bytes it moves against the machine's memory bandwidth.

    python scripts/bench_torch_path.py [--vertices 2700] [--seeds 256] [--max-iter 50]

Mesh: the duck outline generated with about --vertices vertices (cached in results/bench_torch/),
both graphs. The batched L-BFGS of the torch path (`fftorch.solve(..., "lbfgs", backend="torch")`,
default options but --max-iter, the default working set) from seeds 0..B-1, float64. Times come
from wrapping the objective (energy and gradient), the direction update (pair update and compact
direction) and the line search (less the objective calls inside it); bookkeeping is the rest.
Bytes are those of every ATen op's tensor inputs and outputs (fftorch.solvers._sync.OpCounter), a
second run; bandwidth is that of a large tensor copy (read + write), the best of 5.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

import fftorch
from fftorch.solvers import lbfgs as lbfgs_module
from fftorch.solvers._sync import OpCounter
from _duck import duck_mesh

CACHE = Path("results/bench_torch")


def bandwidth() -> float:
    """Bytes per second of a 256 MiB float64 copy (read + write), best of 5."""
    x = torch.ones(2**25, dtype=torch.float64)
    y = torch.empty_like(x)
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        y.copy_(x)
        best = min(best, time.perf_counter() - t)
    return 2 * x.numel() * 8 / best


class Timers:
    """Wraps the parts of the torch path with timers (restored by ``close``)."""

    def __init__(self):
        self.t = {"energy": 0.0, "direction": 0.0, "line search": 0.0}
        self._saved = []
        run = lbfgs_module._Run
        self._wrap(run, "_direction", "direction")
        self._wrap(lbfgs_module, "strong_wolfe", "line search")
        original = run._evaluate

        def evaluate(obj, x):
            t = time.perf_counter()
            try:
                return original(obj, x)
            finally:
                self.t["energy"] += time.perf_counter() - t

        self._saved.append((run, "_evaluate", original))
        run._evaluate = evaluate

    def _wrap(self, owner, name, key):
        original = getattr(owner, name)

        def timed(*a, **k):
            e0 = self.t["energy"]
            t = time.perf_counter()
            try:
                return original(*a, **k)
            finally:
                self.t[key] += time.perf_counter() - t - (self.t["energy"] - e0)  # less the objective inside

        self._saved.append((owner, name, original))
        setattr(owner, name, timed)

    def close(self):
        for owner, name, original in reversed(self._saved):
            setattr(owner, name, original)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vertices", type=int, default=2700)
    ap.add_argument("--seeds", type=int, default=256)
    ap.add_argument("--max-iter", type=int, default=50)
    args = ap.parse_args()
    mesh = fftorch.load_mesh(duck_mesh(args.vertices, CACHE))
    bw = bandwidth()
    options = fftorch.LBFGSOptions(max_iter=args.max_iter)
    print(f"duck, {len(mesh.vertices)} vertices; {args.seeds} seeds, max_iter {args.max_iter}; float64, {torch.get_num_threads()} threads; copy bandwidth {bw / 1e9:.1f} GB/s")
    print("| graph | free nodes | us per seed-iteration | energy | direction | line search | bookkeeping | bytes per seed-iteration | achieved GB/s | share of copy bandwidth |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for kind in ("primal", "dual"):
        g = fftorch.build_graph(mesh, kind)
        fftorch.solve(g, "lbfgs", "random", seeds=range(2), options=fftorch.LBFGSOptions(max_iter=3), backend="torch")  # warm-up
        timers = Timers()
        try:
            t = time.perf_counter()
            r = fftorch.solve(g, "lbfgs", "random", seeds=range(args.seeds), options=options, backend="torch")
            total = time.perf_counter() - t
        finally:
            timers.close()
        its = int(r.iterations.sum())
        with OpCounter() as c:
            fftorch.solve(g, "lbfgs", "random", seeds=range(args.seeds), options=options, backend="torch")
        parts = dict(timers.t)
        parts["bookkeeping"] = total - sum(parts.values())
        us = {k: 1e6 * v / its for k, v in parts.items()}
        per = c.bytes / its
        rate = c.bytes / total
        print(
            f"| {kind} | {g.n_free} | {1e6 * total / its:.0f} | {us['energy']:.0f} | {us['direction']:.0f} | {us['line search']:.0f} | "
            f"{us['bookkeeping']:.0f} | {per / 1e6:.2f} MB | {rate / 1e9:.1f} | {rate / bw:.0%} |"
        )


if __name__ == "__main__":
    main()
