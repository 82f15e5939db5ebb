"""The restructured package gives the very rows and numbers of the code before it (commit 033b1d9,
with the rule changes of ``tests/data/reference/boundary_rule.patch``).

``tests/data/reference/`` holds the output of the old code for the commands below (see its
README): a sweep over three shipped models, both graphs and every method, once per L-BFGS
backend, and the statistics and observations of ``fftorch reproduce --seeds 8``. The same
commands are run here and compared value for value: a refactor that changes an energy's last bit,
an iteration count, a status or a verdict fails.

The torch path's L-BFGS rows (``lbfgs`` with the torch backend, and ``gd``) are compared within
rounding: their objective became the per-node form in issue 13, the same function to rounding.

The reference is exact for the software and CPU it was made on (torch's kernels and the native
``-march=native`` build depend on the instruction set); elsewhere the comparison is skipped and
says why, since a difference there is not by itself a refactoring bug.
"""

from __future__ import annotations

import csv
import json
import platform
from pathlib import Path

import pytest
import torch

from fftorch.cli import main

REFERENCE = Path(__file__).resolve().parent / "data" / "reference"
RUNS = (
    "dedicated,lbfgs:random,lbfgs:front,lbfgs:zero,lbfgs[m=5,max_iter=60]:random,gd[max_iter=60]:random,"
    "torch-lbfgs[stack=2]:random,adam[iters=200]:random,smooth[iters=300]:random,newton[max_iter=20]:random,"
    "scipy-lbfgsb:random"
)
SWEEP = ["sweep", "duck_coarse", "ring_coarse", "rocker_coarse", "--graphs", "primal,dual", "--runs", RUNS, "--seeds", "3", "--batch", "2", "--quiet"]
#: Where the reference was made (tests/data/reference/README.md).
MADE_ON = {"torch": "2.13.0+cpu", "cpu_capability": "AVX2", "machine": "x86_64"}


def _here() -> dict:
    return {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(), "machine": platform.machine()}


exact_environment = pytest.mark.skipif(_here() != MADE_ON, reason=f"reference made on {MADE_ON}, this is {_here()}")


def _native_or_skip() -> None:
    from fftorch.solvers import native

    try:
        native.ensure_built()
    except RuntimeError as exc:
        pytest.skip(f"native backend unavailable: {exc}")


def _normalise(row: dict) -> dict:
    """A row in the reference's columns and encoding (seedless rows: empty seed and init)."""
    out = {k: row[k] for k in _columns()}
    if out["init"] == "none":
        out["init"] = ""
    if out["seed"] == "-1":
        out["seed"] = ""
    if out["twist"] == "none":
        out["twist"] = ""
    return out


def _columns() -> list[str]:
    with open(REFERENCE / "sweep_native.csv", newline="") as fh:
        return next(csv.reader(fh))


