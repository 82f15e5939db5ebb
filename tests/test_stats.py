"""Statistics against hand-computed values, and the bootstrap's statistical properties."""

import math

import numpy as np
import pytest

from fftorch.experiments import stats


def _row(mesh, graph, method, init, seed, count, energy=1.0, twist=(0,), converged=True, iterations=10, seconds=0.5):
    return {
        "mesh": mesh,
        "graph": graph,
        "method": method,
        "init": init,
        "seed": seed,
        "energy": energy,
        "iterations": iterations,
        "evaluations": iterations + 1,
        "converged": converged,
        "status": "converged_change",
        "n_singularities": count,
        "n_positive": count // 2,
        "n_negative": count - count // 2,
        "index_sum": 0,
        "twist": twist,
        "n_nodes": 10,
        "n_free": 5,
        "seconds": seconds,
    }


def test_describe_by_hand():
    counts = [1, 2, 2, 5]
    energies = [4.0, 1.0, 3.0, 2.0]
    twists = [(0,), (1,), (0,), (0,)]
    rows = [_row("m", "dual", "lbfgs", "random", s, c, e, t, converged=s != 3) for s, (c, e, t) in enumerate(zip(counts, energies, twists))]
    d = stats.describe(rows, dedicated_count=2)
    assert d["n"] == 4 and d["run"] == "lbfgs:random"
    assert d["histogram"] == {1: 1, 2: 2, 5: 1}
    assert d["mean"] == 2.5 and d["median"] == 2.0
    assert d["std"] == pytest.approx(math.sqrt(3.0))  # ((1.5^2 + .5^2 + .5^2 + 2.5^2) / 3) = 3
    assert d["share_dedicated"] == 0.5
    assert (d["min"], d["max"]) == (1, 5)
    # quantiles of 1, 2, 3, 4 by linear interpolation
    assert d["energy_quantiles"] == {"0.0": 1.0, "0.25": 1.75, "0.5": 2.5, "0.75": 3.25, "1.0": 4.0}
    assert d["twist_histogram"] == {"0": 3, "1": 1}
    assert d["converged_share"] == 0.75 and d["iterations_median"] == 10 and d["seconds_total"] == 2.0
    assert d["evaluations_total"] == sum(r["evaluations"] for r in rows) == 44
    lo, hi = d["ci_mean"]
    assert 1 <= lo < 2.5 < hi <= 5  # resampled means lie between min and max
    assert stats.describe(rows)["share_dedicated"] is None


def test_bootstrap_degenerate_and_deterministic():
    assert stats.bootstrap_mean_ci([3, 3, 3]) == (3.0, 3.0)
    assert stats.bootstrap_mean_ci([7]) == (7.0, 7.0)
    x = np.arange(20) % 7
    assert stats.bootstrap_mean_ci(x, rng=np.random.default_rng(5)) == stats.bootstrap_mean_ci(x, rng=np.random.default_rng(5))
    y = x + np.linspace(0, 0.1, x.size)  # off the grid of means, where quantiles of different draws differ
    assert stats.bootstrap_mean_ci(y, rng=np.random.default_rng(5)) != stats.bootstrap_mean_ci(y, rng=np.random.default_rng(6))  # the rng is used
    with pytest.raises(ValueError):
        stats.bootstrap_mean_ci([])


def test_bootstrap_matches_normal_theory():
    rng = np.random.default_rng(0)
    x = rng.poisson(12.0, size=400).astype(float)
    lo, hi = stats.bootstrap_mean_ci(x, rng=np.random.default_rng(1))
    half = 1.959964 * x.std(ddof=1) / math.sqrt(len(x))
    assert (lo + hi) / 2 == pytest.approx(x.mean(), abs=0.1 * half)
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.1)


def test_bootstrap_coverage():
    """The 95% interval covers the true mean in about 95% of repeated experiments."""
    rng = np.random.default_rng(2)
    trials, hits = 300, 0
    for _ in range(trials):
        x = rng.poisson(5.0, size=60)
        lo, hi = stats.bootstrap_mean_ci(x, n_boot=800, rng=rng)
        hits += lo <= 5.0 <= hi
    assert 0.89 <= hits / trials <= 0.99


