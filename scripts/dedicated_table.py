"""The table of docs/dedicated.md section 3: the dedicated field against a critical point of E.

    python scripts/dedicated_table.py

Per shipped model and graph: the relaxed energy (sum over edges of |v_i - v_j|^2 of the relaxed
unit-free vectors), E of the normalised field, its largest free gradient component, E after
L-BFGS started from it (init "dedicated", default options), and the singularity count before ->
after. float64, CPU.
"""

from __future__ import annotations

import torch

import fftorch
from fftorch.data import shipped_models
from fftorch.energy import energy_and_grad
from fftorch.solvers.dedicated import solve_dedicated


def main() -> None:
    print("| model | graph | relaxed `v*^T L v*` | `E` of the normalised field | max free gradient | `E` after L-BFGS from it | count: dedicated -> after L-BFGS |")
    print("|---|---|---|---|---|---|---|")
    for name in shipped_models():
        for kind in ("primal", "dual"):
            g = fftorch.build_graph(fftorch.load_mesh(name), kind)
            d = solve_dedicated(g)
            v = torch.complex(d.vector[:, 0], d.vector[:, 1])
            i, j = g.edge_index
            relaxed = float((v[i] - v[j]).abs().pow(2).sum())
            e, grad = energy_and_grad(d.theta[None], g)
            polished = fftorch.solve(g, "lbfgs", "dedicated")
            before = int(fftorch.singularities(d.theta[None], g).count)
            after = int(polished.singularities.count)
            print(f"| {name} | {kind} | {relaxed:.1f} | {e.item():.1f} | {grad[:, g.free_index].abs().max().item():.3g} | {polished.energy.item():.1f} | {before} -> {after} |")


if __name__ == "__main__":
    main()
