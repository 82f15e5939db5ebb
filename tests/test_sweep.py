"""Seed sweeps: run texts, the plan, the CSV schema, determinism across batch sizes, resume after
kill -9, refusal of a foreign configuration, and the field files."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import fftorch
from fftorch.experiments import rows as R
from fftorch.experiments import sweep as S

from _meshes import annulus, disk

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def meshes(tmp_mesh):
    ann = annulus(6)
    dk = disk(5)
    return [str(tmp_mesh("ann.obj", ann.vertices, ann.faces)), str(tmp_mesh("dsk.obj", dk.vertices, dk.faces))]


def _strip(rows):
    """Rows without the timing column, as comparable tuples."""
    return [tuple((k, r[k]) for k in S.COLUMNS if k != "seconds") for r in rows]


# --- run texts and the plan -------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, method, init, params",
    [
        ("dedicated", "dedicated", None, ()),
        ("lbfgs:random", "lbfgs", "random", ()),
        ("lbfgs[m=5]:front", "lbfgs", "front", (("m", 5),)),
        (" torch-lbfgs[stack=4, m=3]:zero ", "torch-lbfgs", "zero", (("m", 3), ("stack", 4))),
    ],
)
def test_parse_run(text, method, init, params):
    run = S.parse_run(text)
    assert (run.method, run.init, run.params) == (method, init, params)
    assert S.parse_run(run.text) == run  # canonical text reads back


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("lbfgs", "needs a start"),
        ("dedicated:random", "takes no start"),
        ("sgd:random", 'unknown method "sgd"'),
        ("lbfgs:sideways", 'unknown start "sideways"'),
        ("lbfgs[q=1]:random", 'unknown parameter "q=1"'),
        ("lbfgs[m=x]:random", "expects an integer"),
        ("lbfgs[m=0]:random", "must be >= 1"),
        ("lbfgs[stack=2]:random", 'unknown parameter "stack=2"'),
        ("lbfgs:random:x", "invalid run"),
    ],
)
def test_parse_run_errors(text, fragment):
    with pytest.raises(S.SweepError, match=fragment.replace("[", r"\[")):
        S.parse_run(text)


def test_run_options():
    base = fftorch.LBFGSOptions()
    assert S.parse_run("lbfgs:random").options(base) is base
    o = S.parse_run("lbfgs[m=3,max_iter=7]:random").options(base)
    assert (o.history_size, o.max_iter, o.tolerance_grad) == (3, 7, base.tolerance_grad)


def test_plan_covers_every_row_once_in_order(meshes):
    cfg = S.SweepConfig(meshes=meshes, runs=["dedicated", "lbfgs:random", "lbfgs:front", "torch-lbfgs[stack=3]:random"], seeds=70, seed_offset=5)
    units = S.plan(cfg)
    keys = [k for u in units for k in u.keys()]
    assert len(keys) == len(set(keys))
    per_mesh_graph = 1 + 70 + 1 + 70
    assert len(keys) == 2 * 2 * per_mesh_graph
    assert [u.index for u in units] == list(range(len(units)))
    # deterministic order: mesh, graph, run, seeds ascending
    assert [k[:2] for k in keys[:per_mesh_graph]] == [("ann", "primal")] * per_mesh_graph
    lb = [u for u in units if u.run.text == "lbfgs:random" and u.mesh == "ann" and u.graph == "primal"]
    assert [len(u.seeds) for u in lb] == [S.UNIT_SEEDS, 70 - S.UNIT_SEEDS]
    assert lb[0].seeds[0] == 5 and lb[-1].seeds[-1] == 74
    st = [u for u in units if u.run.method == "torch-lbfgs" and u.mesh == "ann" and u.graph == "dual"]
    assert all(len(u.seeds) == 3 for u in st[:-1]) and len(st[-1].seeds) == 70 % 3
    assert [u.seeds for u in units if not u.run.seeded][:2] == [(None,), (None,)]
    assert S.plan(cfg) == units


def test_config_errors(meshes, tmp_path):
    with pytest.raises(S.SweepError, match="distinct file names"):
        S.SweepConfig(meshes=[meshes[0], meshes[0]])
    with pytest.raises(S.SweepError, match='invalid graph "tri"'):
        S.SweepConfig(meshes=meshes, graphs=("tri",))
    with pytest.raises(S.SweepError, match="mesh file not found"):
        S.SweepConfig(meshes=[str(tmp_path / "nope.obj")]).identity()


# --- rows --------------------------------------------------------------------------------------


def test_csv_schema_and_values(meshes, tmp_path):
    cfg = S.SweepConfig(meshes=meshes, runs=["dedicated", "lbfgs:random", "lbfgs:zero"], seeds=3)
    yielded = list(S.sweep(cfg, tmp_path / "out", batch=2))
    with open(tmp_path / "out" / "runs.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == S.COLUMNS
        raw = list(reader)
    rows = S.read_rows(tmp_path / "out")
    assert len(raw) == len(rows) == len(yielded) == 2 * 2 * (1 + 3 + 1)
    assert _strip(rows) == _strip([R.parse_row(R.format_row(r), "x") for r in yielded])
    for r, text in zip(rows, raw):
        assert r["mesh"] in ("ann", "dsk") and r["graph"] in ("primal", "dual")
        if r["method"] == "dedicated":  # no start, no seed: "none" and -1 in the file, "" and None read back
            assert (text["init"], text["seed"], r["init"], r["seed"], r["status"]) == ("none", "-1", "", None, "solved")
        elif r["init"] == "zero":
            assert text["seed"] == "-1" and r["seed"] is None
        else:
            assert r["seed"] in (0, 1, 2) and text["seed"] == str(r["seed"])
        assert text["converged"] in ("true", "false")
        assert r["n_singularities"] == r["n_positive"] + r["n_negative"]
        # twist: one entry per hole, ';'-separated; "none" without holes
        assert len(r["twist"]) == (1 if r["mesh"] == "ann" else 0)
        assert (text["twist"] == "none") == (r["mesh"] == "dsk")
        # backend: the one that ran for lbfgs, "none" for the dedicated solver
        assert (text["backend"] in ("native", "torch")) == (r["method"] == "lbfgs") and r["backend"] == text["backend"].replace("none", "")
        assert r["seconds"] >= 0 and r["n_nodes"] > r["n_free"] > 0
    # values equal an independent solve of the same seeds
    mesh = fftorch.load_mesh(meshes[0])
    g = fftorch.build_graph(mesh, "dual")
    ref = fftorch.solve(g, "lbfgs", "random", [0, 1, 2])
    mine = [r for r in rows if (r["mesh"], r["graph"], r["method"], r["init"]) == ("ann", "dual", "lbfgs", "random")]
    assert [r["energy"] for r in mine] == ref.energy.tolist()
    assert [r["n_singularities"] for r in mine] == ref.singularities.count.tolist()
    assert [r["iterations"] for r in mine] == ref.iterations.tolist()
    assert [r["twist"] for r in mine] == [tuple(t) for t in ref.twist.tolist()]
    assert [r["status"] for r in mine] == ref.status


def test_rows_do_not_depend_on_batch(meshes, tmp_path):
    runs = ["lbfgs:random", "torch-lbfgs[stack=3]:random", "lbfgs:front"]
    cfg = S.SweepConfig(meshes=meshes[:1], runs=runs, seeds=7)
    a = list(S.sweep(cfg, tmp_path / "a", batch=1))
    b = list(S.sweep(cfg, tmp_path / "b", batch=5))
    c = list(S.sweep(cfg, None, batch=64))
    assert _strip(a) == _strip(b) == _strip(c)
    assert (tmp_path / "a" / "runs.csv").read_text().count("\n") == 1 + 2 * (7 + 7 + 1)
    # the stacked run is coupled within its stack: it differs from the per-seed run somewhere
    per_seed = [r["energy"] for r in a if r["method"] == "lbfgs" and r["init"] == "random"]
    stacked = [r["energy"] for r in a if r["method"].startswith("torch-lbfgs")]
    assert per_seed != stacked


def test_stack_of_one_is_the_seedwise_reference(meshes):
    cfg = S.SweepConfig(meshes=meshes[:1], graphs=("dual",), runs=["torch-lbfgs[stack=1]:random"], seeds=2)
    rows = list(S.sweep(cfg))
    g = fftorch.build_graph(fftorch.load_mesh(meshes[0]), "dual")
    ref = fftorch.solve(g, "torch-lbfgs-seedwise", "random", [0, 1])
    assert [r["energy"] for r in rows] == ref.energy.tolist()


def test_foreign_configuration_is_refused(meshes, tmp_path):
    out = tmp_path / "out"
    cfg = S.SweepConfig(meshes=meshes[:1], runs=["dedicated"], seeds=2)
    list(S.sweep(cfg, out))
    before = (out / "runs.csv").read_bytes()
    for other in (
        S.SweepConfig(meshes=meshes[:1], runs=["dedicated"], seeds=3),
        S.SweepConfig(meshes=meshes[:1], runs=["dedicated"], seeds=2, options=fftorch.LBFGSOptions(history_size=3)),
        S.SweepConfig(meshes=meshes[:1], runs=["dedicated"], seeds=2, dtype="float32"),
    ):
        with pytest.raises(S.SweepError, match="different configuration"):
            list(S.sweep(other, out))
    assert (out / "runs.csv").read_bytes() == before
    # a changed mesh file is a different configuration too
    Path(meshes[0]).write_text(Path(meshes[0]).read_text() + "\n# edited\n")
    with pytest.raises(S.SweepError, match="meshes"):
        list(S.sweep(cfg, out))


def test_resume_completes_missing_rows_only(meshes, tmp_path):
    cfg = S.SweepConfig(meshes=meshes, runs=["dedicated", "lbfgs:random"], seeds=6)
    full = tmp_path / "full"
    list(S.sweep(cfg, full, batch=4))
    part = tmp_path / "part"
    list(S.sweep(cfg, part, batch=4, units=[0, 1, 3]))  # some units only, as a crash would leave
    text = (part / "runs.csv").read_text()
    (part / "runs.csv").write_text(text + "ann,dual,lbfgs,random,3,12.")  # a torn last line
    new = list(S.sweep(cfg, part, batch=2))
    assert len(new) == len(S.read_rows(full)) - (text.count("\n") - 1)
    assert _strip(S.read_rows(part)) == _strip(S.read_rows(full))
    assert [c for c in (part / "runs.csv").read_text().splitlines()][0] == ",".join(S.COLUMNS)
    assert list(S.sweep(cfg, part)) == []  # complete: nothing more to do
    for f in sorted((full / "fields").glob("*.npz")):
        a, b = np.load(f), np.load(part / "fields" / f.name)
        assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)
    assert not (part / "fields" / "parts").exists()


def _cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "fftorch", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_resume_after_kill_9(tmp_mesh, tmp_path):
    m = disk(10)
    path = str(tmp_mesh("big.obj", m.vertices, m.faces))
    args = ["sweep", path, "--runs", "dedicated,lbfgs:random", "--seeds", "24", "--batch", "1", "--quiet"]
    ref = _cli(*args, "--out", str(tmp_path / "ref"))
    assert ref.wait(timeout=300) == 0, ref.stderr.read()
    rows_ref = S.read_rows(tmp_path / "ref")
    assert len(rows_ref) == 2 * 25

    out = tmp_path / "out"
    proc = _cli(*args, "--out", str(out))
    deadline = time.time() + 120
    while time.time() < deadline:
        csv_path = out / "runs.csv"
        n = csv_path.read_text().count("\n") - 1 if csv_path.exists() else 0
        if n >= 8:
            break
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(S.read_rows(out))
    assert 8 <= done < len(rows_ref), "the sweep must be killed mid-way"
    again = _cli(*args[:-1], "--out", str(out))  # same command, progress line on
    stdout, stderr = again.communicate(timeout=300)
    assert again.returncode == 0, stderr
    assert f"{len(rows_ref) - done} new rows" in stdout
    assert _strip(S.read_rows(out)) == _strip(rows_ref)
    for f in sorted((tmp_path / "ref" / "fields").glob("*.npz")):
        a, b = np.load(f), np.load(out / "fields" / f.name)
        assert all(np.array_equal(a[k], b[k]) for k in a.files)


def test_fields_file(meshes, tmp_path):
    cfg = S.SweepConfig(meshes=meshes[:1], runs=["dedicated", "lbfgs:random"], seeds=3, dtype="float32")
    rows = list(S.sweep(cfg, tmp_path / "o", batch=2))
    f = S.load_fields(tmp_path / "o", "ann", "dual", "lbfgs:random")
    g = fftorch.build_graph(fftorch.load_mesh(meshes[0]), "dual", dtype=torch.float32)
    assert f["theta"].shape == (3, g.n_nodes) and f["theta"].dtype == np.float32
    assert f["seeds"].tolist() == [0, 1, 2]
    ref = fftorch.solve(g, "lbfgs", "random", [0, 1, 2])
    assert np.array_equal(f["theta"], ref.theta.numpy())
    # the singular cycles stored are exactly the solve's
    idx = ref.singularities.index.numpy()
    dense = np.zeros_like(idx)
    dense[f["sing_row"], f["sing_cycle"]] = f["sing_index"]
    assert np.array_equal(dense, idx)
    counts = [r["n_singularities"] for r in rows if r["graph"] == "dual" and r["method"] == "lbfgs"]
    assert np.bincount(f["sing_row"], minlength=3).tolist() == counts
    d = S.load_fields(tmp_path / "o", "ann", "primal", "dedicated")
    assert d["seeds"].tolist() == [-1]
    with pytest.raises(S.SweepError, match="no fields"):
        S.load_fields(tmp_path / "o", "ann", "primal", "lbfgs:zero")


def test_config_json_records_command_and_versions(meshes, tmp_path):
    cfg = S.SweepConfig(meshes=meshes[:1], runs=["dedicated"], seeds=1)
    list(S.sweep(cfg, tmp_path / "o"))
    list(S.sweep(cfg, tmp_path / "o"))
    rec = S.load_config(tmp_path / "o")
    assert rec["identity"] == cfg.identity()
    assert not any("backend" in k for k in rec["identity"])  # rows record it, the identity does not
    assert [i["lbfgs_backend"] for i in rec["invocations"]] == ["auto", "auto"]
    assert len(rec["invocations"]) == 2
    assert rec["invocations"][0]["versions"]["torch"] == torch.__version__
    assert S.config_from_folder(tmp_path / "o").identity() == cfg.identity()


def test_cli_sweep_errors(meshes, tmp_path):
    out = tmp_path / "o"
    for args, fragment in [
        (["sweep", meshes[0], "--runs", "lbfgs", "--out", str(out)], "needs a start"),
        (["sweep", str(tmp_path / "none.obj"), "--out", str(out)], "none.obj"),
        (["sweep", meshes[0], "--graphs", "primal,,dual", "--out", str(out)], "comma-separated"),
        (["sweep", meshes[0], "--out", str(tmp_path / "no" / "such")], "does not exist"),
        (["sweep", meshes[0], "--backend", "fortran", "--out", str(out)], "--backend"),
    ]:
        p = _cli(*args)
        stdout, stderr = p.communicate(timeout=120)
        assert p.returncode == 2, stderr
        assert fragment in stderr and stderr.count("\n") == 1 and "Traceback" not in stderr
        assert not out.exists()


# --- review cases: names with dots, repairs, reserved file names, strict inputs -----------------


def test_mesh_names_with_dots(tmp_mesh, tmp_path):
    m = annulus(6)
    path = str(tmp_mesh("my.ring.v2.obj", m.vertices, m.faces))
    cfg = S.SweepConfig(meshes=[path], runs=["dedicated", "lbfgs:random"], seeds=3)
    list(S.sweep(cfg, tmp_path / "o", batch=2))
    assert not (tmp_path / "o" / "fields" / "parts").exists()
    assert S.load_fields(tmp_path / "o", "my.ring.v2", "dual", "lbfgs:random")["seeds"].tolist() == [0, 1, 2]


def test_missing_fields_are_solved_again(meshes, tmp_path):
    import shutil

    cfg = S.SweepConfig(meshes=meshes[:1], runs=["dedicated", "lbfgs:random"], seeds=3)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    keep = {f.name: np.load(f)["theta"].copy() for f in (out / "fields").glob("*.npz")}
    rows = (out / "runs.csv").read_text()
    shutil.rmtree(out / "fields")
    assert list(S.sweep(cfg, out)) == []  # no new rows...
    assert (out / "runs.csv").read_text() == rows
    for name, theta in keep.items():  # ...but the fields are back, the same
        assert np.array_equal(np.load(out / "fields" / name)["theta"], theta)


def test_only_reserved_row_files_are_read(meshes, tmp_path):
    cfg = S.SweepConfig(meshes=meshes[:1], runs=["dedicated", "lbfgs:random"], seeds=3)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    lines = (out / "runs.csv").read_text().splitlines(keepends=True)
    (out / "runs_backup.csv").write_text("".join(lines))
    (out / "runs.csv").write_text("".join(lines[:3]))  # rows deleted by hand: solved again
    assert len(list(S.sweep(cfg, out))) == len(lines) - 3
    assert (out / "runs_backup.csv").read_text() == "".join(lines)
    with pytest.raises(S.SweepError, match="rows_file"):
        list(S.sweep(cfg, out, rows_file="rank0.csv"))


def test_interrupted_merge_and_temporary_files_are_cleaned(meshes, tmp_path):
    cfg = S.SweepConfig(meshes=meshes[:1], runs=["lbfgs:random"], seeds=4)
    out = tmp_path / "o"
    list(S.sweep(cfg, out, units=[0]))  # primal only: parts, no merge yet
    parts = sorted((out / "fields" / "parts").glob("*.npz"))
    assert parts
    list(S.sweep(cfg, out))  # completes and merges
    stale = out / "fields" / "parts"
    stale.mkdir()
    import shutil

    shutil.copy(S.fields_path(out, "ann", "primal", "lbfgs:random"), stale / "ann.primal.lbfgs-random.0-4.npz")  # as if the unlink was cut
    (out / ".tmp-123-runs.csv").write_text("torn")
    assert list(S.sweep(cfg, out)) == []
    assert not stale.exists() and not (out / ".tmp-123-runs.csv").exists()


def test_version_change_warns(meshes, tmp_path):
    import json

    cfg = S.SweepConfig(meshes=meshes[:1], runs=["dedicated"], seeds=1)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    rec = json.loads((out / "config.json").read_text())
    rec["invocations"][0]["versions"]["torch"] = "0.0.1"
    (out / "config.json").write_text(json.dumps(rec))
    with pytest.warns(S.SweepWarning, match=r"torch changed since the sweep started \(torch 0.0.1 -> "):
        list(S.sweep(cfg, out))


def test_identity_normalises_the_default_eval_limit(meshes):
    a = S.SweepConfig(meshes=meshes[:1], options=fftorch.LBFGSOptions())
    b = S.SweepConfig(meshes=meshes[:1], options=fftorch.LBFGSOptions(max_eval=2500))
    c = S.SweepConfig(meshes=meshes[:1], options=fftorch.LBFGSOptions(max_eval=2400))
    assert a.identity() == b.identity() != c.identity()


def test_strict_inputs(meshes, tmp_path):
    with pytest.raises(S.SweepError, match="given twice"):
        S.parse_run("lbfgs[m=5,m=6]:random")
    with pytest.raises(S.SweepError, match="seeds <= 10000000"):
        S.SweepConfig(meshes=meshes, seeds=10**23)
    with pytest.raises(S.SweepError, match="below 2\\*\\*63"):
        S.SweepConfig(meshes=meshes, seeds=4, seed_offset=2**63)
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(S.SweepError, match="config.json: not a configuration written by this package"):
        S.config_from_folder(tmp_path)
    (tmp_path / "config.json").write_text("{")
    with pytest.raises(S.SweepError, match="config.json: not valid JSON"):
        S.config_from_folder(tmp_path)


@pytest.mark.slow  # about 45 s: runs in CI's `-m slow` step
def test_cli_stats_and_figure(meshes, tmp_path):
    import json

    out = tmp_path / "o"
    p = _cli("sweep", meshes[0], "--runs", "dedicated,lbfgs[max_iter=50,m=5]:random,lbfgs:front", "--seeds", "3", "--out", str(out), "--quiet")
    assert p.wait(timeout=300) == 0, p.stderr.read()
    p = _cli("stats", str(out))
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 0 and stderr == "", stderr
    summary = json.loads((out / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"non-standard JSON {c}"))
    assert {g["run"] for g in summary["groups"]} == {"dedicated", "lbfgs[m=5,max_iter=50]:random", "lbfgs:front"}
    assert (out / "figures" / "hist_ann.png").stat().st_size > 10_000
    p = _cli("figure", str(out), "--runs", "dedicated,lbfgs[max_iter=50,m=5]:random", "--format", "svg")  # any spelling of a run
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 0, stderr
    assert (out / "figures" / "fields_ann.svg").exists()
    for args, fragment in [
        (["figure", str(out), "--mesh", "ann", "--mesh", "duck"], 'no mesh "duck"'),
        (["figure", str(tmp_path)], "not a sweep folder"),
        (["stats", str(tmp_path)], "not a sweep folder"),
        (["figure", str(out), "--runs", "lbfgs:zero"], "not in this sweep"),
    ]:
        p = _cli(*args)
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 2 and fragment in stderr and stderr.count("\n") == 1, (args, stderr)
    assert not (out / "figures" / "fields_duck.png").exists()
    # an incomplete sweep gets statistics with a warning
    p = _cli("sweep", meshes[1], "--runs", "dedicated", "--seeds", "1", "--out", str(tmp_path / "inc"), "--quiet")
    assert p.wait(timeout=300) == 0
    lines = (tmp_path / "inc" / "runs.csv").read_text().splitlines()
    (tmp_path / "inc" / "runs.csv").write_text("\n".join(lines[:2]) + "\n")
    p = _cli("stats", str(tmp_path / "inc"))
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode == 0 and stderr.startswith("warning: ") and "incomplete sweep (1 of 2 rows)" in stderr


# --- runs.csv for pandas, the backend column, folders of older versions ------------------------

#: pandas.read_csv's default missing-value words (pandas.io.parsers.STR_NA_VALUES, pandas 2.x).
PANDAS_NA = {"", "#N/A", "#N/A N/A", "#NA", "-1.#IND", "-1.#QNAN", "-NaN", "-nan", "1.#IND", "1.#QNAN", "<NA>", "N/A", "NA", "NULL", "NaN", "None", "n/a", "nan", "null"}


def _inferred(values):
    """The dtype pandas.read_csv gives a column of these cells by default (missing words first)."""
    import re

    if any(v in PANDAS_NA for v in values):
        return "missing"
    if all(re.fullmatch(r"[+-]?\d+", v) for v in values):
        return "int"
    try:
        [float(v) for v in values]
        return "float"
    except ValueError:
        pass
    if all(v in ("True", "TRUE", "true", "False", "FALSE", "false") for v in values):
        return "bool"
    return "str"


def _column_types(path):
    try:
        import pandas as pd
    except ImportError:
        with open(path, newline="") as fh:
            raw = list(csv.DictReader(fh))
        return {c: _inferred([r[c] for r in raw]) for c in raw[0]}, [tuple(r[c] for c in ("mesh", "graph", "method", "init")) for r in raw]
    df = pd.read_csv(path)
    assert not df.isna().any().any()
    kinds = {c: {"i": "int", "f": "float", "b": "bool", "O": "str"}[df[c].dtype.kind] for c in df.columns}
    return kinds, list(df[["mesh", "graph", "method", "init"]].itertuples(index=False, name=None))


def test_runs_csv_reads_cleanly_with_pandas_defaults(meshes, tmp_path):
    """No empty cell and no missing-value word (so a groupby keeps the seedless rows), one type per
    column: seed an integer, init and twist text, the counts integers, converged a boolean."""
    runs = ["dedicated", "lbfgs:random", "lbfgs:zero", "torch-lbfgs[stack=2]:random"]
    cfg = S.SweepConfig(meshes=meshes, runs=runs, seeds=2)  # ann has one hole, dsk none
    list(S.sweep(cfg, tmp_path / "o", batch=2))
    kinds, groups = _column_types(tmp_path / "o" / "runs.csv")
    assert "missing" not in kinds.values()
    want = {c: "int" for c in ("seed", "iterations", "evaluations", "n_singularities", "n_positive", "n_negative", "index_sum", "n_nodes", "n_free")}
    want.update({c: "str" for c in ("mesh", "graph", "method", "init", "status", "twist", "hole_turning", "backend")}, energy="float", seconds="float", converged="bool")
    assert kinds == want
    # every (mesh, graph, method, init) group is there, the dedicated one included
    assert len(set(groups)) == 2 * 2 * len(runs) and len(groups) == 2 * 2 * (1 + 2 + 1 + 2)


def test_rows_record_the_backend_that_ran(meshes, tmp_path):
    runs = ["dedicated", "lbfgs:random", "lbfgs:front", "torch-lbfgs[stack=2]:random"]
    cfg = S.SweepConfig(meshes=meshes[:1], graphs=("dual",), runs=runs, seeds=2)
    rows = list(S.sweep(cfg, tmp_path / "t", backend="torch"))
    assert {(r["method"], r["backend"]) for r in rows} == {("dedicated", ""), ("lbfgs", "torch"), ("torch-lbfgs[stack=2]", "")}
    g = fftorch.build_graph(fftorch.load_mesh(meshes[0]), "dual")
    ref = fftorch.solve(g, "lbfgs", "random", [0, 1], backend="torch")
    assert [r["energy"] for r in rows if r["method"] == "lbfgs" and r["init"] == "random"] == ref.energy.tolist()
    assert [r["backend"] for r in S.read_rows(tmp_path / "t")] == [r["backend"] for r in rows]
    with pytest.raises(S.SweepError, match='invalid backend "fortran"'):
        list(S.sweep(cfg, backend="fortran"))


def test_resume_with_another_backend(meshes, tmp_path, monkeypatch):
    """The identity holds no backend: a folder started on one backend is resumed on another, and
    each row keeps the backend it was solved with."""
    from fftorch.solvers import native

    other = "native" if native.available() else "auto"
    cfg = S.SweepConfig(meshes=meshes[:1], runs=["dedicated", "lbfgs:random"], seeds=3)
    out = tmp_path / "o"
    first = list(S.sweep(cfg, out, backend="torch", units=[0, 1]))  # the primal graph
    monkeypatch.setenv("FFTORCH_NATIVE", "0")  # a machine without the native library...
    assert cfg.identity() == S.config_from_folder(out).identity()  # ...describes the same sweep
    monkeypatch.delenv("FFTORCH_NATIVE")
    second = list(S.sweep(cfg, out, backend=other))
    assert {r["graph"] for r in first} == {"primal"} and {r["graph"] for r in second} == {"dual"}
    rows = S.read_rows(out)
    assert [r["backend"] for r in rows] == [r["backend"] for r in first + second]
    assert {r["backend"] for r in rows if r["graph"] == "primal" and r["method"] == "lbfgs"} == {"torch"}
    if other == "native":
        assert {r["backend"] for r in rows if r["graph"] == "dual" and r["method"] == "lbfgs"} == {"native"}
    assert [i["lbfgs_backend"] for i in S.load_config(out)["invocations"]] == ["torch", other]


def test_describing_a_sweep_never_touches_the_native_library(meshes, tmp_path, monkeypatch):
    """identity, plan, prepare_folder, config_from_folder, and a sweep whose runs have no backend
    choice (or ask for torch) neither look for nor build the native library, nor run any program."""
    import subprocess as sp

    from fftorch.solvers import native
    from fftorch.solvers.native import library

    def forbidden(*a, **k):
        raise AssertionError("the native backend was consulted")

    looked_up = ("available", "build", "ensure_built", "status", "unavailable_reason", "library_path")
    for mod, names in ((native, looked_up + ("auto_backend",)), (library, looked_up + ("_find", "_locate"))):
        for name in names:
            assert callable(getattr(mod, name, None)), f"{mod.__name__}.{name} is gone: update this test"
            monkeypatch.setattr(mod, name, forbidden)
    monkeypatch.setattr(sp, "Popen", forbidden)
    cfg = S.SweepConfig(meshes=meshes[:1], graphs=("dual",), runs=["dedicated", "lbfgs:random", "torch-lbfgs[stack=2]:random"], seeds=2)
    ident = cfg.identity()
    S.plan(cfg)
    S.prepare_folder(cfg, tmp_path / "o")
    assert S.config_from_folder(tmp_path / "o").identity() == ident
    list(S.sweep(S.SweepConfig(meshes=meshes[:1], runs=["dedicated", "torch-lbfgs[stack=2]:random"], seeds=2), tmp_path / "a"))
    list(S.sweep(cfg, tmp_path / "o", backend="torch"))
    assert S.finalize(tmp_path / "o", cfg)
    for backend in S.BACKENDS:  # "native" is checked only where a run has a backend choice
        S.check_backend(S.SweepConfig(meshes=meshes[:1], runs=["dedicated", "scipy-lbfgsb:random"]), backend)
    for backend in ("auto", "torch"):
        S.check_backend(cfg, backend)
    list(S.sweep(S.SweepConfig(meshes=meshes[:1], runs=["dedicated", "start:random"], seeds=2), tmp_path / "n", backend="native"))


def _to_legacy(out: Path, backend: str) -> None:
    """Rewrite a sweep folder as the version before rows recorded their backend wrote it: no
    ``backend`` column, empty cells for no start, no seed and no hole, ``lbfgs_backend`` in the
    identity."""
    import json

    with open(out / "runs.csv", newline="") as fh:
        raw = list(csv.DictReader(fh))
    cols = [c for c in raw[0] if c != "backend"]
    with open(out / "runs.csv", "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(cols)
        for r in raw:
            w.writerow(["" if (c in ("init", "twist") and r[c] == "none") or (c == "seed" and r[c] == "-1") else r[c] for c in cols])
    rec = json.loads((out / "config.json").read_text())
    rec["identity"]["lbfgs_backend"] = backend
    (out / "config.json").write_text(json.dumps(rec))


def test_folders_of_the_older_version_are_read_and_resumed(meshes, tmp_path):
    cfg = S.SweepConfig(meshes=meshes, runs=["dedicated", "lbfgs:random", "lbfgs:zero"], seeds=3)
    ref = tmp_path / "ref"
    list(S.sweep(cfg, ref, backend="torch"))
    old = tmp_path / "old"
    list(S.sweep(cfg, old, backend="torch"))
    before = S.read_rows(old)
    _to_legacy(old, "torch")
    assert (old / "runs.csv").read_text().splitlines()[0] == ",".join(c for c in S.COLUMNS if c != "backend")
    assert S.read_rows(old) == before  # the same typed rows, lbfgs rows on the recorded backend
    assert {r["backend"] for r in before} == {"", "torch"}
    # cut the last rows, as an interrupted old sweep leaves them, and resume with this version
    lines = (old / "runs.csv").read_text().splitlines(keepends=True)
    (old / "runs.csv").write_text("".join(lines[:-4]))
    new = list(S.sweep(cfg, old, backend="torch"))
    assert len(new) == 4
    assert (old / "runs.csv").read_text().splitlines()[0] == ",".join(S.COLUMNS)
    assert _strip(S.read_rows(old)) == _strip(S.read_rows(ref))
    with pytest.raises(S.SweepError, match="different configuration"):  # the identity is still checked
        list(S.sweep(S.SweepConfig(meshes=meshes, runs=["dedicated", "lbfgs:random", "lbfgs:zero"], seeds=4), old))


# --- the solver registry is the list of sweep methods; nothing written before a refusal ---------


def _sample_value(kind):
    """A valid run value of a parameter type of METHOD_PARAMS, and the value it parses to."""
    if isinstance(kind, tuple):
        return kind[-1], kind[-1]
    return {int: ("3", 3), float: ("0.5", 0.5), bool: ("true", True), str: ("word", "word")}[kind]


def test_every_registry_solver_is_a_sweep_method(meshes):
    from fftorch.solvers.registry import RUNTIME, SOLVERS

    assert list(S.METHOD_PARAMS) == list(SOLVERS)
    for name, solver in SOLVERS.items():
        params = S.METHOD_PARAMS[name]
        # the solver's own parameters, but the run-time ones; the L-BFGS option keys where they apply
        assert set(params) - {"m", "max_iter"} == set(solver.defaults) - set(RUNTIME) - {"max_iter"}
        assert ("m" in params) == (name in ("lbfgs", "torch-lbfgs", "torch-lbfgs-seedwise", "scipy-lbfgsb"))
        text = f"{name}:random" if solver.seeded else name
        run = S.parse_run(text)
        assert (run.method, run.init, run.params) == (name, "random" if solver.seeded else None, ())
        for key, kind in params.items():  # each parameter parses, to the solver or to the options
            word, value = _sample_value(kind)
            one = S.parse_run(f"{name}[{key}={word}]" + (":random" if solver.seeded else ""))
            assert one.params == ((key, value),) and S.parse_run(one.text) == one
            options = one.options(fftorch.LBFGSOptions())
            if key in solver.defaults:
                assert one.optimizer_params() == {key: value} and options == fftorch.LBFGSOptions()
            else:
                assert one.optimizer_params() == {} and getattr(options, {"m": "history_size"}.get(key, key)) == value
    with pytest.raises(S.SweepError, match=r'unknown parameter "chunk_size=4" for lbfgs \(parameters: m, max_iter\)'):
        S.parse_run("lbfgs[chunk_size=4]:random")  # a run-time keyword, not a sweep parameter
    with pytest.raises(S.SweepError, match='unknown parameter "m=3" for gd'):
        S.parse_run("gd[m=3]:random")  # gd forces history 0
    assert S.parse_run("newton[max_iter=7]:random").optimizer_params() == {"max_iter": 7}  # newton's own


def test_every_registry_solver_runs_in_a_tiny_sweep(meshes, tmp_path):
    from fftorch.solvers.registry import SOLVERS

    small = {"adam": "[iters=20]", "smooth": "[iters=20]", "newton": "[max_iter=5]"}  # keep it tiny
    runs = [f"{n}{small.get(n, '')}:random" if s.seeded else n for n, s in SOLVERS.items()]
    cfg = S.SweepConfig(meshes=meshes[:1], graphs=("dual",), runs=runs, seeds=2)
    rows = list(S.sweep(cfg, tmp_path / "o", backend="torch"))
    assert [(r["method"], r["seed"]) for r in rows] == [(S.parse_run(t).label, s) for t in runs for s in (("",) if t == "dedicated" else (0, 1))]
    g = fftorch.build_graph(fftorch.load_mesh(meshes[0]), "dual")
    for text in runs:
        run = S.parse_run(text)
        ref = fftorch.solve(g, run.method, run.init, [0, 1] if run.init else [0], backend="torch", **run.optimizer_params())
        assert [r["energy"] for r in rows if r["method"] == run.label] == ref.energy.tolist(), text
    assert _strip(S.read_rows(tmp_path / "o")) == _strip([R.parse_row(R.format_row(r), "x") for r in rows])


def test_a_new_registry_solver_runs_in_a_sweep_unchanged(meshes, tmp_path, monkeypatch):
    """One registry line is all a sweep needs: its parameters typed by their defaults."""
    from fftorch.solvers import registry
    from fftorch.solvers.lbfgs import lbfgs_field

    seen = []

    def scaled(graph, x0, options=None, *, scale=1.0, turns=1, flavour="plain", chunk_size="auto"):
        seen.append((scale, turns, flavour))
        return lbfgs_field(graph, x0 * scale, options)

    monkeypatch.setitem(registry.SOLVERS, "scaled", registry.Solver(scaled, dict(scale=1.0, turns=1, flavour="plain", chunk_size="auto"), "test"))
    assert S.METHOD_PARAMS["scaled"] == {"scale": float, "turns": int, "flavour": str}
    run = S.parse_run("scaled[turns=2,scale=0.5,flavour=odd]:random")
    assert run.params == (("flavour", "odd"), ("scale", 0.5), ("turns", 2)) and run.options(fftorch.LBFGSOptions()) == fftorch.LBFGSOptions()
    with pytest.raises(S.SweepError, match="turns expects an integer"):
        S.parse_run("scaled[turns=x]:random")
    rows = list(S.sweep(S.SweepConfig(meshes=meshes[:1], graphs=("dual",), runs=[run.text], seeds=2), tmp_path / "o"))
    assert [r["method"] for r in rows] == ["scaled[flavour=odd,scale=0.5,turns=2]"] * 2 and seen == [(0.5, 2, "odd")]


def _tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_native_backend_is_checked_before_the_folder_is_touched(meshes, tmp_path, monkeypatch):
    monkeypatch.setenv("FFTORCH_NATIVE", "0")
    cfg = S.SweepConfig(meshes=meshes[:1], runs=["dedicated", "lbfgs:random"], seeds=2)
    with pytest.raises(S.SweepError, match=r'backend "native" is not available: .*FFTORCH_NATIVE=0'):
        list(S.sweep(cfg, tmp_path / "new", backend="native"))
    assert not (tmp_path / "new").exists()
    old = tmp_path / "old"
    list(S.sweep(cfg, old, backend="torch", units=[0]))  # a folder started on the torch path
    before = _tree(old)
    with pytest.raises(S.SweepError, match='backend "native" is not available'):
        list(S.sweep(cfg, old, backend="native"))
    assert _tree(old) == before  # no invocation recorded, no rows file touched
    # the command: one line, exit 2, no folder
    out = tmp_path / "cli"
    p = _cli("sweep", meshes[0], "--runs", "lbfgs:random", "--seeds", "2", "--backend", "native", "--out", str(out), env={**os.environ, "FFTORCH_NATIVE": "0"})
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 2 and stderr.startswith("error: ") and stderr.count("\n") == 1 and "FFTORCH_NATIVE=0" in stderr, stderr
    assert stdout == "" and not out.exists()


def test_a_malformed_rows_file_is_refused_before_anything_is_recorded(meshes, tmp_path, monkeypatch):
    opened = []

    class Recorded(R.RowFile):
        def __init__(self, path):
            super().__init__(path)
            opened.append(self)

    monkeypatch.setattr(S, "RowFile", Recorded)
    cfg = S.SweepConfig(meshes=meshes[:1], runs=["dedicated", "lbfgs:random"], seeds=2)
    out = tmp_path / "o"
    list(S.sweep(cfg, out, units=[0]))
    assert opened and all(f.fh.closed for f in opened)
    with open(out / "runs.csv", "a") as fh:
        fh.write("ann,dual,lbfgs,random,0\n")  # a complete but malformed line
    before = _tree(out)
    for setup in (True, False):
        with pytest.raises(S.SweepError, match="malformed row"):
            list(S.sweep(cfg, out, setup=setup))
        assert _tree(out) == before and all(f.fh.closed for f in opened)
    # an error after the rows file is open closes it too
    (out / "runs.csv").write_bytes(before["runs.csv"].rsplit(b"ann,dual", 1)[0])

    def boom(*a, **k):
        raise RuntimeError("solver failed")

    monkeypatch.setattr(S, "_solve_seeds", boom)
    n = len(opened)
    with pytest.raises(RuntimeError, match="solver failed"):
        list(S.sweep(cfg, out))
    assert len(opened) == n + 1 and all(f.fh.closed for f in opened)
    # the command says so in one line, with no unclosed-file warning
    monkeypatch.undo()
    (out / "runs.csv").write_bytes(before["runs.csv"])
    again = _tree(out)
    p = subprocess.run(
        [sys.executable, "-X", "dev", "-W", "error::ResourceWarning", "-m", "fftorch", "sweep", meshes[0], "--runs", "dedicated,lbfgs:random", "--seeds", "2", "--out", str(out), "--quiet"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert p.returncode == 2 and p.stderr.startswith("error: ") and "malformed row" in p.stderr and p.stderr.count("\n") == 1, p.stderr
    assert _tree(out) == again


def test_rows_of_another_format_are_refused_without_setup(meshes, tmp_path):
    cfg = S.SweepConfig(meshes=meshes[:1], runs=["dedicated"], seeds=1)
    out = tmp_path / "o"
    list(S.sweep(cfg, out, units=[0]))
    _to_legacy(out, "torch")
    with pytest.raises(S.SweepError, match="rows in another format") as info:
        list(S.sweep(cfg, out, setup=False))
    assert "setup" not in str(info.value) and "fftorch sweep" in str(info.value)
    list(S.sweep(cfg, out))  # as the message says: a sweep that sets up the folder converts them
    assert (out / "runs.csv").read_text().splitlines()[0] == ",".join(S.COLUMNS)
