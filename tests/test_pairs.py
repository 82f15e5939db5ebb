"""``fftorch study pairs``: planted +1/4, -1/4 pairs (fftorch.experiments.pairs)."""

import csv
import json

import numpy as np
import pytest
import torch

import fftorch
from fftorch.experiments.pairs import COLUMNS, disk_mesh, fit_d50, mean_edge_length, near, place_pairs, plant_pair, run_pairs, wilson


@pytest.fixture(scope="module")
def disk():
    return disk_mesh(0.08)


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_planted_start_has_the_pair(disk, kind):
    g = fftorch.build_graph(disk, kind)
    h = mean_edge_length(disk)
    ded = fftorch.solve(g, "dedicated").theta[0]
    s_ded = fftorch.singularities(ded, g)
    assert int(s_ded.n_negative) == 0 and int(s_ded.count) == 4  # the disk's four boundary-forced +1/4
    p_plus = np.array([[0.45, 0.35], [-0.5, -0.3]])
    p_minus = p_plus + np.array([[4 * h, 0.0], [0.0, 5 * h]])
    theta0 = plant_pair(g, ded, p_plus, p_minus)
    assert theta0.shape == (2, g.n_nodes) and theta0.dtype == g.dtype
    assert torch.equal(theta0[:, g.boundary], g.boundary_angle[g.boundary].expand(2, -1))
    s0 = fftorch.singularities(theta0, g)
    assert s0.count.tolist() == [6, 6] and s0.n_negative.tolist() == [1, 1] and s0.n_positive.tolist() == [5, 5]
    assert near(s0, p_plus, 1.5 * h, +1).all() and near(s0, p_minus, 1.5 * h, -1).all()
    assert not near(s0, p_plus, 1.5 * h, -1).any()  # the signs are where they were planted
    assert not near(s_ded, p_plus[:1], 1.5 * h).any()


def test_wilson_known_values():
    lo, hi = wilson(5, 10)  # textbook value: 0.2366, 0.7634
    assert lo == pytest.approx(0.23659, abs=1e-4) and hi == pytest.approx(0.76341, abs=1e-4)
    lo, hi = wilson(0, 20)
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(0.16113, abs=1e-4)
    lo, hi = wilson(np.array([3, 0]), np.array([4, 0]))
    assert lo[0] == pytest.approx(0.30064, abs=1e-4) and hi[0] == pytest.approx(0.95440, abs=1e-4)
    assert np.isnan(lo[1]) and np.isnan(hi[1])


def test_fit_d50_recovers_a_logistic_crossing():
    d = np.array([1, 2, 4, 8, 16.0])
    p = 1 / (1 + (d / 5.0) ** 3)  # crosses 0.5 at d = 5, decreasing
    n = np.full(5, 10**6)
    assert fit_d50(d, p * n, n, (0.5, 32))[0] == pytest.approx(5.0, rel=1e-3)
    assert np.isnan(fit_d50(d, n, n, (0.5, 32))[0])  # always cancelled: no crossing in range
    assert np.isnan(fit_d50(d, (1 - p) * n, n, (0.5, 32))[0])  # increasing: not a crossing of a falling curve


def test_placements_are_deterministic_and_respect_the_margins():
    avoid = np.array([[0.3, 0.0], [-0.3, 0.0]])
    kw = dict(centre=np.zeros(2), radius=1.0, inner=0.8, avoid=avoid, margin=0.2, seed=4)
    a = place_pairs(0.5, range(6), **kw)
    b = place_pairs(0.5, [3, 4, 5], **kw)
    assert np.array_equal(a[0][3:], b[0]) and np.array_equal(a[1][3:], b[1])
    assert np.allclose(np.linalg.norm(a[0] - a[1], axis=1), 0.5)
    for p in a:
        assert (np.linalg.norm(p, axis=1) <= 0.8 + 1e-12).all()
        assert (np.linalg.norm(p[:, None] - avoid[None], axis=2) >= 0.2).all()