def test_compare_by_hand():
    a = [_row("m", "dual", "lbfgs", "random", s, c) for s, c in enumerate([10, 12, 14])]
    b = [_row("m", "primal", "lbfgs", "random", s, c) for s, c in enumerate([2, 3, 4])]
    c = stats.compare(a, b)
    assert (c["mean_a"], c["mean_b"], c["diff"], c["ratio"]) == (12.0, 3.0, 9.0, 4.0)
    lo, hi = c["ci_diff"]
    assert 6 <= lo <= 9 <= hi <= 12 and c["significant"]  # resampled differences lie in [10-4, 14-2]
    same = stats.compare(b, b)
    assert same["diff"] == 0 and not same["significant"]
    lo, hi = stats.bootstrap_diff_ci([1, 2, 3, 4], [1, 2, 3, 4], rng=np.random.default_rng(0))
    assert lo < 0 < hi


def test_summarize_groups_and_comparisons():
    rows = []
    for graph, counts in (("primal", [4, 4, 5, 6]), ("dual", [9, 11, 12, 20])):
        rows.append(_row("duck", graph, "dedicated", "", None, 4))
        rows += [_row("duck", graph, "lbfgs", "random", s, c) for s, c in enumerate(counts)]
        rows.append(_row("duck", graph, "lbfgs", "front", None, 4 if graph == "primal" else 6))
    s = stats.summarize(rows)
    assert s["n_rows"] == len(rows)
    assert [(g["graph"], g["run"]) for g in s["groups"]] == [
        ("primal", "dedicated"),
        ("primal", "lbfgs:random"),
        ("primal", "lbfgs:front"),
        ("dual", "dedicated"),
        ("dual", "lbfgs:random"),
        ("dual", "lbfgs:front"),
    ]
    primal = s["groups"][1]
    assert primal["share_dedicated"] == 0.5 and primal["dedicated_count"] == 4
    (dvp,) = s["comparisons"]["dual_vs_primal"]  # random starts only
    assert (dvp["run"], dvp["mean_a"], dvp["mean_b"], dvp["diff"]) == ("lbfgs:random", 13.0, 4.75, 8.25)
    vs = {(c["graph"], c["run"]): c["diff"] for c in s["comparisons"]["vs_dedicated"]}
    assert vs == {("primal", "lbfgs:random"): 0.75, ("primal", "lbfgs:front"): 0.0, ("dual", "lbfgs:random"): 9.0, ("dual", "lbfgs:front"): 2.0}
    # independent of row order
    assert stats.summarize(list(reversed(rows)))["comparisons"]["dual_vs_primal"][0]["ci_diff"] == dvp["ci_diff"]
    md = stats.summary_markdown(s)
    assert "| dual | lbfgs:random | 4 | 13.00 [" in md
    assert "| duck | lbfgs:random | 4.75 | 13.00 | +8.25 [" in md
    assert "- dual lbfgs:random: 9:1 11:1 12:1 20:1" in md


def test_bootstrap_against_the_exact_bootstrap_distribution():
    """For n = 5 every resample can be enumerated: the Monte Carlo interval matches the exact one."""
    from itertools import product

    x = np.array([0.0, 1.0, 1.0, 4.0, 9.0])
    means = np.sort([x[list(idx)].mean() for idx in product(range(5), repeat=5)])  # 3125 equally likely
    exact_lo, exact_hi = means[int(0.025 * len(means))], means[int(0.975 * len(means)) - 1]
    lo, hi = stats.bootstrap_mean_ci(x, n_boot=20_000, rng=np.random.default_rng(4))
    assert abs(lo - exact_lo) <= 0.2 + 1e-12 and abs(hi - exact_hi) <= 0.2 + 1e-12  # one step of the mean's lattice


def test_ratio_to_a_zero_mean_is_none():
    a = [_row("m", "dual", "lbfgs", "random", s, c) for s, c in enumerate([3, 5])]
    b = [_row("m", "primal", "lbfgs", "random", s, 0) for s in range(2)]
    assert stats.compare(a, b)["ratio"] is None
