"""Paired statistics: the BCa interval's coverage, its p-value, Holm's adjustment, the TOST and
the pairing of rows by seed."""

import numpy as np
import pytest
from scipy import stats as sps

from fftorch.experiments import stats


def _rows(run, seeds, counts):
    method, init = run.split(":")
    return [{"mesh": "m", "graph": "dual", "method": method, "init": init, "seed": s, "n_singularities": c} for s, c in zip(seeds, counts)]


def test_bca_coverage_on_skewed_pairs():
    """200 paired samples of n = 32 whose differences are exponential (skewed): the 95% BCa
    interval covers the true mean difference in 90-99% of them, and the p-value for the true
    mean (shifted to 0) rejects at 5% about as often as the interval misses."""
    rng = np.random.default_rng(11)
    trials, hits, rejections = 200, 0, 0
    for _ in range(trials):
        y = rng.poisson(6.0, size=32).astype(float)
        x = y + rng.exponential(2.0, size=32)  # true mean difference 2
        r = stats.paired_diff_ci(x, y, n_boot=2000, rng=rng)
        hits += r["ci"][0] <= 2.0 <= r["ci"][1]
        rejections += stats.paired_diff_ci(x - 2.0, y, n_boot=2000, rng=rng)["p"] < 0.05
    assert 0.90 <= hits / trials <= 0.99
    assert 0.01 <= rejections / trials <= 0.10


def test_bca_corrects_skew_where_the_percentile_interval_does_not():
    """For right-skewed differences the BCa interval lies to the right of the percentile one
    (both from the same resamples), and both contain the sample mean."""
    rng = np.random.default_rng(3)
    d = rng.exponential(1.0, size=40) ** 2
    r = stats.paired_diff_ci(d, np.zeros_like(d), rng=np.random.default_rng(0))
    lo, hi = stats.bootstrap_mean_ci(d, rng=np.random.default_rng(0))
    assert r["ci"][0] > lo and r["ci"][1] > hi
    assert r["ci"][0] < d.mean() < r["ci"][1]
    assert r["diff"] == pytest.approx(d.mean()) and r["n"] == 40


def test_bca_symmetric_data_match_the_percentile_interval():
    x = np.concatenate([np.arange(-10, 11), -np.arange(-10, 11)]).astype(float)  # symmetric about 0
    r = stats.paired_diff_ci(x, np.zeros_like(x), rng=np.random.default_rng(1))
    lo, hi = stats.bootstrap_mean_ci(x, rng=np.random.default_rng(1))
    assert r["ci"] == pytest.approx([lo, hi], abs=0.05)  # z0 ~ 0, acceleration 0
    assert r["p"] > 0.5


def test_p_value_agrees_with_the_interval():
    """p < 1 - level exactly when the interval at level excludes 0 (same resamples)."""
    rng = np.random.default_rng(7)
    for shift, level in [(0.0, 0.95), (0.4, 0.95), (0.9, 0.95), (1.5, 0.95), (0.6, 0.8), (0.2, 0.5)]:
        y = rng.poisson(4.0, size=30).astype(float)
        x = y + rng.exponential(1.0, size=30) - 1.0 + shift
        r = stats.paired_diff_ci(x, y, level=level, rng=np.random.default_rng(5))
        excludes = r["ci"][0] > 0 or r["ci"][1] < 0
        assert (r["p"] < 1 - level) == excludes, (shift, level, r)


def test_paired_degenerate_and_deterministic():
    assert stats.paired_diff_ci([3, 4, 5], [1, 2, 3]) == {"diff": 2.0, "ci": [2.0, 2.0], "p": 0.25, "n": 3}  # sign flips: 2 / 2^3
    assert stats.paired_diff_ci([1, 2, 1], [0, 0, 0])["p"] == 0.25  # every resample > 0, yet 3 pairs show no more
    assert stats.paired_diff_ci([3, 4], [3, 4]) == {"diff": 0.0, "ci": [0.0, 0.0], "p": 1.0, "n": 2}
    assert stats.paired_diff_ci([5], [1])["p"] == 1.0  # one pair tests nothing
    x, y = np.arange(12) % 5, np.arange(12) % 3
    assert stats.paired_diff_ci(x, y, rng=np.random.default_rng(2)) == stats.paired_diff_ci(x, y, rng=np.random.default_rng(2))
    with pytest.raises(ValueError, match="equal 1-D shapes"):
        stats.paired_diff_ci([1, 2], [1, 2, 3])
    with pytest.raises(ValueError, match="empty"):
        stats.paired_diff_ci([], [])


