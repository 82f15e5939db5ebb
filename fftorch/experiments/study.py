"""``fftorch study``: ablations that test the study's explanations (history, optimisers, resolution).

The study explains L-BFGS's escapes from local minima by its Hessian approximation being smoother
than the real Hessian, and links the dual graph's failure to the distance (in edges) between
singularities that could cancel. Each study here is a sweep (resumable, in ``OUT/sweep``), then
statistics, plots and ``OUT/report.md`` with one paragraph per finding, written from the numbers
(including where they contradict the explanation):

* ``history``: L-BFGS with history m in {1, 2, 5, 10, 20, 50, 100} and gradient descent with the
  same line search (m = 0), random starts. If a cruder (smoother) curvature model helps escape,
  the singularity count should grow with m.
* ``optimizers``: L-BFGS against gradient descent, Adam, local Gauss-Seidel smoothing, a truncated
  Newton method with the exact Hessian, and SciPy's L-BFGS-B, from the same random starts. The
  explanation predicts the exact-Hessian method ends with more singularities than L-BFGS.
* ``resolution``: the disk, the duck and the rocker at four resolutions (about 1k to 25k vertices,
  2k to 50k triangles), both graphs: how the count from random starts grows with resolution, and
  the distances between nearest opposite-sign singularities at the end.
* ``surfaces``: the study's observations (:mod:`fftorch.experiments.observations`) on the shipped
  curved surfaces, both graphs, with a table of whether the primal/dual contrast holds per surface.

The history and optimizers reports compare runs seed by seed (:func:`fftorch.experiments.stats.compare_paired`),
Holm-correct the family of tests each report makes, and say "no difference" only where an
equivalence test shows it within :data:`fftorch.experiments.stats.MARGIN`; the family is also in
``summary.json`` as ``report_comparisons`` (docs/statistics.md, section 6).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from fftorch._io import atomic_json, atomic_text
from fftorch.experiments.figures import new_figure
from fftorch.experiments.stats import paired_verdict

__all__ = ["STUDIES", "run_study"]

STUDIES = ("history", "optimizers", "resolution", "surfaces")
HISTORY_SIZES = (1, 2, 5, 10, 20, 50, 100)
DEFAULT_SEEDS = {"history": 32, "optimizers": 32, "resolution": 16, "surfaces": 64}
DESCRIPTIONS = {
    "history": "L-BFGS with history m in {1, 2, 5, 10, 20, 50, 100} and gradient descent with the same line search "
    "(m = 0), from the same random starts on the shipped rocker and duck. If L-BFGS escapes local minima because "
    "its curvature model is smoother than the real Hessian, a cruder model (small m) should escape more: the "
    "singularity count should grow with m.",
    "optimizers": "L-BFGS against gradient descent, Adam, local Gauss-Seidel smoothing, a truncated Newton method "
    "with the exact Hessian, and SciPy's L-BFGS-B, from the same random starts on the shipped rocker, duck and ring. "
    "The explanation predicts more singularities with the exact Hessian than with L-BFGS.",
    "resolution": "The disk, the duck and the rocker at four resolutions (about 1k to 25k vertices, 2k to 50k "
    "triangles), both graphs, L-BFGS from random starts: how the singularity count grows with resolution, and how "
    "far (in edges) each singularity ends from the nearest one of opposite sign, which could cancel it.",
    "surfaces": "The study's observations on the shipped curved surfaces (sphere, torus, genus-2, a bumpy disk, a "
    "tube; two resolutions each), both graphs: the dedicated solver and its polished field, L-BFGS from random "
    "starts, from both advancing fronts and from zero (no front on a closed surface: it has no boundary to grow "
    "from). Per surface: does the primal/dual contrast of the plane hold, random starts close to the dedicated "
    "topology on the primal graph and far from it on the dual one?",
}
#: The resolution study's meshes: shape -> edge length giving about 1000 vertices; the levels
#: divide it by sqrt(VERTEX_FACTORS) (about 1k, 3k, 9k and 25k vertices).
RESOLUTION_SHAPES = {"disk": 0.0615, "duck": 0.057, "rocker": 0.0576}
VERTEX_FACTORS = (1, 3, 9, 25)


def _history_runs() -> list[str]:
    return ["dedicated", "gd:random"] + [f"lbfgs[m={m}]:random" for m in HISTORY_SIZES]


OPTIMIZER_RUNS = ("dedicated", "lbfgs:random", "gd:random", "adam:random", "smooth:random", "newton:random", "scipy-lbfgsb:random")


def _save(fig, out: Path, name: str) -> Path:
    from fftorch.experiments.figures import save_figure

    return save_figure(fig, out / "figures" / name, 130)


def _sweep(config, out: Path, *, batch, device, progress, log, backend="auto"):
    from fftorch.experiments.rows import read_rows
    from fftorch.experiments.sweep import sweep

    t0 = time.perf_counter()
    n = sum(1 for _ in sweep(config, out / "sweep", batch=batch, device=device, backend=backend, progress=progress))
    log(f"sweep: {n} new rows in {time.perf_counter() - t0:.1f} s")
    return read_rows(out / "sweep")


def _by(summary) -> dict:
    return {(g["mesh"], g["graph"], g["run"]): g for g in summary["groups"]}


def _ci(g) -> str:
    return f"{g['mean']:.2f} [{g['ci_mean'][0]:.2f}, {g['ci_mean'][1]:.2f}]"


def _yerr(groups) -> np.ndarray:
    """Error bars ``[2, k]`` (below, above the mean) from the groups' confidence intervals."""
    return np.array([[g["mean"] - g["ci_mean"][0], g["ci_mean"][1] - g["mean"]] for g in groups]).T


