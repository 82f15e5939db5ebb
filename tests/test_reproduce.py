"""`fftorch reproduce`: the observations' verdicts on constructed rows, and a small end-to-end run."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fftorch.experiments import observations as O
from fftorch.experiments import reproduce as R
from fftorch.experiments import sweep as S

from _meshes import annulus, disk
from test_stats import _row

ROOT = Path(__file__).resolve().parents[1]


def _fixed(mesh, graph, run, count, energy=100.0, turning=(), positive=None):
    method, _, init = run.partition(":")
    r = _row(mesh, graph, method, init, None, count, energy=energy)
    if positive is not None:
        r["n_positive"], r["n_negative"] = positive, count - positive
    r["hole_turning"] = tuple(turning)
    return r


def _random(mesh, graph, counts, turning=()):
    rows = [_row(mesh, graph, "lbfgs", "random", s, c) for s, c in enumerate(counts)]
    for r in rows:
        r["hole_turning"] = tuple(turning)
    return rows


def _study_rows(primal_random, dual_random, fine_dual_random, front=None, zero_final=(0,)):
    """A constructed study on three meshes with one hole: raw dedicated 6/8, polished 4/6
    (primal/dual), turning +4; fronts as ``front`` ({graph: count}, default the polished count);
    the zero start turns 0 and ends at ``zero_final``."""
    rows = []
    for mesh, dual in (("duck_coarse", dual_random), ("duck_fine", fine_dual_random), ("ring_coarse", dual_random)):
        for graph, counts in (("primal", primal_random), ("dual", dual)):
            raw, polished = (6, 4) if graph == "primal" else (8, 6)
            rows.append(_fixed(mesh, graph, "dedicated", raw, energy=120.0, turning=(4,)))
            rows.append(_fixed(mesh, graph, "lbfgs:dedicated", polished, energy=100.0, turning=(4,)))
            rows += _random(mesh, graph, counts, turning=(4,))
            f = (front or {}).get(graph, polished)
            for variant in ("front", "front-seq"):
                rows.append(_fixed(mesh, graph, f"start:{variant}", f + 2, energy=300.0, turning=(4,)))
                rows.append(_fixed(mesh, graph, f"lbfgs:{variant}", f, energy=100.0, turning=(4,)))
            rows.append(_fixed(mesh, graph, "start:zero", 0, energy=500.0, turning=(0,)))
            rows.append(_fixed(mesh, graph, "lbfgs:zero", 8, energy=200.0, turning=zero_final))
    return rows


def _held(entries):
    return {(e["observation"], e["variant"], e["mesh"], e["graph"]): e["held"] for e in entries}


def _tally(entries):
    return {(v["observation"], v["variant"]): (v["held"], v["cases"], v["not_applicable"]) for v in O.verdict_summary(entries)}


PRIMAL_CLOSE = [4, 5, 4, 4, 5, 4, 3, 4] * 4
DUAL_FAR = [20, 22, 25, 21, 24, 19, 23, 22] * 4
FINE_FAR = [60, 70, 65, 66, 61, 69, 64, 67] * 4


def test_observations_hold_on_the_studys_picture():
    entries = O.observations(_study_rows(PRIMAL_CLOSE, DUAL_FAR, FINE_FAR))
    assert _tally(entries) == {
        (1, "front"): (6, 6, 0),
        (1, "front-seq"): (6, 6, 0),
        (2, "random"): (3, 3, 0),
        (3, "far"): (3, 3, 0),
        (3, "resolution"): (1, 1, 0),
        (4, "zero"): (6, 6, 0),
        (4, "front"): (0, 0, 6),  # the fronts start with the dedicated turning: nothing to undo
        (4, "front-seq"): (0, 0, 6),
    }
    for e in entries:
        assert set(e) == {"observation", "variant", "mesh", "graph", "held", "numbers", "text"}
        assert e["observation"] in (1, 2, 3, 4)
    json.dumps(entries, allow_nan=False)  # observations.json is strict JSON
    first = next(e for e in entries if e["observation"] == 1)
    assert first["numbers"]["matches"] == ["polished"] and first["numbers"]["start"]["count"] == 6
    resolution = next(e for e in entries if e["variant"] == "resolution")
    assert (resolution["mesh"], resolution["numbers"]["coarse"]) == ("duck_fine", "duck_coarse")


def test_observations_fail_when_the_numbers_say_so():
    rows = _study_rows([12, 13, 11, 12] * 8, [7, 8, 6, 6] * 8, [6, 7, 6, 7] * 8, front={"primal": 9}, zero_final=(4,))
    t = _tally(O.observations(rows))
    assert t[1, "front"] == (3, 6, 0)  # primal 9 matches neither 6 nor 4
    assert t[2, "random"] == (0, 3, 0) and t[3, "far"] == (0, 3, 0) and t[3, "resolution"] == (0, 1, 0)
    assert t[4, "zero"] == (0, 6, 0)  # the zero start ends at +4: L-BFGS changed the rotation


def test_observation_1_against_either_yardstick_and_the_energies():
    rows = _study_rows(PRIMAL_CLOSE, DUAL_FAR, FINE_FAR, front={"primal": 6})  # the raw count, not the polished one
    rows = [r for r in rows if r["mesh"] == "duck_coarse"]
    for r in rows:
        if (r["method"], r["init"], r["graph"]) == ("lbfgs", "front", "primal"):
            r["energy"] = 90.0  # below the polished dedicated field's 100
    entries = [e for e in O.observations(rows) if e["observation"] == 1 and e["graph"] == "primal"]
    front, seq = entries
    assert front["held"] and front["numbers"]["matches"] == ["dedicated"]
    assert front["numbers"]["lower_energy_than_polished"] and "LOWER energy" in front["text"]
    assert seq["held"] and not seq["numbers"]["lower_energy_than_polished"]
    # signs count: the same number of singularities with other signs is another topology
    for r in rows:
        if (r["method"], r["init"], r["graph"]) == ("lbfgs", "front", "primal"):
            r["n_positive"] += 1
            r["n_negative"] -= 1
    front = next(e for e in O.observations(rows) if (e["observation"], e["variant"], e["graph"]) == (1, "front", "primal"))
    assert front["held"] is False and front["numbers"]["matches"] == []


def test_statistics_are_one_holm_family_of_scipy_tests():
    """The raw p-values are scipy's one-sided t tests (TOST: the larger of two), Holm-adjusted over
    every test of observations 2 and 3 together."""
    from scipy import stats as sps

    entries = O.observations(_study_rows(PRIMAL_CLOSE, DUAL_FAR, FINE_FAR))
    raw = []
    for e in entries:
        n = e["numbers"]
        if e["variant"] == "random":
            x = np.array(PRIMAL_CLOSE, float) - 4
            want = max(sps.ttest_1samp(x, -2, alternative="greater").pvalue, sps.ttest_1samp(x, 2, alternative="less").pvalue)
            assert n["p_close"] == pytest.approx(want, rel=1e-9)
            raw.append(n["p_close"])
        elif e["variant"] == "far":
            x = np.array(FINE_FAR if e["mesh"] == "duck_fine" else DUAL_FAR, float) - 6
            assert n["p_far"] == pytest.approx(sps.ttest_1samp(x, 2, alternative="greater").pvalue, rel=1e-9)
            xp = np.array(PRIMAL_CLOSE, float) - 4
            assert n["p_worse_than_primal"] == pytest.approx(sps.ttest_ind(x, xp, equal_var=False, alternative="greater").pvalue, rel=1e-9)
            raw += [n["p_far"], n["p_worse_than_primal"]]
        elif e["variant"] == "resolution":
            raw.append(n["p_grows"])
    got = [e["numbers"][k] for e in entries for k in ("p_close_holm", "p_far_holm", "p_worse_than_primal_holm", "p_grows_holm") if k in e["numbers"]]
    m = len(raw)  # a naive Holm: sort, scale by m - rank, running maximum, capped at 1
    order = sorted(range(m), key=lambda i: raw[i])
    adjusted, run = [0.0] * m, 0.0
    for rank, i in enumerate(order):
        run = max(run, min(1.0, (m - rank) * raw[i]))
        adjusted[i] = run
    assert m == 3 + 3 * 2 + 1 and got == pytest.approx(adjusted, rel=1e-12)


def test_observation_4_applies_where_there_is_a_rotation_to_undo():
    rows = _study_rows(PRIMAL_CLOSE, DUAL_FAR, FINE_FAR)
    rows += [dict(r, mesh="disk", hole_turning=()) for r in rows if r["mesh"] == "duck_coarse"]  # no hole
    held = _held(O.observations(rows))
    assert held[4, "zero", "duck_coarse", "primal"] is True
    assert held[4, "zero", "disk", "primal"] is None and held[4, "front", "duck_coarse", "dual"] is None
    for r in rows:  # the front starts with a wrong turning and L-BFGS mends it: the claim fails there
        if r["mesh"] == "duck_coarse" and (r["method"], r["init"]) == ("start", "front"):
            r["hole_turning"] = (2,)
    held = _held(O.observations(rows))
    assert held[4, "front", "duck_coarse", "primal"] is False and held[4, "front", "ring_coarse", "primal"] is None


def test_yardstick_is_the_raw_dedicated_field_without_the_polished_run():
    rows = [r for r in _study_rows(PRIMAL_CLOSE, DUAL_FAR, FINE_FAR) if (r["method"], r["init"]) != ("lbfgs", "dedicated")]
    entries = O.observations(rows)
    two = next(e for e in entries if e["observation"] == 2)
    assert two["numbers"]["yardstick"] == 6 and two["numbers"]["yardstick_run"] == "dedicated"
    assert "vs dedicated 6" in two["text"]
    assert {e["numbers"]["matches"] == [] for e in entries if e["observation"] == 1} == {True}  # fronts at 4/6 match raw 6/8 nowhere
    four = next(e for e in entries if e["observation"] == 4)
    assert "; dedicated +4;" in four["text"] and "polished" not in four["text"]


def test_observations_without_the_runs_are_not_measured():
    rows = [_row("duck", "primal", "dedicated", "", None, 4)]
    assert O.observations(rows) == []
    assert {(v["held"], v["cases"]) for v in O.verdict_summary([])} == {(0, 0)}


def test_reproduce_small(tmp_path):
    paths = []
    for name, m in (("ring_small", annulus(6)), ("disk_small", disk(5))):
        p = tmp_path / f"{name}.obj"
        p.write_text("\n".join([f"v {x!r} {y!r} 0" for x, y in m.vertices[:, :2].tolist()] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in m.faces.tolist()]) + "\n")
        paths.append(str(p))
    logs = []
    out = tmp_path / "out"
    report = R.reproduce(out, seeds=4, meshes=paths, log=logs.append)
    text = report.read_text()
    assert "## The study's observations" in text and "| # | observation | criterion | holds on |" in text
    for name in ("ring_small", "disk_small"):
        for kind in ("fields", "hist"):
            f = out / "figures" / f"{kind}_{name}.png"
            assert f.stat().st_size > 10_000
            assert f"(figures/{kind}_{name}.png)" in text
    assert (out / "summary.json").exists() and (out / "summary.md").exists()
    rows = S.read_rows(out)
    seedless = len(R.RUNS) - 1  # every run but lbfgs:random gives one row
    assert len(rows) == 2 * 2 * (seedless + 4)
    assert any("wrote" in line for line in logs)
    entries = json.loads((out / "observations.json").read_text())
    assert entries == json.loads(json.dumps(O.observations(rows)))  # the file is the rows' verdicts
    for e in entries:  # every case of the report comes from the rows
        mark = "n/a" if e["held"] is None else ("✔" if e["held"] else "✘")
        assert f"| {e['mesh']} | {e['graph']} | {mark} | {e['text']} |" in text
    for v in O.verdict_summary(entries):
        assert f"| {v['observation']} ({v['variant']}) | {v['claim']} |" in text
    # the ring has a hole, the disk none: observation 4 applies only on the ring
    four = [e for e in entries if e["observation"] == 4]
    assert {e["mesh"] for e in four if e["held"] is not None} <= {"ring_small"}
    assert all(e["held"] is None for e in four if e["mesh"] == "disk_small")
    # the cases per observation: meshes x graphs for 1 and 4, one graph for 2 and 3, no fine/coarse pair
    counts = {}
    for e in entries:
        counts[e["observation"], e["variant"]] = counts.get((e["observation"], e["variant"]), 0) + 1
    assert counts == {(1, "front"): 4, (1, "front-seq"): 4, (2, "random"): 2, (3, "far"): 2, (4, "zero"): 4, (4, "front"): 4, (4, "front-seq"): 4}


def test_cli_reproduce_rejects_bad_out(tmp_path):
    (tmp_path / "file").write_text("x")
    p = subprocess.run([sys.executable, "-m", "fftorch", "reproduce", "--out", str(tmp_path / "file")], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.startswith("error: --out") and p.stderr.count("\n") == 1


def test_cli_reproduce_meshes_are_checked_before_anything_is_written(tmp_path):
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\n")
    for given, says in ((str(bad), "no triangles found"), (str(tmp_path / "none.obj"), "no such file")):
        p = subprocess.run([sys.executable, "-m", "fftorch", "reproduce", "--meshes", "ring_coarse", given, "--out", str(tmp_path / "r")], cwd=ROOT, capture_output=True, text=True)
        assert p.returncode == 2 and p.stderr == f"error: {given}: {p.stderr.split(': ', 2)[2]}" and says in p.stderr
        assert p.stderr.count("\n") == 1 and not (tmp_path / "r").exists()


@pytest.mark.slow
def test_cli_reproduce_defaults(tmp_path):
    """The README's first command, as is (about a minute and a half on 2 cores)."""
    p = subprocess.run([sys.executable, "-m", "fftorch", "reproduce", "--out", str(tmp_path / "r")], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    entries = json.loads((tmp_path / "r" / "observations.json").read_text())
    assert {e["mesh"] for e in entries} == set(R.MESHES)
    assert len(S.read_rows(tmp_path / "r")) == len(R.MESHES) * 2 * (len(R.RUNS) - 1 + 64)