def _read(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


#: Columns that may move on the torch path's L-BFGS rows (``lbfgs`` and ``gd``, backend torch),
#: whose objective is the per-node form since issue 13 (``fftorch.solvers.lbfgs.LBFGS_FORM``) and
#: whose direction is the compact representation of the same matrix, and on the ``adam`` rows
#: (the per-node gradient): the same runs up to rounding,
#: so they end in the same topology and status with iteration counts a few apart and energies
#: close. Measured against the reference: 1.4e-11 relative at most on converged runs, 1.5e-9 on
#: runs cut by ``max_iter`` while still descending (their point moves with the rounding); 1e-12 on
#: the ``adam`` rows.
ROUNDING_COLUMNS = ("energy", "iterations", "evaluations")
#: The methods with a backend choice (a native implementation): their rows record the backend.
CHOICE = ("lbfgs", "gd", "adam", "smooth", "newton")
ENERGY_RTOL = {"true": 1e-9, "false": 1e-8}  # by the row's ``converged``


#: Newton's native rows against the torch path's: its CG branches amplify rounding fast
#: (tests/test_native.py), so rows cut at ``max_iter=20`` while still descending part
#: in their energies; measured against the reference: 1.6e-4 relative at most, with the same
#: iterations, evaluations, statuses and topology.
NEWTON_NATIVE_RTOL = 1e-3


def _compare_rows(got: list[dict], want: list[dict], rounding=lambda row: False, rtol=lambda row: ENERGY_RTOL[row["converged"]]) -> None:
    """Rows equal value for value; where ``rounding(row)``, the ROUNDING_COLUMNS within rounding
    (the energy within ``rtol(row)``)."""
    assert len(got) == len(want)
    for g, w in zip(got, want):
        g = _normalise(g)
        if rounding(g):
            assert float(g["energy"]) == pytest.approx(float(w["energy"]), rel=rtol(g), abs=0), (g, w)
            for k in ("iterations", "evaluations"):
                assert abs(int(g[k]) - int(w[k])) <= max(3, 0.1 * int(w[k])), (k, g, w)
            g = {k: v for k, v in g.items() if k not in ROUNDING_COLUMNS}
            w = {k: v for k, v in w.items() if k not in ROUNDING_COLUMNS}
        assert g == w, (g, w)


def _on_the_free_form(backend: str):
    """Which rows moved by rounding: with the torch backend, ``lbfgs`` and ``gd`` (the per-node
    objective) and ``adam`` (the per-node gradient); with the native one, ``gd``, ``adam``,
    ``smooth`` and ``newton``, which the reference ran on the torch path and which have run
    natively since issue 13. The torch path's smoothing and Newton rows are compared bit for bit."""
    methods = ("lbfgs", "gd", "adam") if backend == "torch" else ("gd", "adam", "smooth", "newton")
    return lambda row: row["method"].split("[")[0] in methods


@exact_environment
@pytest.mark.parametrize("backend", ["native", "torch"])
def test_sweep_rows_match_the_reference(backend, tmp_path, monkeypatch):
    if backend == "native":
        _native_or_skip()
    else:
        monkeypatch.setenv("FFTORCH_NATIVE", "0")
    assert main(SWEEP + ["--backend", backend, "--out", str(tmp_path / "s")]) == 0
    rows = _read(tmp_path / "s" / "runs.csv")
    newton = lambda row: backend == "native" and row["method"].startswith("newton")  # noqa: E731
    rtol = lambda row: NEWTON_NATIVE_RTOL if newton(row) and row["converged"] == "false" else ENERGY_RTOL[row["converged"]]  # noqa: E731
    _compare_rows(rows, _read(REFERENCE / f"sweep_{backend}.csv"), _on_the_free_form(backend), rtol)
    chosen = [r for r in rows if r["method"].split("[")[0] in CHOICE]  # each row records the backend it used
    assert chosen and {r["backend"] for r in chosen} == {backend}
    assert {r["backend"] for r in rows if r["method"].split("[")[0] not in CHOICE} == {"none"}


def test_dedicated_rows_match_the_reference_anywhere(tmp_path):
    """The dedicated solve is one sparse linear solve (no iteration to amplify rounding): on any
    CPU and torch build its rows keep the reference's topology, and its energy to 1e-12."""
    out = tmp_path / "s"
    sweep = [a if a != RUNS else "dedicated" for a in SWEEP]
    assert main(sweep + ["--backend", "torch", "--out", str(out)]) == 0
    got = [_normalise(r) for r in _read(out / "runs.csv")]
    want = [r for r in _read(REFERENCE / "sweep_native.csv") if r["method"] == "dedicated"]
    assert len(got) == len(want) == 6
    for g, w in zip(got, want):
        assert float(g.pop("energy")) == pytest.approx(float(w.pop("energy")), rel=1e-12, abs=0)
        assert g == w


#: The meshes and runs ``fftorch reproduce`` had when the reference was made (its defaults since
#: grew: the yardsticks, the fronts' own fields, the domains).
REFERENCE_MESHES = ("rocker_coarse", "duck_coarse", "duck_fine", "ring_coarse")
REFERENCE_RUNS = ("dedicated", "lbfgs:random", "lbfgs:front", "lbfgs:zero")


@exact_environment
def test_reproduce_numbers_match_the_reference(tmp_path):
    """``reproduce`` on the reference's meshes and runs gives its rows, statistics, comparisons and
    ``summary.md``. The observations are not compared: issue 14 redefined them (yardsticks, per-hole
    turning, one Holm family), and ``tests/test_reproduce.py`` checks the new ones."""
    _native_or_skip()
    from fftorch.experiments.reproduce import reproduce

    ref = json.loads((REFERENCE / "reproduce_seeds8.json").read_text())
    out = tmp_path / "r"
    reproduce(out, seeds=8, meshes=REFERENCE_MESHES, runs=REFERENCE_RUNS, log=lambda *a: None)
    summary = json.loads((out / "summary.json").read_text())
    # timings are not compared, and evaluations_total is newer than the reference (the rows'
    # evaluations, which _compare_rows checks, summed)
    groups = [{k: v for k, v in g.items() if k not in ("seconds_total", "evaluations_total")} for g in summary["groups"]]
    want = [{k: v for k, v in g.items() if k != "init" or v != ""} for g in ref["groups"]]
    got = [{k: v for k, v in g.items() if k != "init" or v not in ("", "none")} for g in groups]
    assert got == want
    assert summary["comparisons"] == ref["comparisons"]
    assert (out / "summary.md").read_text() == ref["summary_md"]
    _compare_rows(_read(out / "runs.csv"), _read(REFERENCE / "reproduce_seeds8_runs.csv"))
