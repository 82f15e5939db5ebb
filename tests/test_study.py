"""`fftorch study`: each ablation runs end to end on small inputs, its report states findings from
its own numbers, and the optimisers are reachable as sweep runs."""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

import fftorch
from fftorch.experiments import study as ST
from fftorch.experiments import sweep as S

from _meshes import annulus


@pytest.fixture
def small(tmp_path):
    m = annulus(6)
    p = tmp_path / "ann.obj"
    p.write_text("\n".join([f"v {x!r} {y!r} 0" for x, y in m.vertices[:, :2].tolist()] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in m.faces.tolist()]) + "\n")
    return str(p)


def _check_report(out: Path, plot: str, n_findings: int):
    text = (out / "report.md").read_text()
    assert f"![{plot}](figures/{plot}.png)" in text
    assert (out / "figures" / f"{plot}.png").stat().st_size > 10_000
    findings = text.split("## Findings", 1)[1]
    assert findings.count("\n- **") == n_findings
    json.loads((out / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    return text


def test_history_study(small, tmp_path):
    ST.run_study("history", tmp_path / "h", seeds=3, meshes=(small,), log=lambda *a: None)
    text = _check_report(tmp_path / "h", "history", 2)  # one paragraph per graph
    rows = S.read_rows(tmp_path / "h" / "sweep")
    line = next(l for l in text.splitlines() if l.startswith("Solving time per run"))
    seconds = ST.solving_seconds(json.loads((tmp_path / "h" / "summary.json").read_text()))
    evals = {}
    for run, t in seconds.items():  # each run's rows, summed
        mine = [r for r in rows if r["method"] + (f":{r['init']}" if r["init"] else "") == run]
        want = sum(r["seconds"] for r in mine)
        evals[run] = sum(r["evaluations"] for r in mine)
        assert t == pytest.approx(want, rel=1e-9, abs=1e-9) and f"{run} {t:.2f} s" in line
        if evals[run]:
            assert f"{run} {t:.2f} s ({evals[run]} evaluations, {1e6 * t / evals[run]:.1f} us each" in line
    base = "lbfgs[m=10]:random"  # history's L-BFGS default, the runs' yardstick
    ratio = (seconds["gd:random"] / evals["gd:random"]) / (seconds[base] / evals[base])
    assert f"{evals['gd:random'] / evals[base]:.1f}x the evaluations and {ratio:.1f}x the cost of {base}'s" in line
    assert {r["method"] for r in rows} == {"dedicated", "gd"} | {f"lbfgs[m={m}]" for m in ST.HISTORY_SIZES}
    # the table's numbers are the rows' means
    g = [r["n_singularities"] for r in rows if r["graph"] == "dual" and r["method"] == "lbfgs[m=5]"]
    assert f"{np.mean(g):.2f} [" in text
    _check_paired_wording(text, 4)  # m=100 vs m=1 and GD vs m=10, per graph


def _check_paired_wording(text: str, family: int):
    """Paired, Holm-corrected comparisons; "no difference" only with an equivalence test."""
    assert "paired by seed" in text and f"The {family} tests of this report are one family, Holm-corrected" in text
    for phrase in ("not change significantly", "no significant difference", "the distributions agree", "the graph and the start decide"):
        assert phrase not in text
    findings = text.split("## Findings", 1)[1]
    # with 2 or 3 seeds of integer counts neither equivalence within the margin nor a difference can be shown
    assert "no difference beyond" not in findings and "(equivalence shown)" not in findings
    assert "differs (Holm" not in findings  # n pairs never give p below 2^(1-n)
    assert "neither a difference nor equivalence" in findings


def test_optimizers_study(small, tmp_path):
    ST.run_study("optimizers", tmp_path / "o", seeds=2, meshes=(small,), log=lambda *a: None)
    text = _check_report(tmp_path / "o", "optimizers", 7)  # three findings per graph, one overall
    _check_paired_wording(text, 10)  # five optimisers against L-BFGS, per graph
    assert "Of 10 paired comparisons with L-BFGS" in text
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert len(summary["paired_comparisons"]) == 2 * 15  # every two seeded runs, per graph
    fam = summary["report_comparisons"]  # the report's own family: each optimiser against L-BFGS
    assert len(fam) == 10 and {c["run_b"] for c in fam} == {"lbfgs:random"} and {c["family"] for c in fam} == {10}
    rows = S.read_rows(tmp_path / "o" / "sweep")
    assert {r["method"] for r in rows} == {r.split(":")[0] for r in ST.OPTIMIZER_RUNS}


def test_resolution_study(tmp_path):
    ST.run_study("resolution", tmp_path / "r", seeds=2, shapes=("disk",), factors=(0.6, 1.2), log=lambda *a: None)
    text = _check_report(tmp_path / "r", "resolution", 2)  # one per shape, one overall
    assert sorted(p.name for p in (tmp_path / "r" / "meshes").glob("*.obj")) == ["disk_L1.obj", "disk_L2.obj"]
    assert "| disk | L2 | dual |" in text
    # the growth tests: one Welch test per shape and graph (finest vs coarsest), Holm over them
    from scipy import stats as sps

    rows = S.read_rows(tmp_path / "r" / "sweep")

    def excess(mesh, kind):
        ded = next(r["n_singularities"] for r in rows if (r["mesh"], r["graph"], r["method"]) == (mesh, kind, "dedicated"))
        return [r["n_singularities"] - ded for r in rows if (r["mesh"], r["graph"], r["method"]) == (mesh, kind, "lbfgs")]

    for kind in ("primal", "dual"):
        hi, lo = excess("disk_L2", kind), excess("disk_L1", kind)
        line = next(l for l in text.splitlines() if l.startswith(f"| disk | {kind} | "))
        p, p_holm = (float(v) for v in line.strip("| ").split(" | ")[2:4])
        if np.std(hi) + np.std(lo) > 0:
            with warnings.catch_warnings():  # one constant sample: scipy's "precision loss" warning
                warnings.simplefilter("ignore", RuntimeWarning)
                want = sps.ttest_ind(hi, lo, equal_var=False, alternative="greater").pvalue
            assert p == pytest.approx(want, rel=0.05, abs=0.005)
        assert p <= p_holm <= min(1.0, 2 * p + 1e-9)


def test_unknown_study(tmp_path):
    with pytest.raises(S.SweepError, match='unknown study "nope"'):
        ST.run_study("nope", tmp_path)


@pytest.mark.parametrize(
    "text, options, params",
    [
        ("gd:random", {"history_size": 10}, {}),
        ("adam[lr=0.02,iters=30]:random", {}, {"lr": 0.02, "iters": 30}),
        ("smooth[mode=jacobi]:random", {}, {"mode": "jacobi"}),
        ("newton[max_iter=7]:random", {"max_iter": 2000}, {"max_iter": 7}),
        ("scipy-lbfgsb[m=4,max_iter=9]:random", {"history_size": 4, "max_iter": 9}, {}),
    ],
)
def test_optimizer_runs_parse(text, options, params):
    run = S.parse_run(text)
    opts = run.options(fftorch.LBFGSOptions())
    assert {k: getattr(opts, k) for k in options} == options
    assert run.optimizer_params() == params


@pytest.mark.parametrize("text, fragment", [("smooth[mode=sor]:random", "expects one of"), ("adam[lr=-1]:random", "positive number"), ("adam[m=3]:random", "unknown parameter")])
def test_optimizer_runs_reject(text, fragment):
    with pytest.raises(S.SweepError, match=fragment):
        S.parse_run(text)


def test_optimizer_rows_equal_a_direct_call(small):
    from fftorch.solvers import native
    from fftorch.solvers.objective import field_objective
    from fftorch.solvers.registry import SOLVERS

    cfg = S.SweepConfig(meshes=[small], graphs=("dual",), runs=["newton[max_iter=20]:random", "smooth:random"], seeds=3)
    rows = list(S.sweep(cfg, batch=2))
    g = fftorch.build_graph(fftorch.load_mesh(small), "dual")
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    for name, params in (("newton", {"max_iter": 20}), ("smooth", {})):
        mine = [r for r in rows if r["method"].startswith(name)]
        (used,) = {r["backend"] for r in mine}
        assert used == native.auto_backend(g, g.dtype)  # both run natively where the library is built (auto)
        ref = (SOLVERS[name].native if used == "native" else SOLVERS[name].fn)(g, x0, fftorch.LBFGSOptions(), **params)
        assert [r["iterations"] for r in mine] == ref.nit.tolist()
        full = field_objective(g)[1](ref.x)
        assert [r["n_singularities"] for r in mine] == fftorch.singularities(full, g).count.tolist()