def _section(title: str, plot: Path, out: Path, tables: list, paras: list) -> list:
    """A report section: the plot, the tables (lists of lines, blank-separated), the findings."""
    lines = [f"## {title}", "", f"![{plot.stem}]({plot.relative_to(out).as_posix()})", ""]
    for t in tables:
        lines += [*t, ""]
    return lines + ["## Findings", "", *paras, ""]


def _pow(x: float) -> str:
    return "n/a (too few points)" if not np.isfinite(x) else f"nodes^{x:.2f}"


def _num(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:g}"


def _spearman(x, y) -> float:
    """Spearman rank correlation (average ranks for ties); nan when one side is constant."""
    def ranks(v):
        v = np.asarray(v, dtype=float)
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v))
        for val in np.unique(v):  # average ties
            sel = v == val
            r[sel] = r[sel].mean()
        return r

    rx, ry = ranks(x), ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


# ----------------------------------------------------------------------------------------------
# history


def _history(out, seeds, batch, device, dtype, progress, log, meshes=None, backend="auto"):
    from fftorch.data import resolve_mesh_path
    from fftorch.experiments.stats import adjust_family, compare_paired, group_rows, summarize
    from fftorch.experiments.config import SweepConfig

    meshes = meshes or ("rocker_coarse", "duck_coarse")
    runs = _history_runs()
    config = SweepConfig(meshes=[resolve_mesh_path(m) for m in meshes], runs=runs, seeds=seeds, dtype=dtype, device_type=device.type)
    rows = _sweep(config, out, batch=batch, device=device, progress=progress, log=log, backend=backend)
    summary = summarize(rows)
    by, groups = _by(summary), group_rows(rows)
    ms = [0] + list(HISTORY_SIZES)
    labels = ["gd:random"] + [f"lbfgs[m={m}]:random" for m in HISTORY_SIZES]

    fig, axes = new_figure(1, 2, figsize=(10, 3.8))
    table = ["| mesh | graph | dedicated | " + " | ".join(f"m={m}" if m else "GD (m=0)" for m in ms) + " |", "|---|---|---|" + "---|" * len(ms)]
    findings, family, names = [], [], []
    for ax, kind in zip(axes, config.graphs):
        for mesh in config.mesh_names:
            gs = [by[(mesh, kind, lab)] for lab in labels]
            x = np.arange(len(ms))
            mean = np.array([g["mean"] for g in gs])
            err = _yerr(gs)
            ax.errorbar(x, mean, yerr=err, marker="o", capsize=3, label=mesh)
            ded = by[(mesh, kind, "dedicated")]["mean"]
            ax.axhline(ded, linestyle=":", linewidth=1, color=ax.lines[-1].get_color())
            table.append(f"| {mesh} | {kind} | {ded:g} | " + " | ".join(_ci(g) for g in gs) + " |")
            lo_m = groups[(mesh, kind, "lbfgs[m=1]", "random")]
            hi_m = groups[(mesh, kind, "lbfgs[m=100]", "random")]
            family.append(compare_paired(hi_m, lo_m, key=("history", mesh, kind)))
            family.append(compare_paired(groups[(mesh, kind, "gd", "random")], groups[(mesh, kind, "lbfgs[m=10]", "random")], key=("gd", mesh, kind)))
            names += [(mesh, kind, "lbfgs[m=100]:random", "lbfgs[m=1]:random"), (mesh, kind, "gd:random", "lbfgs[m=10]:random")]
            rho = _spearman(ms[1:], mean[1:])
            findings.append((mesh, kind, rho, ded))
        ax.set_xticks(np.arange(len(ms)), ["GD"] + [str(m) for m in HISTORY_SIZES])
        ax.set_xlabel("L-BFGS history size m")
        ax.set_ylabel("singularities (mean, 95% CI)")
        ax.set_title(f"{kind} graph (dotted: dedicated)", fontsize=10)
        ax.legend(fontsize=8, frameon=False)
    fig.tight_layout()
    plot = _save(fig, out, "history.png")
    family = adjust_family(family)
    summary["report_comparisons"] = _named(names, family)

    paras = []
    for k, (mesh, kind, rho, ded) in enumerate(findings):
        c, gd = family[2 * k], family[2 * k + 1]
        if c["significant"] and c["diff"] > 0:
            trend, verdict = "grows", "as the explanation predicts (the cruder curvature model of a short history escapes more)"
        elif c["significant"]:
            trend, verdict = "falls", "which contradicts the explanation (the longer history, closer to the real Hessian, escapes more)"
        elif c["equivalent"]:
            trend = f"does not change by more than +-{c['margin']:g}"
            verdict = "so a cruder curvature model does not escape more here: no support for the explanation"
        else:
            trend = "shows neither a change nor equivalence"
            verdict = "so this sample neither supports nor rules out the explanation here"
        paras.append(
            f"- **{mesh}, {kind} graph.** From m = 1 to m = 100 the mean count {trend} "
            f"({c['mean_b']:.2f} to {c['mean_a']:.2f}, paired difference {paired_verdict(c)}; "
            f"Spearman correlation of m and the mean {'n/a' if not np.isfinite(rho) else f'{rho:+.2f}'}), {verdict}; "
            f"gradient descent with the same line search ends with {gd['mean_a']:.2f} against {gd['mean_b']:.2f} for m = 10 "
            f"(paired difference {paired_verdict(gd)}); dedicated: {ded:g}."
        )
    body = _section("Singularity count against the history size", plot, out, [table, _method_note(family)], paras)
    return summary, body


