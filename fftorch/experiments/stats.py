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
  primal for every seeded run, and every L-BFGS run against the dedicated solution; and, in
  ``paired_comparisons``, every two seeded runs of one (mesh, graph) compared seed by seed.

Runs on the same seeds start from the same fields, so they are compared by paired differences:

* :func:`paired_diff_ci`: the mean of the paired differences with a BCa bootstrap interval and a
  two-sided bootstrap p-value for a zero mean (the p-value the BCa interval implies);
* :func:`tost`: a paired equivalence test (two one-sided t tests) with a stated margin;
* :func:`mean_test` (one sample against a value) and :func:`welch_test` (two independent
  samples): one-sided t tests, for the verdicts of ``fftorch reproduce``;
* :func:`holm`: Holm-Bonferroni adjusted p-values, for the family of tests one report makes;
* :func:`compare_paired` pairs two groups' rows by seed and runs both tests, and
  :func:`adjust_family` Holm-corrects a list of its results; :func:`paired_verdict` words one.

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
from statistics import NormalDist

import numpy as np

__all__ = [
    "bootstrap_mean_ci",
    "bootstrap_diff_ci",
    "paired_diff_ci",
    "holm",
    "tost",
    "mean_test",
    "welch_test",
    "compare_paired",
    "adjust_family",
    "paired_verdict",
    "describe",
    "compare",
    "group_rows",
    "paired_comparisons",
    "summarize",
    "summary_markdown",
]

N_BOOT = 10_000
LEVEL = 0.95
#: The equivalence margin of the paired comparisons, in singularities: two runs are called
#: equivalent only when a TOST shows their mean difference lies within plus or minus this.
MARGIN = 0.5
_NORMAL = NormalDist()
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


def _share_below(boot: np.ndarray, value: float) -> float:
    """Share of ``boot`` below ``value``, ties counted half, kept inside ``(0, 1)``."""
    n = boot.size
    share = (np.count_nonzero(boot < value) + 0.5 * np.count_nonzero(boot == value)) / n
    return float(min(max(share, 0.5 / n), 1 - 0.5 / n))


def _bca_alpha(boot: np.ndarray, z0: float, acc: float, value: float) -> float:
    """The nominal lower-tail level whose BCa endpoint is ``value`` (0 or 1 beyond every endpoint)."""
    w = _NORMAL.inv_cdf(_share_below(boot, value)) - z0
    den = 1 + acc * w
    if den <= 0:
        return 0.0 if acc > 0 else 1.0
    return _NORMAL.cdf(w / den - z0)


