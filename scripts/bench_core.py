"""Benchmark of the core: graph construction, dedicated solve, and the two energy forms.

    python scripts/bench_core.py [--device cpu|cuda] [--dtype float64|float32] [--repeat 5]

Meshes are made by midpoint subdivision of ../shared/meshes/gmds_link2holes.obj (8k vertices,
16k triangles): once gives ~32k vertices / 64k triangles (the ~50k-node dual graph is 64k nodes,
the primal 32k), twice gives ~130k vertices / 257k triangles (the 100k+ case).
Energy timings: energy and analytic gradient together, the median of ``--repeat`` runs, the two forms
interleaved in one loop so their ratio is measured side by side.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

import fftorch
from fftorch.energy import energy_and_grad
from fftorch.mesh import subdivide
from fftorch.solvers.dedicated import solve_dedicated

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


def timed(fn, sync):
    sync()
    t = time.perf_counter()
    out = fn()
    sync()
    return time.perf_counter() - t, out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--batches", default="1,16,256")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    src = SHARED / "gmds_link2holes.obj"
    if not src.exists():
        print(f"error: {src} not found", file=sys.stderr)
        return 2
    base = fftorch.load_mesh(src)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {device}, dtype {args.dtype}")
    if device.type == "cuda":
        print(f"card: {torch.cuda.get_device_name(device)}")

    print("\n## Construction (CPU, numpy/scipy) and dedicated solve\n")
    print("| mesh | V | F | kind | nodes | build s | dedicated s | residual |")
    print("|---|---|---|---|---|---|---|---|")
    meshes = {}
    for levels in (1, 2):
        mesh = subdivide(base, levels)
        meshes[levels] = mesh
        for kind in ("primal", "dual"):
            tb, g = timed(lambda: fftorch.build_graph(mesh, kind), lambda: None)
            td, r = timed(lambda: solve_dedicated(g), lambda: None)
            print(f"| link2holes x{levels} | {mesh.n_vertices} | {mesh.n_faces} | {kind} | {g.n_nodes} | {tb:.2f} | {td:.2f} | {r.residual:.1e} |")

    print("\n## Energy + gradient, gather/scatter vs sparse adjacency product\n")
    print("| kind | nodes | edges | B | gather ms | sparse ms | sparse / gather |")
    print("|---|---|---|---|---|---|---|")
    mesh = meshes[1]
    for kind in ("primal", "dual"):
        g = fftorch.build_graph(mesh, kind, dtype=dtype, device=device)
        for b in [int(x) for x in args.batches.split(",")]:
            theta = fftorch.initial_field(g, "random", range(b))
            times = {"gather": [], "sparse": []}
            for form in times:  # warm-up (sparse builds and caches its CSR matrix here)
                energy_and_grad(theta, g, form)
            for _ in range(args.repeat):
                for form in times:
                    t, _ = timed(lambda: energy_and_grad(theta, g, form), sync)
                    times[form].append(t)
            tg, ts = statistics.median(times["gather"]), statistics.median(times["sparse"])
            print(f"| {kind} | {g.n_nodes} | {g.n_edges} | {b} | {tg * 1e3:.2f} | {ts * 1e3:.2f} | {ts / tg:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