def _named(names, family) -> list:
    """The report's family for ``summary.json``: ``{mesh, graph, run_a, run_b, ...}`` per test."""
    return [{"mesh": m, "graph": k, "run_a": a, "run_b": b, **c} for (m, k, a, b), c in zip(names, family)]


def _method_note(family: list) -> list:
    """The lines saying how a report's comparisons were tested (docs/statistics.md, section 6)."""
    n_pairs = sorted({c["n"] for c in family})
    unmatched = sum(c["n_unmatched"] for c in family)
    return [
        f"Comparisons are paired by seed (the runs start from the same fields; {'/'.join(map(str, n_pairs))} pairs"
        + (f", {unmatched} unmatched rows left out" if unmatched else "")
        + f"): the mean paired difference with a {int(round(100 * family[0]['level']))}% BCa bootstrap interval (not adjusted). "
        f"The {len(family)} tests of this report are one family, Holm-corrected; a difference is claimed where its Holm p is "
        f"below {1 - family[0]['level']:.2g}, and no difference only where two one-sided t tests (Holm-corrected) show the mean "
        f"difference within +-{family[0]['margin']:g} singularities. Otherwise the interval is what the data say."
    ]


# ----------------------------------------------------------------------------------------------
# optimizers



def _median_text(group: dict) -> str:
    """A group's median energy, or "-" when none of its energies is finite (stats leaves those out)."""
    q = group["energy_quantiles"]["0.5"]
    return "-" if q is None else f"{q:.2f}"