def paired_diff_ci(x, y, *, n_boot: int = N_BOOT, level: float = LEVEL, rng=None) -> dict:
    """Mean of the paired differences ``x - y`` with a BCa bootstrap interval and a p-value.

    ``x[i]`` and ``y[i]`` are one pair (the same seed). Returns ``{diff, ci, p, n}``: ``ci`` is the
    BCa interval at ``level`` (bias correction from the share of resampled means below the mean,
    acceleration from the jackknife), ``p`` the two-sided p-value for a zero mean difference,
    ``2 min(alpha0, 1 - alpha0)`` where ``alpha0`` is the lower-tail level at which the BCa
    interval's endpoint reaches 0, so ``p < 1 - level`` exactly when the interval excludes 0, except
    that ``p`` is never below ``1 / n_boot`` (the bootstrap's resolution) nor below ``2^(1 - n)``
    (the smallest p-value of the exact sign-flip test of ``n`` pairs: a few pairs cannot show more,
    so with ``n <= 5`` nothing is significant at 5%). When all differences equal ``d`` the interval
    is ``[d, d]`` and ``p`` is 1 for ``d == 0``, else ``2^(1 - n)``.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"paired samples need equal 1-D shapes, got {x.shape} and {y.shape}")
    if x.size == 0:
        raise ValueError("bootstrap of an empty sample")
    d = x - y
    mean = float(d.mean())
    floor = min(1.0, 2.0 ** (1 - d.size))  # the exact sign-flip test's smallest two-sided p-value
    if np.all(d == d[0]):
        return {"diff": mean, "ci": [mean, mean], "p": 1.0 if mean == 0 else floor, "n": int(d.size)}
    rng = rng if rng is not None else np.random.default_rng(0)
    boot = _resampled_means(d, rng, n_boot)
    z0 = _NORMAL.inv_cdf(_share_below(boot, mean))
    c = d - mean  # jackknife of the mean: theta_(i) - mean(theta_(.)) = -c_i / (n - 1)
    acc = float((c**3).sum() / (6 * (c**2).sum() ** 1.5))
    z = np.array([_NORMAL.inv_cdf((1 - level) / 2), _NORMAL.inv_cdf((1 + level) / 2)])
    den = 1 - acc * (z0 + z)  # > 0 for a mean (|acc| <= 1/6); beyond it the endpoint is the extreme
    adjusted = np.array([_NORMAL.cdf(z0 + (z0 + v) / e) if e > 0 else float(v > 0) for v, e in zip(z, den)])
    lo, hi = np.quantile(boot, adjusted)
    a0 = _bca_alpha(boot, z0, acc, 0.0)
    p = min(1.0, max(2 * min(a0, 1 - a0), 1 / n_boot, floor))  # no finer than the bootstrap or n resolves
    return {"diff": mean, "ci": [float(lo), float(hi)], "p": float(p), "n": int(d.size)}


def holm(pvalues) -> np.ndarray:
    """Holm-Bonferroni adjusted p-values, in the input's order (monotone in the p-values, at most 1).

    The k-th smallest of m p-values becomes ``max_{j <= k} min(1, (m - j + 1) p_(j))``; rejecting
    where the adjusted value is below alpha controls the family-wise error rate at alpha.
    """
    p = np.asarray(pvalues, dtype=np.float64).reshape(-1)
    if np.any(~np.isfinite(p)) or np.any((p < 0) | (p > 1)):
        raise ValueError("holm() needs p-values in [0, 1]")
    m = p.size
    order = np.argsort(p, kind="stable")
    adjusted = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adjusted
    return out


def mean_test(d, value: float = 0.0, *, alternative: str) -> float:
    """One-sided p-value of a one-sample t test on ``d``: ``alternative="greater"`` tests
    H1 ``mean(d) > value``, ``"less"`` H1 ``mean(d) < value`` (Student's t, ``n - 1`` degrees of
    freedom). With one value nothing is shown (``p = 1``); when all values are equal (``t``
    undefined) it is the one-sided sign test: ``2^-n`` if every value lies strictly on the
    alternative's side of ``value``, else 1.
    """
    from scipy.stats import t as student

    if alternative not in ("greater", "less"):
        raise ValueError(f'mean_test() alternative must be "greater" or "less", got {alternative!r}')
    d = np.asarray(d, dtype=np.float64)
    if d.ndim != 1 or d.size == 0:
        raise ValueError("mean_test() needs a non-empty 1-D sample")
    n = d.size
    if n == 1:
        return 1.0
    sign = 1.0 if alternative == "greater" else -1.0
    mean, se = float(d.mean()), float(d.std(ddof=1) / np.sqrt(n))
    if se == 0:
        return 0.5**n if sign * (mean - value) > 0 else 1.0
    return float(student.sf(sign * (mean - value) / se, n - 1))


def welch_test(x, y, *, alternative: str = "greater") -> float:
    """One-sided p-value of Welch's t test between two independent samples: ``"greater"`` tests
    H1 ``mean(x) > mean(y)``, ``"less"`` the reverse. For samples that do not share their draws
    (two graphs, two meshes); samples on the same seeds go to :func:`paired_diff_ci`. When both
    samples are constant it is the sign test of the smaller one, ``2^-min(n_x, n_y)`` on the
    alternative's side, else 1; fewer than two values in either shows nothing (``p = 1``).
    """
    from scipy.stats import ttest_ind

    if alternative not in ("greater", "less"):
        raise ValueError(f'welch_test() alternative must be "greater" or "less", got {alternative!r}')
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 1 or y.ndim != 1 or min(x.size, y.size) < 2:
        return 1.0
    sign = 1.0 if alternative == "greater" else -1.0
    if x.std() == 0 and y.std() == 0:
        return 0.5 ** min(x.size, y.size) if sign * (x.mean() - y.mean()) > 0 else 1.0
    import warnings

    with warnings.catch_warnings():  # scipy warns of "precision loss" when one sample is constant: exact here
        warnings.filterwarnings("ignore", "Precision loss occurred", RuntimeWarning)
        return float(ttest_ind(x, y, equal_var=False, alternative=alternative).pvalue)


def tost(x, y, margin: float = MARGIN, *, level: float = LEVEL) -> dict:
    """Paired equivalence test of ``x - y`` within ``(-margin, margin)``: two one-sided t tests.

    H0: the mean difference is at most ``-margin`` or at least ``+margin``. ``p`` is the larger of
    the two one-sided p-values (:func:`mean_test` on the paired differences); ``equivalent`` is
    ``p < 1 - level``, the same as the ``1 - 2 (1 - level)`` t interval lying inside the margin.
    With one pair nothing is shown (``p = 1``); with all differences equal, ``p`` is ``2^-n``
    (sign tests) inside the margin and 1 outside.
    """
    if not margin > 0:
        raise ValueError(f"tost() needs a positive margin, got {margin}")
    d = np.asarray(x, dtype=np.float64) - np.asarray(y, dtype=np.float64)
    if d.ndim != 1 or d.size == 0:
        raise ValueError("tost() needs two non-empty paired 1-D samples")
    p_lower = mean_test(d, -margin, alternative="greater")  # H0: mean <= -margin
    p_upper = mean_test(d, margin, alternative="less")  # H0: mean >= +margin
    p = max(p_lower, p_upper)
    return {"margin": float(margin), "p": p, "p_lower": p_lower, "p_upper": p_upper, "equivalent": bool(p < 1 - level)}


def _seed_array(rows, side: str) -> np.ndarray:
    seeds = [r["seed"] for r in rows]
    if any(s is None or s == "" for s in seeds):
        raise ValueError(f"compare_paired(): run {side} has a seedless row, pairing needs a seed on every row")
    seeds = np.asarray(seeds, dtype=np.int64)
    values, counts = np.unique(seeds, return_counts=True)
    if np.any(counts > 1):
        raise ValueError(f"compare_paired(): run {side} has seed {int(values[counts > 1][0])} more than once")
    return seeds


def compare_paired(rows_a, rows_b, *, margin: float = MARGIN, n_boot: int = N_BOOT, level: float = LEVEL, key=()) -> dict:
    """``count(a) - count(b)`` seed by seed: BCa interval, p-value and a TOST within ``margin``.

    Rows are paired by ``seed``; seeds present on one side only are left out and counted in
    ``n_unmatched``. Means, difference and tests use the ``n`` matched pairs, in seed order (so the
    result does not depend on the rows' order). ``p`` and ``p_equivalence`` are not adjusted for
    multiplicity: :func:`adjust_family` adds the Holm-adjusted values and the verdicts.
    """
    sa, sb = _seed_array(rows_a, "a"), _seed_array(rows_b, "b")
    common, ia, ib = np.intersect1d(sa, sb, assume_unique=True, return_indices=True)
    if common.size == 0:
        raise ValueError("compare_paired(): the two groups have no seed in common")
    a = np.array([r["n_singularities"] for r in rows_a], dtype=np.float64)[ia]
    b = np.array([r["n_singularities"] for r in rows_b], dtype=np.float64)[ib]
    res = paired_diff_ci(a, b, n_boot=n_boot, level=level, rng=_rng("paired", *key))
    eq = tost(a, b, margin, level=level)
    return {
        "n": int(common.size),
        "n_unmatched": int(sa.size + sb.size - 2 * common.size),
        "mean_a": float(a.mean()),
        "mean_b": float(b.mean()),
        "diff": res["diff"],
        "ci_diff": res["ci"],
        "level": level,
        "p": res["p"],
        "margin": eq["margin"],
        "p_equivalence": eq["p"],
    }


def adjust_family(comparisons: list, *, level: float = LEVEL) -> list:
    """The family's :func:`compare_paired` results with Holm-adjusted p-values and verdicts.

    Adds ``p_holm`` and ``p_equivalence_holm`` (difference tests and equivalence tests are each
    Holm-corrected over the whole list), ``significant`` (``p_holm < 1 - level``) and
    ``equivalent`` (``p_equivalence_holm < 1 - level``), and ``family`` (the list's length).
    """
    p = holm([c["p"] for c in comparisons])
    q = holm([c["p_equivalence"] for c in comparisons])
    alpha = 1 - level
    return [
        {**c, "p_holm": float(pi), "p_equivalence_holm": float(qi), "significant": bool(pi < alpha), "equivalent": bool(qi < alpha), "family": len(comparisons)}
        for c, pi, qi in zip(comparisons, p, q)
    ]


def paired_verdict(c: dict) -> str:
    """One comparison of :func:`adjust_family` in words, by the wording rule of docs/statistics.md.

    "differs" only when the Holm-adjusted difference test rejects, "no difference beyond
    +-margin" only when the Holm-adjusted equivalence test shows it; otherwise the interval alone.
    """
    pct = int(round(100 * c["level"]))
    text = f"{c['diff']:+.2f} [{c['ci_diff'][0]:+.2f}, {c['ci_diff'][1]:+.2f}]"
    if c["significant"] and c["equivalent"]:
        return f"{text}: differs (Holm p = {c['p_holm']:.3g}), by less than the margin +-{c['margin']:g}"
    if c["significant"]:
        return f"{text}: differs (Holm p = {c['p_holm']:.3g})"
    if c["equivalent"]:
        return f"{text}: no difference beyond +-{c['margin']:g} (equivalence, Holm p = {c['p_equivalence_holm']:.3g})"
    return f"{text} ({pct}% interval, Holm p = {c['p_holm']:.3g}): neither a difference nor equivalence within +-{c['margin']:g} shown"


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
        "evaluations_total": int(sum(r["evaluations"] for r in rows)),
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
    ``vs_dedicated`` (per mesh, graph and L-BFGS run: the run minus the dedicated count);
    ``paired_comparisons`` is :func:`paired_comparisons` (one Holm family).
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
        "paired_comparisons": paired_comparisons(groups, n_boot=n_boot, level=level),
    }


def _seeded(g) -> bool:
    return all(r["seed"] is not None and r["seed"] != "" for r in g)


def paired_comparisons(groups: dict, *, margin: float = MARGIN, n_boot: int = N_BOOT, level: float = LEVEL) -> list:
    """Every two seeded runs of one (mesh, graph) with seeds in common, compared seed by seed.

    ``groups`` is :func:`group_rows`'s dict. For runs in first-seen order, each entry is the later
    run (``run_a``) minus the earlier one (``run_b``): :func:`compare_paired`, then Holm over the
    whole list (:func:`adjust_family`), so the list is one family.
    """
    out = []
    cells = {}
    for k, g in groups.items():
        if _seeded(g):
            cells.setdefault((k[0], k[1]), []).append((k, g))
    for (mesh, graph), runs in cells.items():
        for j, (kb, gb) in enumerate(runs):
            for ka, ga in runs[j + 1 :]:
                if np.intersect1d(_seed_array(ga, _run_name(ka)), _seed_array(gb, _run_name(kb))).size == 0:
                    continue  # no seed in common: nothing to pair
                c = compare_paired(ga, gb, margin=margin, n_boot=n_boot, level=level, key=(*ka, *kb[2:]))
                out.append({"mesh": mesh, "graph": graph, "run_a": _run_name(ka), "run_b": _run_name(kb), **c})
    return adjust_family(out, level=level)


def _run_name(k) -> str:
    return k[2] + (f":{k[3]}" if k[3] else "")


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
    paired = summary.get("paired_comparisons") or []
    if paired:  # only sweeps with two seeded runs on one graph have this section
        lines += [
            "## Paired comparisons (same seeds)",
            "",
            f"{len(paired)} comparisons, one family: BCa intervals of the mean paired difference, p-values Holm-adjusted; "
            f"equivalence by two one-sided t tests within +-{paired[0]['margin']:g} singularities, Holm-adjusted.",
            "",
            "| mesh | graph | a | b | pairs | a - b [CI] | Holm p | equivalence Holm p | verdict |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for c in paired:
            verdict = "differs" if c["significant"] else ("equivalent" if c["equivalent"] else "interval only")
            if c["significant"] and c["equivalent"]:
                verdict = "differs, within the margin"
            lines.append(
                f"| {c['mesh']} | {c['graph']} | {c['run_a']} | {c['run_b']} | {c['n']} | "
                f"{c['diff']:+.2f} [{c['ci_diff'][0]:+.2f}, {c['ci_diff'][1]:+.2f}] | {c['p_holm']:.3g} | {c['p_equivalence_holm']:.3g} | {verdict} |"
            )
        lines.append("")
    return "\n".join(lines)
