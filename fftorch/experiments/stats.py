"""Statistics of sweep rows: distributions of singularity counts, with bootstrap confidence intervals.

Rows are the dicts of :func:`fftorch.experiments.rows.read_rows` (or yielded by
:func:`fftorch.experiments.sweep.sweep`).
A *group* is one (mesh, graph, method, init): its rows are the seeds of one run.

* :func:`describe` summarises one group: histogram of counts, mean, median, standard deviation
  (``ddof=1``), a percentile-bootstrap confidence interval of the mean, the share of seeds that
  reach the dedicated solution's count, energy quantiles and the twist histogram.
* :func:`compare` gives the difference of two groups' mean counts with a bootstrap interval
  (independent resampling of each group).
* :func:`summarize` does both for a whole sweep, including the study's comparisons: dual vs
  primal for every seeded run, and every L-BFGS run against the dedicated solution.

Bootstrap draws come from a NumPy generator seeded from the group's name, and resample the sorted
values, so a summary does not depend on the order of the rows or of the groups.

A row whose energy is not finite (``nan`` or ``inf``: a solve that diverged) still counts in every
statistic of singularity counts, twists, convergence and iterations; only the energy quantiles
leave it out, and ``energy_nonfinite`` (only in the groups that have such rows) says how many
they left out; the quantiles are None when no energy of the group is finite. Timings that are
not finite are left out of ``seconds_total`` the same way. So the summary stays strict JSON.
"""

from __future__ import annotations

import hashlib
from collections import Counter

from pathlib import Path

import numpy as np

__all__ = ["bootstrap_mean_ci", "bootstrap_diff_ci", "describe", "compare", "group_rows", "summarize", "summary_markdown"]

N_BOOT = 10_000
LEVEL = 0.95
ENERGY_QUANTILES = (0.0, 0.25, 0.5, 0.75, 1.0)