def _optimizers(out, seeds, batch, device, dtype, progress, log, meshes=None, backend="auto"):
    from fftorch.data import resolve_mesh_path
    from fftorch.experiments.stats import MARGIN, adjust_family, compare_paired, group_rows, summarize
    from fftorch.experiments.config import SweepConfig

    meshes = meshes or ("rocker_coarse", "duck_coarse", "ring_coarse")
    config = SweepConfig(meshes=[resolve_mesh_path(m) for m in meshes], runs=OPTIMIZER_RUNS, seeds=seeds, dtype=dtype, device_type=device.type)
    rows = _sweep(config, out, batch=batch, device=device, progress=progress, log=log, backend=backend)
    summary = summarize(rows)
    by, groups = _by(summary), group_rows(rows)
    runs = [r for r in OPTIMIZER_RUNS if r != "dedicated"]
    fig, axes = new_figure(1, 2, figsize=(11, 3.8))
    width = 0.8 / len(config.mesh_names)
    table = ["| mesh | graph | dedicated | " + " | ".join(runs) + " |", "|---|---|---|" + "---|" * len(runs)]
    energy = ["| mesh | graph | " + " | ".join(runs) + " |", "|---|---|" + "---|" * len(runs)]
    for ax, kind in zip(axes, config.graphs):
        for k, mesh in enumerate(config.mesh_names):
            gs = [by[(mesh, kind, r)] for r in runs]
            x = np.arange(len(runs)) - 0.4 + width * (k + 0.5)
            err = _yerr(gs)
            ax.bar(x, [g["mean"] for g in gs], width=width, yerr=err, capsize=2, label=mesh)
            table.append(f"| {mesh} | {kind} | {by[(mesh, kind, 'dedicated')]['mean']:g} | " + " | ".join(_ci(g) for g in gs) + " |")
            energy.append(f"| {mesh} | {kind} | " + " | ".join(f"{_median_text(g)} ({100 * g['converged_share']:.0f}%)" for g in gs) + " |")
        ax.set_xticks(np.arange(len(runs)), [r.split(":")[0] for r in runs], rotation=20, fontsize=8)
        ax.set_ylabel("singularities (mean, 95% CI)")
        ax.set_title(f"{kind} graph, random starts", fontsize=10)
        ax.legend(fontsize=8, frameon=False)
    fig.tight_layout()
    plot = _save(fig, out, "optimizers.png")

    others = [r for r in runs if r != "lbfgs:random"]
    cells = [(mesh, kind, r) for kind in config.graphs for mesh in config.mesh_names for r in others]
    family = adjust_family(
        [
            compare_paired(groups[(mesh, kind) + tuple(r.split(":"))], groups[(mesh, kind, "lbfgs", "random")], key=("opt", mesh, kind, r, "lbfgs:random"))
            for mesh, kind, r in cells
        ]
    )
    res = dict(zip(cells, family))
    summary["report_comparisons"] = _named([(m, k, r, "lbfgs:random") for m, k, r in cells], family)

    def listing(kind, run):
        return "; ".join(f"{m} {paired_verdict(res[(m, kind, run)])}" for m in config.mesh_names)

    paras = []
    for kind in config.graphs:
        newton = [(m, res[(m, kind, "newton:random")]) for m in config.mesh_names]
        more = [m for m, c in newton if c["significant"] and c["diff"] > 0]
        fewer = [m for m, c in newton if c["significant"] and c["diff"] < 0]
        same = [m for m, c in newton if not c["significant"] and c["equivalent"]]
        open_ = [m for m, c in newton if not c["significant"] and not c["equivalent"]]
        parts = []
        if more:
            parts.append("more singularities with the exact Hessian, as the explanation predicts, on " + ", ".join(more))
        if fewer:
            parts.append("fewer, against the explanation, on " + ", ".join(fewer))
        if same:
            parts.append(f"no difference beyond +-{MARGIN:g} (equivalence shown), where the explanation predicts more, on " + ", ".join(same))
        if open_:
            parts.append("neither a difference nor equivalence shown on " + ", ".join(open_))
        paras.append(f"- **Exact Hessian ({kind} graph).** Truncated Newton minus L-BFGS, mean singularities: {listing(kind, 'newton:random')}. So: " + "; ".join(parts) + ".")
        paras.append(f"- **Local smoothing ({kind} graph).** Gauss-Seidel smoothing minus L-BFGS: {listing(kind, 'smooth:random')}.")
        scipy = [res[(m, kind, "scipy-lbfgsb:random")] for m in config.mesh_names]
        if all(c["equivalent"] and not c["significant"] for c in scipy):
            tail = f" Equivalence within +-{MARGIN:g} is shown on every mesh: the two implementations agree."
        elif any(c["significant"] for c in scipy):
            tail = " Some differences are significant after the correction: the two implementations' distributions differ there (different line searches)."
        else:
            tail = (
                " No difference is shown, but equivalence within "
                f"+-{MARGIN:g} is not shown on every mesh either: the intervals bound how far the implementations may differ."
            )
        paras.append(f"- **An independent L-BFGS ({kind} graph).** SciPy's L-BFGS-B minus ours: {listing(kind, 'scipy-lbfgsb:random')}." + tail)
    sig = [(m, k, r, c) for (m, k, r), c in res.items() if c["significant"]]
    eq = [c for c in family if c["equivalent"] and not c["significant"]]
    widest = max(max(abs(c["ci_diff"][0]), abs(c["ci_diff"][1])) for c in family)
    gap = [
        by[(m, "dual", r)]["mean"] - by[(m, "primal", r)]["mean"] for m in config.mesh_names for r in runs if "dual" in config.graphs and "primal" in config.graphs
    ]
    if sig:
        verdict = f"{len(sig)} differ after the Holm correction: " + "; ".join(f"{r} on {m} {k} {c['diff']:+.2f} [{c['ci_diff'][0]:+.2f}, {c['ci_diff'][1]:+.2f}]" for m, k, r, c in sig) + ". "
    else:
        verdict = "none differs after the Holm correction. "
    verdict += (
        f"{len(eq)} of {len(family)} are shown equivalent within +-{MARGIN:g} singularities; "
        + ("so the optimisers reach the same counts as L-BFGS from the same starts. " if len(eq) == len(family) else "the rest are open: their intervals are what the data say. ")
        + f"The largest interval bound is {widest:.2f} singularities."
    )
    if gap and min(gap) > widest:
        verdict += (
            f" The graph matters more than any bound on the optimiser's effect: every optimiser's mean count on the dual graph exceeds "
            f"its primal one on every mesh, by {min(gap):.1f} to {max(gap):.1f} singularities (differences of means)."
        )
    elif gap:
        verdict += f" Dual minus primal mean counts per optimiser and mesh range from {min(gap):+.1f} to {max(gap):+.1f} (differences of means)."
    paras.append(f"- **Overall.** Of {len(family)} paired comparisons with L-BFGS (each optimiser, mesh and graph; one Holm family), " + verdict)
    body = _section("Singularity count per optimiser", plot, out, [table, ["Median energy (share converged):", "", *energy], _method_note(family)], paras)
    return summary, body


