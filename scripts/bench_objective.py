"""The two forms of the free-angle objective (fftorch.solvers.objective), side by side in one run.

    python scripts/bench_objective.py [--mesh duck_fine] [--seeds 128] [--max-iter 40] [--repeats 3]

For each graph: the time of one evaluation (energy and gradient) at 16, 45 and 128 rows, and the
torch path's batched L-BFGS (default options but --max-iter, the default working set) from the
same random starts, in microseconds per seed-iteration; the per-node form twice, with its
neighbour sums as it chooses them (column gathers on a graph with at most
`fftorch.solvers.objective.GATHER_DEGREE` free neighbours per node, the CSR product above) and
with the CSR product on every graph. Then the per-node form's one kernel choice, its neighbour
sums `A c`, `A s`, four ways: the CSR product, one column gather per neighbour slot from a
table padded with a zero column (`fftorch._rows.take_columns`, added in place in the CSR's
order: the product's bits; timed from the padded rows the objective writes its cos and sin
into, where the product's time includes the stacking and transposed copy it needs), and a gather
of all slots at once summed over them, by advanced indexing (`c[:, nbr].sum(-1)`) and by
`torch.gather`, at 45 and 128 rows. Runs alternate between the forms and
the best of --repeats is shown, so that a busy moment of a shared machine does not pick the
winner. Float64, the CPU's threads as torch sets them.
"""

from __future__ import annotations

import argparse
import time

import torch

import fftorch
from fftorch.solvers._common import field_eval_bytes
from fftorch.solvers.base import LBFGSOptions
from fftorch.solvers.lbfgs import _minimise
from fftorch._rows import take_columns
from fftorch.solvers.objective import OBJECTIVE_FORMS, _FreeObjective, field_objective


def best_ms(fn, repeats: int, inner: int = 20) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t) / inner)
    return 1e3 * best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mesh", default="duck_fine")
    ap.add_argument("--seeds", type=int, default=128)
    ap.add_argument("--max-iter", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    mesh = fftorch.load_mesh(args.mesh)
    print(f"{args.mesh}, float64, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print("| graph | free nodes | edges | rows | gather ms | free ms | gather / free |")
    print("|---|---|---|---|---|---|---|")
    loops = []
    for kind in ("primal", "dual"):
        g = fftorch.build_graph(mesh, kind)
        objectives = {form: field_objective(g, form)[0] for form in OBJECTIVE_FORMS}
        for rows in (16, 45, 128):
            x = fftorch.initial_field(g, "random", range(rows))[:, g.free_index]
            t = {}
            for _ in range(args.repeats):  # alternate the forms
                for form, obj in objectives.items():
                    t[form] = min(t.get(form, float("inf")), best_ms(lambda: obj(x), 1))
            print(f"| {kind} | {g.n_free} | {g.n_edges} | {rows} | {t['gather']:.2f} | {t['free']:.2f} | {t['gather'] / t['free']:.2f} |")
        x0 = fftorch.initial_field(g, "random", range(args.seeds))[:, g.free_index]
        options = LBFGSOptions(max_iter=args.max_iter)
        per = {}
        looped = {**objectives, "free, CSR": _FreeObjective(g, gather_degree=0)}
        looped["free, CSR"](x0[:1])  # its constants built before the timing, as the others' are
        for _ in range(args.repeats):
            for form, obj in looped.items():
                t0 = time.perf_counter()
                r = _minimise(obj, x0, options, "auto", False, "bench", field_eval_bytes(g, 8))
                dt = time.perf_counter() - t0
                per[form] = min(per.get(form, float("inf")), 1e6 * dt / int(r.nit.sum()))
        loops.append((kind, g.n_free, per))
    print()
    print(f"Batched L-BFGS, torch path, {args.seeds} seeds, max_iter {args.max_iter}, default working set:")
    print("| graph | free nodes | gather us/seed-iteration | free us/seed-iteration | gather / free | free with the CSR product | CSR / free |")
    print("|---|---|---|---|---|---|---|")
    for kind, n, per in loops:
        print(f"| {kind} | {n} | {per['gather']:.0f} | {per['free']:.0f} | {per['gather'] / per['free']:.2f} | {per['free, CSR']:.0f} | {per['free, CSR'] / per['free']:.2f} |")
    print()
    print("The per-node form's neighbour sums (A c and A s), us per row:")
    print("| graph | free nodes | most neighbours | rows | CSR product | column gathers | columns / CSR | columns: the same bits | padded gather | gather / CSR | padded torch.gather | torch.gather / CSR | same values |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for kind in ("primal", "dual"):
        neighbour_sums(fftorch.build_graph(mesh, kind), args.repeats)


def neighbour_sums(g, repeats: int) -> None:
    adjacency = _FreeObjective(g)._build(torch.float64)[0]
    n = adjacency.shape[0]
    crow, col = adjacency.crow_indices(), adjacency.col_indices()
    degree = crow[1:] - crow[:-1]
    nbr = torch.full((n, int(degree.max())), n, dtype=torch.int64)  # padding points at a zero column
    owner = torch.repeat_interleave(torch.arange(n), degree)
    nbr[owner, torch.arange(col.numel()) - crow[:-1][owner]] = col
    for rows in (45, 128):
        x = fftorch.initial_field(g, "random", range(rows))[:, g.free_index]
        c, s = torch.cos(4 * x), torch.sin(4 * x)
        zero = torch.zeros(rows, 1, dtype=c.dtype)

        def csr():
            sums = (adjacency @ torch.cat([c, s]).T.contiguous()).T
            return sums[:rows], sums[rows:]

        def gather():
            return torch.cat([c, zero], 1)[:, nbr].sum(-1), torch.cat([s, zero], 1)[:, nbr].sum(-1)

        flat = nbr.reshape(-1).expand(2 * rows, -1)
        table = nbr.T.contiguous()

        # the objective writes cos and sin straight into z (torch.cos(..., out=)): no copy to time
        z = torch.cat([torch.cat([c, s]), torch.zeros(2 * rows, 1, dtype=c.dtype)], 1)

        def columns():  # the objective's kernel at most GATHER_DEGREE neighbours: one gather per slot
            sums = take_columns(z, table[0])
            for column in table[1:]:
                sums += take_columns(z, column)
            return sums[:rows], sums[rows:]

        def torch_gather():  # the same sums with torch.gather, the CPU's fast column gather
            sums = torch.gather(torch.cat([torch.cat([c, s]), torch.zeros(2 * rows, 1, dtype=c.dtype)], 1), 1, flat)
            sums = sums.view(2 * rows, n, -1).sum(-1)
            return sums[:rows], sums[rows:]

        t = {}
        for _ in range(repeats):
            for name, fn in (("csr", csr), ("columns", columns), ("gather", gather), ("torch_gather", torch_gather)):
                t[name] = min(t.get(name, float("inf")), best_ms(fn, 1, 5))
        same = all(torch.allclose(a, b, rtol=0, atol=1e-12) for other in (gather(), torch_gather()) for a, b in zip(csr(), other))
        bits = all(torch.equal(a, b) for a, b in zip(csr(), columns()))
        us = {k: 1e3 * v / rows for k, v in t.items()}
        print(f"| {g.kind} | {n} | {nbr.shape[1]} | {rows} | {us['csr']:.1f} | {us['columns']:.1f} | {us['columns'] / us['csr']:.2f} | {'yes' if bits else 'no'} | {us['gather']:.1f} | {us['gather'] / us['csr']:.2f} | {us['torch_gather']:.1f} | {us['torch_gather'] / us['csr']:.2f} | {'yes' if same else 'no'} |")


if __name__ == "__main__":
    main()