def test_paired_beats_unpaired_on_correlated_runs():
    """Runs from the same starts share most of their variance: pairing narrows the interval."""
    rng = np.random.default_rng(4)
    base = rng.poisson(20.0, size=32).astype(float)
    x, y = base + rng.integers(0, 3, size=32), base + rng.integers(0, 2, size=32)
    paired = stats.paired_diff_ci(x, y, rng=np.random.default_rng(0))["ci"]
    unpaired = stats.bootstrap_diff_ci(x, y, rng=np.random.default_rng(0))
    assert paired[1] - paired[0] < 0.5 * (unpaired[1] - unpaired[0])
    assert paired[0] > 0 > unpaired[0]  # shown only when paired


def _naive_holm(p):
    m = len(p)
    order = sorted(range(m), key=lambda i: (p[i], i))
    out, running = [0.0] * m, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


def test_holm_by_hand_and_against_a_naive_implementation():
    # sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1 -> 0.02, 0.03, 0.06, max(0.04, 0.06)
    assert stats.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert stats.holm([0.5, 0.9]).tolist() == [1.0, 1.0]  # capped at 1
    assert stats.holm([]).size == 0
    rng = np.random.default_rng(0)
    for m in (1, 2, 7, 40):
        p = np.round(rng.uniform(0, 0.2, size=m), 2)  # rounding makes ties
        adj = stats.holm(p)
        assert adj == pytest.approx(_naive_holm(p.tolist()))
        assert np.all(adj >= p) and np.all(adj <= 1)
        order = np.argsort(p, kind="stable")
        assert np.all(np.diff(adj[order]) >= 0)  # monotone in the p-values
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        stats.holm([0.1, 1.5])


def test_tost_against_scipy_one_sided_t_tests():
    d = np.array([0.1, -0.2, 0.3, 0.0, 0.2, -0.1, 0.4, 0.1])
    r = stats.tost(d, np.zeros_like(d), 0.5)
    lower = sps.ttest_1samp(d + 0.5, 0.0, alternative="greater").pvalue  # H0: mean <= -0.5
    upper = sps.ttest_1samp(d - 0.5, 0.0, alternative="less").pvalue  # H0: mean >= +0.5
    assert r["p_lower"] == pytest.approx(lower) and r["p_upper"] == pytest.approx(upper)
    assert r["p"] == pytest.approx(max(lower, upper)) and r["equivalent"]
    # equivalent at 5% exactly when the 90% t interval lies inside the margin
    for margin in (0.1, 0.2, 0.25, 0.3, 0.5):
        lo, hi = sps.t.interval(0.90, d.size - 1, loc=d.mean(), scale=sps.sem(d))
        assert stats.tost(d, 0 * d, margin)["equivalent"] == (-margin < lo and hi < margin)
    assert not stats.tost(d + 1.0, 0 * d, 0.5)["equivalent"]
    assert stats.tost([1, 1], [1, 1], 0.5)["p"] == 0.25 and stats.tost([2, 2], [1, 1], 0.5)["p"] == 1.0
    assert stats.tost(np.ones(8), np.ones(8), 0.5)["p"] == 0.5**8
    assert stats.tost([1], [1], 0.5)["p"] == 1.0
    with pytest.raises(ValueError, match="positive margin"):
        stats.tost(d, d, 0.0)


def test_compare_paired_pairs_by_seed():
    a = _rows("gd:random", [4, 0, 1, 2, 9], [7, 5, 6, 8, 100])
    b = _rows("lbfgs:random", [0, 1, 2, 3, 4], [4, 5, 5, 50, 6])
    c = stats.compare_paired(a, b, key=("k",))
    assert (c["n"], c["n_unmatched"]) == (4, 2)  # seeds 9 (a) and 3 (b) have no partner
    assert (c["mean_a"], c["mean_b"], c["diff"]) == (6.5, 5.0, 1.5)  # (5+6+8+7)/4, (4+5+5+6)/4
    assert c["ci_diff"][0] <= 1.5 <= c["ci_diff"][1]
    assert c["margin"] == stats.MARGIN and 0 <= c["p"] <= 1 and 0 <= c["p_equivalence"] <= 1
    assert stats.compare_paired(list(reversed(a)), b[2:] + b[:2], key=("k",)) == c  # order-free
    with pytest.raises(ValueError, match="no seed in common"):
        stats.compare_paired(a, _rows("x:random", [20, 21], [1, 2]))
    with pytest.raises(ValueError, match="seed 0 more than once"):
        stats.compare_paired(a + a[1:2], b)
    with pytest.raises(ValueError, match="seedless row"):
        stats.compare_paired(a, [{**b[0], "seed": None}])