# ----------------------------------------------------------------------------------------------
# resolution


def resolution_meshes(folder: Path, shapes=tuple(RESOLUTION_SHAPES), factors=VERTEX_FACTORS, log=print) -> list[str]:
    """Generate (or reuse) the study's meshes in ``folder``: ``SHAPE_L{k}.obj`` for each factor."""
    from fftorch.mesh import mesh_from_arrays
    from fftorch.mesh import generate_mesh, write_obj

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for shape in shapes:
        for k, factor in enumerate(factors, start=1):
            path = folder / f"{shape}_L{k}.obj"
            if not path.exists():
                h = RESOLUTION_SHAPES[shape] / math.sqrt(factor)
                v, f = generate_mesh(shape, h)
                m = mesh_from_arrays(v, f, source=str(path))
                write_obj(str(path), m.vertices, m.faces)  # atomic
                log(f"generated {path.name}: h = {h:.4f}, {m.n_vertices} vertices, {m.n_faces} triangles")
            paths.append(str(path))
    return paths


def _resolution(out, seeds, batch, device, dtype, progress, log, shapes=None, factors=None, backend="auto"):
    import torch

    from fftorch.graph import build_graph
    from fftorch.experiments.stats import summarize
    from fftorch.experiments.config import SweepConfig
    from fftorch.experiments.fields import load_fields
    from fftorch.experiments.folder import load_mesh_copy
    from fftorch.topology import opposite_distances

    shapes = shapes or tuple(RESOLUTION_SHAPES)
    factors = factors or VERTEX_FACTORS
    paths = resolution_meshes(out / "meshes", shapes, factors, log=log)
    config = SweepConfig(meshes=paths, runs=("dedicated", "lbfgs:random"), seeds=seeds, dtype=dtype, device_type=device.type)
    rows = _sweep(config, out, batch=batch, device=device, progress=progress, log=log, backend=backend)
    summary = summarize(rows)
    by = _by(summary)
    # distances between nearest opposite-sign singularities, from the stored fields
    dist = {}
    for mesh in config.mesh_names:
        m = load_mesh_copy(out / "sweep", mesh)
        for kind in config.graphs:
            g = build_graph(m, kind)
            f = load_fields(out / "sweep", mesh, kind, "lbfgs:random")
            index = torch.zeros(len(f["seeds"]), g.n_cycles, dtype=torch.int64)
            index[torch.from_numpy(f["sing_row"].astype(np.int64)), torch.from_numpy(f["sing_cycle"].astype(np.int64))] = torch.from_numpy(
                f["sing_index"].astype(np.int64)
            )
            d = torch.cat(opposite_distances(index, g)).numpy()
            d = d[np.isfinite(d)]
            quartiles = np.quantile(d, [0.25, 0.5, 0.75]) if d.size else np.full(3, np.nan)
            dist[(mesh, kind)] = (g.n_nodes, quartiles, g.n_cycles)
    fig, axes = new_figure(2, 2, figsize=(10.5, 7.2))
    table = [
        "| shape | level | graph | nodes | dedicated | L-BFGS random [CI] | excess over dedicated | nearest opposite distance: median (quartiles) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    slopes = {}
    for col, kind in enumerate(config.graphs):
        for si, shape in enumerate(shapes):
            names = [n for n in config.mesh_names if n.startswith(f"{shape}_L")]
            nodes = np.array([dist[(n, kind)][0] for n in names], dtype=float)
            gs = [by[(n, kind, "lbfgs:random")] for n in names]
            ded = np.array([by[(n, kind, "dedicated")]["mean"] for n in names])
            mean = np.array([g["mean"] for g in gs])
            err = _yerr(gs)
            axes[0, col].errorbar(nodes, mean, yerr=err, marker="o", capsize=3, label=f"{shape} L-BFGS")
            axes[0, col].plot(nodes, ded, linestyle=":", color=axes[0, col].lines[-1].get_color(), label=f"{shape} dedicated")
            q1, med, q3 = np.array([dist[(n, kind)][1] for n in names]).T
            axes[1, col].errorbar(nodes * 1.04**si, med, yerr=[med - q1, q3 - med], marker="s", capsize=3, label=shape)
            excess = mean - ded
            ok = excess > 0
            slope = float(np.polyfit(np.log(nodes[ok]), np.log(excess[ok]), 1)[0]) if ok.sum() >= 2 else float("nan")
            dslope = float(np.polyfit(np.log(nodes), np.log(med), 1)[0]) if np.all(np.isfinite(med)) and np.all(med > 0) else float("nan")
            cycles = np.array([dist[(n, kind)][2] for n in names], dtype=float)
            slopes[(shape, kind)] = (slope, dslope, nodes, mean, ded, med, mean / cycles)
            for k, n in enumerate(names):
                qs = "-" if np.isnan(med[k]) else f"{med[k]:g} ({q1[k]:g}-{q3[k]:g})"
                table.append(f"| {shape} | L{k + 1} | {kind} | {int(nodes[k])} | {ded[k]:g} | {_ci(gs[k])} | {excess[k]:+.2f} | {qs} |")
        for row, ylab in ((0, "singularities (mean, 95% CI)"), (1, "edges to nearest opposite sign\n(median, quartiles)")):
            from matplotlib.ticker import NullFormatter

            ax = axes[row, col]
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())
            if row == 0 and kind == "dual":  # the dual counts span two decades
                ax.set_yscale("log")
                ax.yaxis.set_minor_formatter(NullFormatter())
            else:
                ax.set_ylim(bottom=0)
            ax.set_xlabel(f"{kind} graph nodes")
            ax.set_ylabel(ylab)
            ax.set_title(f"{kind} graph", fontsize=10)
            ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    plot = _save(fig, out, "resolution.png")

    paras = []
    for shape in shapes:
        p_slope, p_d, p_nodes, p_mean, p_ded, p_med, p_share = slopes[(shape, "primal")]
        d_slope, d_d, d_nodes, d_mean, d_ded, d_med, d_share = slopes[(shape, "dual")]
        paras.append(
            f"- **{shape}.** From {int(p_nodes[0])} to {int(p_nodes[-1])} primal nodes the L-BFGS count goes "
            f"{p_mean[0]:.1f} -> {p_mean[-1]:.1f} (dedicated {p_ded[0]:g} -> {p_ded[-1]:g}); on the dual graph "
            f"({int(d_nodes[0])} to {int(d_nodes[-1])} nodes) {d_mean[0]:.1f} -> {d_mean[-1]:.1f} (dedicated {d_ded[0]:g} -> {d_ded[-1]:g}). "
            f"The dual excess over the dedicated count grows like {_pow(d_slope)} (primal: {_pow(p_slope)}): "
            f"{100 * d_share[0]:.1f}% -> {100 * d_share[-1]:.1f}% of the dual cycles end singular "
            f"({100 * p_share[0]:.2f}% -> {100 * p_share[-1]:.2f}% of the primal ones). "
            f"Nearest opposite-sign singularities end {_num(d_med[0])} -> {_num(d_med[-1])} mesh edges apart on the dual graph "
            f"({_pow(d_d)}) and {_num(p_med[0])} -> {_num(p_med[-1])} triangle steps apart on the primal graph ({_pow(p_d)})."
        )
    # does the excess grow from the coarsest to the finest level? one-sided Welch tests (the levels
    # are different meshes: nothing to pair), one Holm family over shapes and graphs
    from fftorch.experiments.stats import group_rows, holm, welch_test

    groups = group_rows(rows)
    growth = []
    for shape in shapes:
        names = [n for n in config.mesh_names if n.startswith(f"{shape}_L")]
        for kind in config.graphs:
            lo, hi = names[0], names[-1]
            x_lo = np.array([r["n_singularities"] for r in groups[(lo, kind, "lbfgs", "random")]], float) - by[(lo, kind, "dedicated")]["mean"]
            x_hi = np.array([r["n_singularities"] for r in groups[(hi, kind, "lbfgs", "random")]], float) - by[(hi, kind, "dedicated")]["mean"]
            growth.append((shape, kind, welch_test(x_hi, x_lo, alternative="greater")))
    adjusted = dict(zip([(s, k) for s, k, _ in growth], holm([p for *_, p in growth])))
    table_growth = ["| shape | graph | excess grows, finest vs coarsest: Welch p | Holm p |", "|---|---|---|---|"]
    table_growth += [f"| {s} | {k} | {p:.2g} | {adjusted[(s, k)]:.2g} |" for s, k, p in growth]
    dual_grows = all(adjusted[(s, "dual")] < 0.05 for s in shapes)
    close_pairs = all(
        np.isfinite(slopes[(s, "primal")][5]).any() and np.nanmax(slopes[(s, "dual")][5]) * 2 <= np.nanmin(slopes[(s, "primal")][5]) for s in shapes
    )
    paras.append(
        "- **What this says about the explanation.** "
        + (
            "On every shape the dual graph's excess singularities grow with the resolution, as the study observed on the duck "
            f"(finest vs coarsest level, one-sided Welch tests, Holm over the {len(growth)} shape/graph tests: all dual ones p < 0.05). "
            if dual_grows
            else f"The dual graph's excess is not shown to grow with resolution on every shape (Holm over {len(growth)} tests; see the table). "
        )
        + (
            "But the opposite-sign singularities left on the dual graph are *closer* than those the primal runs keep, by more than "
            "the factor of about 2 between a triangle step and a mesh edge, "
            "and their distance hardly grows with resolution: the dual failure is not explained by cancelling pairs being far apart in edges; "
            "pairs a few edges apart survive, which points to the dual cycles' size (about 6 edges sharing a quarter turn) rather than to distance."
            if close_pairs
            else "The distances do not separate the graphs cleanly; see the table."
        )
    )
    body = _section("Singularities and distances against resolution", plot, out, [table, table_growth], paras)
    return summary, body