def test_tiny_run_writes_the_files(tmp_path):
    logs = []
    md = run_pairs(tmp_path, distances=(1, 3), placements=2, edge_length=0.06, bootstrap=50, log=logs.append)
    rows = list(csv.DictReader(open(tmp_path / "pairs.csv")))
    assert tuple(rows[0]) == COLUMNS
    assert len(rows) == 2 * 2 * 2  # graphs x distances x placements
    assert {r["graph"] for r in rows} == {"primal", "dual"} and {r["d"] for r in rows} == {"1", "3"}
    for r in rows:
        assert r["outcome"] in ("cancelled", "kept", "other")
        if r["valid"] == "True":
            assert int(r["start_count"]) == 6
        assert r["cancelled"] == "False" or (r["valid"] == "True" and r["outcome"] == "cancelled")
    s = json.load(open(tmp_path / "pairs.json"))
    assert set(s["curves"]) == {"primal", "dual"} and [c["d"] for c in s["curves"]["dual"]] == [1, 3]
    for kind, curve in s["curves"].items():
        for c in curve:
            valid = sum(r["graph"] == kind and float(r["d"]) == c["d"] and r["valid"] == "True" for r in rows)
            assert c["n"] == valid and c["invalid"] == 2 - valid
            if c["n"]:
                assert c["lo"] <= c["p"] <= c["hi"]
    assert set(s["d50"]) == {"primal", "dual"} and "ratio" in s and isinstance(s["verdict"], str) and s["verdict"]
    assert md.read_text().startswith("# fftorch study pairs") and "| d |" in md.read_text()


def test_cli_study_pairs_refusals(tmp_path, capsys):
    from fftorch.cli import main

    assert main(["study", "pairs", "--distances", "1,-2", "--out", str(tmp_path / "a")]) == 2
    assert main(["study", "pairs", "--seeds", "4", "--out", str(tmp_path / "b")]) == 2
    assert main(["study", "history", "--placements", "4", "--out", str(tmp_path / "c")]) == 2
    assert main(["study", "pairs", "--dtype", "float32", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("error: ") for line in err)
    assert not any((tmp_path / x).exists() for x in "abcd")


def test_verdict_reads_a_one_sided_crossing():
    from fftorch.experiments.pairs import _ratio_bound, _side, _verdict

    flat = [dict(d=d, p=p) for d, p in ((1, 1.0), (4, 0.9), (16, 0.8))]
    falling = [dict(d=d, p=p) for d, p in ((1, 1.0), (4, 0.1), (16, 0.0))]
    assert _side(flat) == "above" and _side(falling) is None and _side([dict(d=1, p=0.2)]) == "below"
    side = {"primal": "above", "dual": None}
    bound = _ratio_bound(side, {"primal": [None, None], "dual": [2.0, 3.2]}, (1, 4, 16))
    assert bound == dict(op="<", value=pytest.approx(0.2))
    text = _verdict(float("nan"), [None, None], {"primal": float("nan"), "dual": 2.5}, 0.1, side, bound, (1, 4, 16))
    assert "something else" in text and "< 0.20" in text
    text = _verdict(2.1, [1.6, 2.7], {"primal": 3.0, "dual": 6.3}, 1.0, {"primal": None, "dual": None}, None, (1, 4, 16))
    assert "stretched by about 2" in text


def test_cli_study_pairs_runs(tmp_path):
    from fftorch.cli import main

    out = tmp_path / "p"
    assert main(["study", "pairs", "--distances", "2", "--placements", "1", "--out", str(out), "--quiet"]) == 0
    rows = list(csv.DictReader(open(out / "pairs.csv")))
    assert [(r["graph"], r["d"]) for r in rows] == [("primal", "2"), ("dual", "2")]
    assert json.load(open(out / "pairs.json"))["placements"] == 1


def test_cli_constants_match_the_library():
    from fftorch import cli
    from fftorch.experiments import pairs

    assert tuple(float(t) for t in cli.PAIRS_DISTANCES.split(",")) == tuple(float(d) for d in pairs.DISTANCES)
    assert cli.PAIRS_PLACEMENTS == pairs.PLACEMENTS