def test_adjust_family_and_wording():
    rng = np.random.default_rng(1)
    base = rng.poisson(10, size=32)
    lb = _rows("lbfgs:random", range(32), base)
    family = stats.adjust_family(
        [
            stats.compare_paired(_rows("a:random", range(32), base + 3), lb, key=("a",)),  # a clear difference
            stats.compare_paired(_rows("b:random", range(32), base + (np.arange(32) % 8 == 0) - (np.arange(32) % 8 == 4)), lb, key=("b",)),  # 0: equivalent
            stats.compare_paired(_rows("c:random", range(32), base + rng.integers(-3, 4, size=32)), lb, key=("c",)),  # noisy
        ]
    )
    assert [c["family"] for c in family] == [3, 3, 3]
    assert all(c["p_holm"] >= c["p"] and c["p_equivalence_holm"] >= c["p_equivalence"] for c in family)
    assert family[0]["significant"] and not family[0]["equivalent"]
    assert family[1]["equivalent"] and not family[1]["significant"]
    assert not family[2]["significant"] and not family[2]["equivalent"]
    words = [stats.paired_verdict(c) for c in family]
    assert "differs" in words[0] and "no difference" not in words[0]
    assert "no difference beyond +-0.5" in words[1]
    assert "neither a difference nor equivalence" in words[2] and "no difference" not in words[2]


def test_summarize_pairs_runs_on_the_same_graph():
    rows = []
    for graph, shift in (("primal", 0), ("dual", 10)):
        rows.append({**_rows("dedicated:", [None], [4])[0], "graph": graph, "init": ""})
        for run, extra in (("lbfgs:random", 0), ("gd:random", 2)):
            rows += [{**r, "graph": graph} for r in _rows(run, range(8), np.arange(8) + shift + extra)]
    full = [{**r, "energy": 1.0, "twist": (0,), "converged": True, "iterations": 1, "evaluations": 2, "seconds": 0.1} for r in rows]
    s = stats.summarize(full)
    pc = s["paired_comparisons"]
    assert [(c["graph"], c["run_a"], c["run_b"]) for c in pc] == [("primal", "gd:random", "lbfgs:random"), ("dual", "gd:random", "lbfgs:random")]
    assert all(c["diff"] == 2.0 and c["ci_diff"] == [2.0, 2.0] and c["family"] == 2 and c["significant"] for c in pc)
    md = stats.summary_markdown(s)
    assert md.index("## Paired comparisons (same seeds)") > md.index("## Against the dedicated solution")
    assert "| m | dual | gd:random | lbfgs:random | 8 | +2.00 [+2.00, +2.00] | 0.0156 | 1 | differs |" in md  # Holm: 2 x 2^-7
    # a sweep with one seeded run per graph has no paired section, and summary.md is unchanged
    single = [r for r in full if r["method"] != "gd"]
    s1 = stats.summarize(single)
    assert s1["paired_comparisons"] == [] and "Paired" not in stats.summary_markdown(s1)


def test_wording_of_a_difference_inside_the_margin():
    c = {"diff": 0.2, "ci_diff": [0.1, 0.3], "level": 0.95, "margin": 0.5, "p_holm": 0.01, "p_equivalence_holm": 0.001, "significant": True, "equivalent": True}
    assert stats.paired_verdict(c) == "+0.20 [+0.10, +0.30]: differs (Holm p = 0.01), by less than the margin +-0.5"
    assert stats.paired_verdict({**c, "equivalent": False}) == "+0.20 [+0.10, +0.30]: differs (Holm p = 0.01)"


def test_one_sided_tests_against_scipy():
    """mean_test and welch_test give scipy's one-sided t tests, and the sign-test convention where
    the t statistic is undefined."""
    rng = np.random.default_rng(5)
    x, y = rng.poisson(9.0, size=40).astype(float), rng.poisson(7.0, size=31).astype(float)
    for alt in ("greater", "less"):
        assert stats.mean_test(x, 8.5, alternative=alt) == pytest.approx(sps.ttest_1samp(x, 8.5, alternative=alt).pvalue, rel=1e-12)
        assert stats.welch_test(x, y, alternative=alt) == pytest.approx(sps.ttest_ind(x, y, equal_var=False, alternative=alt).pvalue, rel=1e-12)
    assert stats.mean_test(np.full(6, 3.0), 2.0, alternative="greater") == 0.5**6
    assert stats.mean_test(np.full(6, 3.0), 3.0, alternative="greater") == 1.0  # on the boundary: nothing shown
    assert stats.mean_test(np.full(6, 3.0), 2.0, alternative="less") == 1.0
    assert stats.mean_test(np.array([4.0]), 0.0, alternative="greater") == 1.0
    assert stats.welch_test(np.full(5, 3.0), np.full(8, 1.0)) == 0.5**5
    assert stats.welch_test(np.full(5, 1.0), np.full(8, 3.0)) == 1.0
    assert stats.welch_test(np.array([9.0]), y) == 1.0
    with pytest.raises(ValueError, match="alternative"):
        stats.mean_test(x, 0.0, alternative="two-sided")
