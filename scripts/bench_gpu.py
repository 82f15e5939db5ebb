"""The torch path on a GPU: seeds per second and peak memory, against native on the CPU and SciPy.

    python scripts/bench_gpu.py [--device cuda] [--nodes 10000,50000] [--batches 256,1024,4096]
                                [--dtypes float32,float64] [--graphs primal,dual] [--max-iter 2000]
                                [--baseline-seeds 64] [--scipy-seeds 2] [--schedules auto] [--quick]

Meshes: the duck outline generated (fftorch.mesh.generate_mesh) at the edge length that gives
about the requested number of nodes on each graph (cached in results/bench_gpu/). For every graph,
size, dtype and B: batched L-BFGS with per-seed state (`fftorch.solve(..., "lbfgs",
backend="torch")`, default options but --max-iter) from seeds 0..B-1 on --device; seeds per
second, wall time, median iterations, and the peak device memory (torch.cuda.max_memory_allocated;
on the CPU, "-"). Beside each size and graph: the native C backend on this machine's CPU
(--baseline-seeds seeds, float64, all cores) and SciPy L-BFGS-B seed by seed (--scipy-seeds seeds),
whose seeds/s do not depend on B. One table, Markdown, on stdout.

--schedules masked,compact times both schedules of the batched L-BFGS (`docs/lbfgs.md` section 4;
the same runs bit for bit on the CPU) on each configuration; the default, auto, is masked on a
GPU and compact on the CPU.

--quick runs a tiny configuration (1k nodes, B in {4, 8}, 30 iterations) to check the script, on
any device. The goal the README states (4096 seeds on a 50k-node mesh in under 2 minutes on an
H100-class card) is the row nodes 50000, B 4096.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

import fftorch
from _duck import duck_mesh

CACHE = Path("results/bench_gpu")


def duck_with_nodes(nodes: int, kind: str) -> Path:
    """The duck meshed so that its ``kind`` graph has about ``nodes`` nodes (dual: two triangles
    per vertex)."""
    return duck_mesh(nodes if kind == "primal" else nodes // 2, CACHE)


def run(graph, seeds: int, options, device, schedule: str = "auto") -> tuple[float, float, float | None]:
    """(seconds, median iterations, peak bytes or None) of one batched torch-path solve."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    t = time.perf_counter()
    r = fftorch.solve(graph, "lbfgs", "random", seeds=range(seeds), options=options, backend="torch", schedule=schedule)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    dt = time.perf_counter() - t
    peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else None
    return dt, float(r.iterations.double().median()), peak


def baseline(graph, method: str, seeds: int, options) -> float:
    """Seeds per second of ``method`` on the CPU in float64 (``lbfgs`` native, or SciPy)."""
    kw = {"backend": "native"} if method == "lbfgs" else {}
    t = time.perf_counter()
    fftorch.solve(graph, method, "random", seeds=range(seeds), options=options, **kw)
    return seeds / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--nodes", default="10000,50000")
    ap.add_argument("--batches", default="256,1024,4096")
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--graphs", default="primal,dual")
    ap.add_argument("--max-iter", type=int, default=2000)
    ap.add_argument("--baseline-seeds", type=int, default=64)
    ap.add_argument("--scipy-seeds", type=int, default=2)
    ap.add_argument("--schedules", default="auto")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.nodes, args.batches, args.max_iter, args.baseline_seeds, args.scipy_seeds = "1000", "4,8", 30, 4, 1
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda: no CUDA device here (torch.cuda.is_available() is False)")
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    options = fftorch.LBFGSOptions(max_iter=args.max_iter)
    print(f"device {args.device} ({card}); torch {torch.__version__}; max_iter {args.max_iter}; CPU baselines on {torch.get_num_threads()} threads")
    print("| graph | nodes | dtype | B | schedule | seeds/s | s | median iterations | peak memory | native CPU seeds/s | SciPy seeds/s | vs native | vs SciPy |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for kind in args.graphs.split(","):
        for nodes in (int(v) for v in args.nodes.split(",")):
            cpu_graph = fftorch.build_graph(fftorch.load_mesh(duck_with_nodes(nodes, kind)), kind)
            native = baseline(cpu_graph, "lbfgs", args.baseline_seeds, options)
            scipy = baseline(cpu_graph, "scipy-lbfgsb", args.scipy_seeds, options)
            for name in args.dtypes.split(","):
                dtype = getattr(torch, name)
                graph = cpu_graph.to(device=device, dtype=dtype)
                run(graph, 2, fftorch.LBFGSOptions(max_iter=3), device)  # warm-up: kernels, allocator
                for b in (int(v) for v in args.batches.split(",")):
                    for schedule in args.schedules.split(","):
                        dt, its, peak = run(graph, b, options, device, schedule)
                        mem = "-" if peak is None else f"{peak / 2**30:.2f} GiB"
                        rate = b / dt
                        shown = schedule if schedule != "auto" else ("compact" if device.type == "cpu" else "masked")
                        print(
                            f"| {kind} | {cpu_graph.n_nodes} | {name} | {b} | {shown} | {rate:.1f} | {dt:.1f} | {its:g} | {mem} | "
                            f"{native:.1f} | {scipy:.2f} | {rate / native:.2f} | {rate / scipy:.1f} |",
                            flush=True,
                        )


if __name__ == "__main__":
    main()