def _rng(*key) -> np.random.Generator:
    digest = hashlib.sha256("/".join(map(str, key)).encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def _resampled_means(x: np.ndarray, rng: np.random.Generator, n_boot: int) -> np.ndarray:
    n = len(x)
    out = np.empty(n_boot)
    block = max(1, 2_000_000 // max(n, 1))  # bounded memory for large samples
    for start in range(0, n_boot, block):
        stop = min(n_boot, start + block)
        out[start:stop] = x[rng.integers(0, n, size=(stop - start, n))].mean(axis=1)
    return out


def bootstrap_mean_ci(x, *, n_boot: int = N_BOOT, level: float = LEVEL, rng=None) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of ``x`` (degenerate for one value)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        raise ValueError("bootstrap of an empty sample")
    if x.size == 1 or np.all(x == x[0]):
        return float(x[0]), float(x[0])
    rng = rng if rng is not None else np.random.default_rng(0)
    means = _resampled_means(x, rng, n_boot)
    a = (1 - level) / 2
    lo, hi = np.quantile(means, [a, 1 - a])
    return float(lo), float(hi)


def bootstrap_diff_ci(x, y, *, n_boot: int = N_BOOT, level: float = LEVEL, rng=None) -> tuple[float, float]:
    """Percentile-bootstrap interval of ``mean(x) - mean(y)``, the samples resampled independently."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.size == 0 or y.size == 0:
        raise ValueError("bootstrap of an empty sample")
    rng = rng if rng is not None else np.random.default_rng(0)
    d = _resampled_means(x, rng, n_boot) - _resampled_means(y, rng, n_boot)
    a = (1 - level) / 2
    lo, hi = np.quantile(d, [a, 1 - a])
    return float(lo), float(hi)


def group_rows(rows) -> dict:
    """``{(mesh, graph, method, init): [rows...]}`` in first-seen order."""
    groups = {}
    for r in rows:
        groups.setdefault((r["mesh"], r["graph"], r["method"], r["init"]), []).append(r)
    return groups


def _twist_text(t) -> str:
    if isinstance(t, str):
        return t
    return ";".join(str(v) for v in t)


def _dedicated_counts(groups) -> dict:
    return {(k[0], k[1]): g[0]["n_singularities"] for k, g in groups.items() if k[2] == "dedicated"}


def describe(rows, *, dedicated_count: int | None = None, n_boot: int = N_BOOT, level: float = LEVEL, key=()) -> dict:
    """Summary of one group's rows (see the module docstring)."""
    if not rows:
        raise ValueError("describe() needs at least one row")
    counts = np.array([r["n_singularities"] for r in rows], dtype=np.float64)
    energies = np.array([r["energy"] for r in rows], dtype=np.float64)
    finite = energies[np.isfinite(energies)]
    seconds = np.array([r["seconds"] for r in rows], dtype=np.float64)
    lo, hi = bootstrap_mean_ci(np.sort(counts), n_boot=n_boot, level=level, rng=_rng("mean", *key))
    first = rows[0]
    out = {
        "mesh": first["mesh"],
        "graph": first["graph"],
        "method": first["method"],
        "init": first["init"],
        "run": first["method"] + (f":{first['init']}" if first["init"] else ""),
        "n": len(rows),
        "histogram": {int(c): n for c, n in sorted(Counter(int(c) for c in counts).items())},
        "mean": float(counts.mean()),
        "median": float(np.median(counts)),
        "std": float(counts.std(ddof=1)) if len(rows) > 1 else 0.0,
        "ci_mean": [lo, hi],
        "level": level,
        "min": int(counts.min()),
        "max": int(counts.max()),
        "dedicated_count": dedicated_count,
        "share_dedicated": None if dedicated_count is None else float(np.mean(counts == dedicated_count)),
        "energy_quantiles": {str(q): float(np.quantile(finite, q)) if finite.size else None for q in ENERGY_QUANTILES},
        "twist_histogram": dict(sorted(Counter(_twist_text(r["twist"]) for r in rows).items())),
        "converged_share": float(np.mean([bool(r["converged"]) for r in rows])),
        "iterations_median": float(np.median([r["iterations"] for r in rows])),
        "seconds_total": float(seconds[np.isfinite(seconds)].sum()),
    }
    if finite.size < energies.size:
        out["energy_nonfinite"] = int(energies.size - finite.size)
    return out


def compare(rows_a, rows_b, *, n_boot: int = N_BOOT, level: float = LEVEL, key=()) -> dict:
    """``mean count(a) - mean count(b)`` with a bootstrap interval, and the ratio of the means."""
    a = np.array([r["n_singularities"] for r in rows_a], dtype=np.float64)
    b = np.array([r["n_singularities"] for r in rows_b], dtype=np.float64)
    lo, hi = bootstrap_diff_ci(np.sort(a), np.sort(b), n_boot=n_boot, level=level, rng=_rng("diff", *key))
    diff = float(a.mean() - b.mean())
    return {
        "mean_a": float(a.mean()),
        "mean_b": float(b.mean()),
        "diff": diff,
        "ci_diff": [lo, hi],
        "ratio": float(a.mean() / b.mean()) if b.mean() else None,  # None: no ratio to a zero mean
        "level": level,
        "significant": bool(lo > 0 or hi < 0),
        "n_a": len(a),
        "n_b": len(b),
    }


def summarize(rows, *, n_boot: int = N_BOOT, level: float = LEVEL) -> dict:
    """Every group's :func:`describe` and the study's comparisons.

    ``comparisons`` holds ``dual_vs_primal`` (per mesh and seeded run: dual minus primal) and
    ``vs_dedicated`` (per mesh, graph and L-BFGS run: the run minus the dedicated count).
    """
    rows = list(rows)
    groups = group_rows(rows)
    dedicated = _dedicated_counts(groups)
    described = [
        describe(g, dedicated_count=dedicated.get((k[0], k[1])), n_boot=n_boot, level=level, key=k) for k, g in groups.items()
    ]
    dual_vs_primal = []
    for (mesh, graph, method, init), g in groups.items():
        other = groups.get((mesh, "primal", method, init))
        if graph != "dual" or other is None or init != "random":
            continue
        c = compare(g, other, n_boot=n_boot, level=level, key=("dual-primal", mesh, method, init))
        dual_vs_primal.append({"mesh": mesh, "run": f"{method}:{init}", **c})
    vs_dedicated = []
    for (mesh, graph, method, init), g in groups.items():
        ded = groups.get((mesh, graph, "dedicated", ""))
        if method == "dedicated" or ded is None:
            continue
        c = compare(g, ded, n_boot=n_boot, level=level, key=("vs-dedicated", mesh, graph, method, init))
        vs_dedicated.append({"mesh": mesh, "graph": graph, "run": f"{method}:{init}", **c})
    return {
        "n_rows": len(rows),
        "n_boot": n_boot,
        "groups": described,
        "comparisons": {"dual_vs_primal": dual_vs_primal, "vs_dedicated": vs_dedicated},
    }


def _fmt_hist(h: dict) -> str:
    return " ".join(f"{k}:{v}" for k, v in h.items())


def write_summary(folder, summary: dict) -> None:
    """``summary.json`` (strict JSON) and ``summary.md`` (:func:`summary_markdown`) in ``folder``."""
    from fftorch._io import atomic_json, atomic_text

    atomic_json(Path(folder) / "summary.json", summary)
    atomic_text(Path(folder) / "summary.md", summary_markdown(summary) + "\n")


def summary_markdown(summary: dict) -> str:
    """The tables of :func:`summarize` as Markdown."""
    pct = int(round(summary["groups"][0]["level"] * 100)) if summary["groups"] else 95
    lines = ["# Sweep summary", "", f"{summary['n_rows']} rows; intervals are {pct}% percentile bootstraps ({summary['n_boot']} resamples).", ""]
    meshes = list(dict.fromkeys(g["mesh"] for g in summary["groups"]))
    for mesh in meshes:
        lines += [f"## {mesh}", ""]
        lines += [
            "| graph | run | seeds | singularities mean [CI] | median | std | min-max | = dedicated | energy median | twist | converged |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for g in summary["groups"]:
            if g["mesh"] != mesh:
                continue
            share = "" if g["share_dedicated"] is None else f"{100 * g['share_dedicated']:.0f}%"
            twist = ", ".join(f"{t or '-'} x{n}" for t, n in g["twist_histogram"].items())
            median = g["energy_quantiles"]["0.5"]
            energy = "-" if median is None else f"{median:.3f}"
            if g.get("energy_nonfinite"):
                energy += f" ({g['energy_nonfinite']} not finite)"
            lines.append(
                f"| {g['graph']} | {g['run']} | {g['n']} | {g['mean']:.2f} [{g['ci_mean'][0]:.2f}, {g['ci_mean'][1]:.2f}] | "
                f"{g['median']:g} | {g['std']:.2f} | {g['min']}-{g['max']} | {share} | "
                f"{energy} | {twist} | {100 * g['converged_share']:.0f}% |"
            )
        lines.append("")
        hist = [g for g in summary["groups"] if g["mesh"] == mesh and g["n"] > 1]
        if hist:
            lines += ["Histograms (singularities:seeds):", ""]
            lines += [f"- {g['graph']} {g['run']}: {_fmt_hist(g['histogram'])}" for g in hist]
            lines.append("")
    comp = summary["comparisons"]
    if comp["dual_vs_primal"]:
        lines += ["## Dual vs primal (random starts)", "", "| mesh | run | primal mean | dual mean | dual - primal [CI] | ratio |", "|---|---|---|---|---|---|"]
        for c in comp["dual_vs_primal"]:
            ratio = "-" if c["ratio"] is None else f"{c['ratio']:.2f}"
            lines.append(
                f"| {c['mesh']} | {c['run']} | {c['mean_b']:.2f} | {c['mean_a']:.2f} | "
                f"{c['diff']:+.2f} [{c['ci_diff'][0]:+.2f}, {c['ci_diff'][1]:+.2f}] | {ratio} |"
            )
        lines.append("")
    if comp["vs_dedicated"]:
        lines += ["## Against the dedicated solution", "", "| mesh | graph | run | dedicated | run mean | run - dedicated [CI] |", "|---|---|---|---|---|---|"]
        for c in comp["vs_dedicated"]:
            lines.append(
                f"| {c['mesh']} | {c['graph']} | {c['run']} | {c['mean_b']:g} | {c['mean_a']:.2f} | "
                f"{c['diff']:+.2f} [{c['ci_diff'][0]:+.2f}, {c['ci_diff'][1]:+.2f}] |"
            )
        lines.append("")
    return "\n".join(lines)
