"""`fftorch reproduce`: the observations' verdicts on constructed rows, and a small end-to-end run."""

import subprocess
import sys
from pathlib import Path

import pytest

from fftorch.experiments import reproduce as R
from fftorch.experiments import sweep as S

from _meshes import annulus, disk
from test_stats import _row

ROOT = Path(__file__).resolve().parents[1]


def _study_rows(primal_random, dual_random, front, zero, fine_dual_random):
    """Rows of a constructed study: dedicated counts 4 (primal) / 6 (dual) everywhere."""
    rows = []
    for mesh, dual in (("duck_coarse", dual_random), ("duck_fine", fine_dual_random), ("ring_coarse", dual_random)):
        for graph, counts in (("primal", primal_random), ("dual", dual)):
            ded = 4 if graph == "primal" else 6
            rows.append(_row(mesh, graph, "dedicated", "", None, ded))
            rows += [_row(mesh, graph, "lbfgs", "random", s, c) for s, c in enumerate(counts)]
            rows.append(_row(mesh, graph, "lbfgs", "front", None, front[graph]))
            rows.append(_row(mesh, graph, "lbfgs", "zero", None, zero[graph]))
    return rows


def _verdicts(rows):
    return [o["held"] for o in R.observations(rows)]


def test_observations_hold_on_the_studys_picture():
    rows = _study_rows([4, 5, 5, 6], [20, 22, 25, 21], {"primal": 4, "dual": 6}, {"primal": 8, "dual": 12}, [60, 70, 65, 66])
    obs = R.observations(rows)
    assert [o["held"] for o in obs] == ["yes"] * 5
    assert [len(o["cases"]) for o in obs] == [3, 3, 1, 6, 2]
    assert obs[2]["cases"][0]["case"] == "duck_fine vs duck_coarse dual"


def test_observations_fail_when_the_numbers_say_so():
    rows = _study_rows([9, 12, 11, 10], [6, 7, 6, 5], {"primal": 9, "dual": 6}, {"primal": 4, "dual": 6}, [6, 6, 7, 5])
    assert _verdicts(rows) == ["no", "no", "no", "partly", "no"]  # front: dual equal, primal 9 vs 4


def test_observations_without_the_runs_are_not_measured():
    rows = [_row("duck", "primal", "dedicated", "", None, 4)]
    assert _verdicts(rows) == [None] * 5


def test_reproduce_small(tmp_path):
    paths = []
    for name, m in (("ring_small", annulus(6)), ("disk_small", disk(5))):
        p = tmp_path / f"{name}.obj"
        p.write_text("\n".join([f"v {x!r} {y!r} 0" for x, y in m.vertices[:, :2].tolist()] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in m.faces.tolist()]) + "\n")
        paths.append(str(p))
    logs = []
    report = R.reproduce(tmp_path / "out", seeds=4, meshes=paths, log=logs.append)
    text = report.read_text()
    assert "## The study's observations" in text and "| observation | criterion | held | measured |" in text
    for name in ("ring_small", "disk_small"):
        for kind in ("fields", "hist"):
            f = tmp_path / "out" / "figures" / f"{kind}_{name}.png"
            assert f.stat().st_size > 10_000
            assert f"(figures/{kind}_{name}.png)" in text
    assert (tmp_path / "out" / "summary.json").exists() and (tmp_path / "out" / "summary.md").exists()
    assert len(S.read_rows(tmp_path / "out")) == 2 * 2 * (1 + 4 + 1 + 1)
    assert any("wrote" in line for line in logs)
    import json

    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    for o in summary["observations"]:  # every verdict and number of the report comes from the rows
        assert f"**{o['held'] or 'n/a'}**" in text
        for c in o["cases"]:
            assert f"{c['case']}: {c['numbers']}" in text
    assert summary["observations"] == R.observations(S.read_rows(tmp_path / "out"))
    # cases: one per mesh (primal, dual), none without a fine/coarse duck, mesh x graph, ring graphs
    assert [len(o["cases"]) for o in summary["observations"]] == [2, 2, 0, 4, 2]


def test_cli_reproduce_rejects_bad_out(tmp_path):
    (tmp_path / "file").write_text("x")
    p = subprocess.run([sys.executable, "-m", "fftorch", "reproduce", "--out", str(tmp_path / "file")], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.startswith("error: --out") and p.stderr.count("\n") == 1


@pytest.mark.slow
def test_cli_reproduce_defaults(tmp_path):
    """The README's first command, as is (about a minute on 2 cores)."""
    p = subprocess.run([sys.executable, "-m", "fftorch", "reproduce", "--out", str(tmp_path / "r")], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    text = (tmp_path / "r" / "report.md").read_text()
    assert text.count("**yes**") + text.count("**partly**") + text.count("**no**") == 5
    assert len(S.read_rows(tmp_path / "r")) == 4 * 2 * (1 + 64 + 1 + 1)