# ----------------------------------------------------------------------------------------------
# surfaces


def _surfaces(out, seeds, batch, device, dtype, progress, log, meshes=None, backend="auto"):
    from fftorch.data import resolve_mesh_path, surface_models
    from fftorch.experiments.config import SweepConfig
    from fftorch.experiments.figures import draw_fields, draw_histograms
    from fftorch.experiments.observations import RUNS, observations
    from fftorch.experiments.reproduce import observation_lines
    from fftorch.experiments.stats import summarize

    meshes = list(meshes or surface_models())
    config = SweepConfig(meshes=[resolve_mesh_path(m) for m in meshes], runs=RUNS, seeds=seeds, dtype=dtype, device_type=device.type)
    rows = _sweep(config, out, batch=batch, device=device, progress=progress, log=log, backend=backend)
    summary = summarize(rows)
    entries = observations(rows)
    atomic_json(out / "observations.json", entries)
    contrast = surface_contrast(entries)
    summary["contrast"] = contrast
    hists = {p.stem[len("hist_") :]: p for p in draw_histograms(summary, out / "sweep")}
    lines = [
        "## The primal/dual contrast per surface",
        "",
        "The contrast holds on a surface when both verdicts hold there: observation 2 (primal graph: the random "
        "starts' mean count within max(2, 25%) of the polished dedicated count, TOST) and observation 3 (dual graph: "
        "above it by more than that margin, and by more than the primal graph's excess). The tests are one "
        "Holm family over every surface (the criteria: `docs/reproduce.md`). Counts are means over the seeds, "
        "with 95% bootstrap intervals of the excess over the yardstick.",
        "",
        "| surface | primal: random vs yardstick (excess) | close (obs. 2) | dual: random vs yardstick (excess) | far (obs. 3) | dual - primal excess | contrast holds |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in contrast:
        lines.append(
            f"| {c['mesh']} | {c['primal']} | {_mark(c['primal_held'])} | {c['dual']} | {_mark(c['dual_held'])} | {c['dual_minus_primal']} | **{_mark(c['holds'])}** |"
        )
    held = sum(1 for c in contrast if c["holds"])
    lines += ["", f"The contrast holds on {held} of {len(contrast)} surfaces.", "", "## Every observation", ""]
    lines += observation_lines(entries, level="###")
    lines += ["", "## Figures", ""]
    for mesh in config.mesh_names:
        fig = draw_fields(out / "sweep", mesh)
        lines += [f"### {mesh}", "", f"![{fig.stem}]({fig.relative_to(out).as_posix()})", f"![{hists[mesh].stem}]({hists[mesh].relative_to(out).as_posix()})", ""]
    return summary, lines


def _mark(h) -> str:
    return "n/a" if h is None else ("yes" if h else "no")


def surface_contrast(entries: list[dict]) -> list[dict]:
    """Per mesh of :func:`fftorch.experiments.observations.observations`' entries: the primal
    verdict (observation 2), the dual one (observation 3, ``far``) and whether both hold."""
    primal = {e["mesh"]: e for e in entries if (e["observation"], e["variant"]) == (2, "random")}
    dual = {e["mesh"]: e for e in entries if (e["observation"], e["variant"]) == (3, "far")}
    out = []
    for mesh in dict.fromkeys(e["mesh"] for e in entries):
        p, d = primal.get(mesh), dual.get(mesh)
        if p is None and d is None:
            continue

        def side(e):
            if e is None:
                return "-"
            n = e["numbers"]
            lo, hi = n["ci_excess"]
            return f"{n['mean_excess'] + n['yardstick']:.2f} vs {n['yardstick']} ({n['mean_excess']:+.2f} [{lo:+.2f}, {hi:+.2f}])"

        gap = "-"
        if d is not None and "dual_minus_primal" in d["numbers"]:
            lo, hi = d["numbers"]["ci_dual_minus_primal"]
            gap = f"{d['numbers']['dual_minus_primal']:+.2f} [{lo:+.2f}, {hi:+.2f}]"
        ph, dh = (None if p is None else p["held"]), (None if d is None else d["held"])
        out.append({"mesh": mesh, "primal": side(p), "dual": side(d), "primal_held": ph, "dual_held": dh, "dual_minus_primal": gap,
                    "holds": None if ph is None or dh is None else bool(ph and dh)})
    return out


def solving_seconds(summary: dict) -> dict:
    """``{run: seconds}``: the solve time of each run of a summary, summed over its meshes and graphs."""
    out = {}
    for g in summary["groups"]:
        out[g["run"]] = out.get(g["run"], 0.0) + g["seconds_total"]
    return out


def evaluations(summary: dict) -> dict:
    """``{run: energy evaluations}`` of each run of a summary, summed over its meshes and graphs."""
    out = {}
    for g in summary["groups"]:
        out[g["run"]] = out.get(g["run"], 0) + g["evaluations_total"]
    return out


#: The L-BFGS run other runs' costs are compared with, the first a study has (``history``'s default
#: history size is m = 10).
BASE_RUNS = ("lbfgs:random", "lbfgs[m=10]:random")


def solving_line(summary: dict) -> str:
    """The report's line of solve times: per run, its seconds, energy evaluations and time per
    evaluation, and the ratios of both to the L-BFGS run of :data:`BASE_RUNS` where the study has
    one (a run's time is its evaluations times their cost: the line says which makes it slow)."""
    seconds, evals = solving_seconds(summary), evaluations(summary)
    base = next((r for r in BASE_RUNS if evals.get(r)), None)
    parts = []
    for run, t in seconds.items():
        n = evals.get(run, 0)
        text = f"{run} {t:.2f} s"
        if n:
            text += f" ({n} evaluations, {1e6 * t / n:.1f} us each"
            if base and run != base:
                text += f"; {n / evals[base]:.1f}x the evaluations and {t / n / (seconds[base] / evals[base]):.1f}x the cost of {base}'s"
            text += ")"
        parts.append(text)
    return "Solving time per run, all meshes and graphs (the rows' `seconds` and `evaluations`): " + ", ".join(parts) + "."


def run_study(
    name: str,
    out,
    *,
    seeds: int | None = None,
    batch: int = 64,
    device="cpu",
    dtype: str = "float64",
    backend: str = "auto",
    progress: bool = False,
    log=print,
    **kw,
) -> Path:
    """Run the named study into ``out`` and return the path of its ``report.md``.

    ``backend``: the L-BFGS backend of its ``lbfgs`` runs (:func:`fftorch.experiments.sweep.sweep`);
    ``kw``: the study's own inputs (``meshes`` for ``history``, ``optimizers`` and ``surfaces``;
    ``shapes`` and ``factors`` for ``resolution``).
    """
    import torch

    from fftorch.experiments.errors import SweepError

    if name not in STUDIES:
        raise SweepError(f'unknown study "{name}", expected one of {", ".join(STUDIES)}')
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = seeds or DEFAULT_SEEDS[name]
    device = torch.device(device)
    t0 = time.perf_counter()
    fn = {"history": _history, "optimizers": _optimizers, "resolution": _resolution, "surfaces": _surfaces}[name]
    summary, body = fn(out, seeds, batch, device, dtype, progress, log, backend=backend, **kw)
    seconds = time.perf_counter() - t0
    atomic_json(out / "summary.json", summary)
    head = [
        f"# fftorch study {name}",
        "",
        DESCRIPTIONS[name],
        "",
        f"{seeds} random seeds per run; {dtype} on {device}; this invocation took {seconds:.1f} s (a rerun resumes the sweep). "
        "Rows: `sweep/runs.csv`; statistics: `summary.json`; reproduce with `fftorch study " + name + "`.",
        "",
        solving_line(summary),
        "",
    ]
    report = out / "report.md"
    atomic_text(report, "\n".join(head + body) + "\n")
    log(f"wrote {report} ({seconds:.1f} s)")
    return report
