"""Faults of a sweep folder: two sweeps at once (the folder lock), config.json of another shape,
damaged fields files and mesh copies, non-finite and malformed cells, forged duplicate rows,
bytes that are not UTF-8; and the output checks and interrupt message of `fftorch solve`."""

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from fftorch.cli import main
from fftorch.experiments import sweep as S
from fftorch.experiments.errors import FolderInUseError
from fftorch.experiments.folder import LOCK_NAME, FolderLock

from _meshes import annulus, disk

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def mesh(tmp_mesh):
    m = annulus(6)
    return str(tmp_mesh("ann.obj", m.vertices, m.faces))


def cli(argv):
    """``main(argv)`` in this process: ``(exit code, stdout, stderr)``."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def one_error_line(rc, stdout, stderr, fragment):
    assert rc == 2, stderr
    assert stdout == "" and stderr.startswith("error: ") and stderr.count("\n") == 1, stderr
    assert "Traceback" not in stderr and fragment in stderr, stderr


def tree(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def strip(rows):
    return [tuple((k, r[k]) for k in S.COLUMNS if k != "seconds") for r in rows]


def holder(folder: Path) -> subprocess.Popen:
    """Another process holding the folder's lock through the library's API until killed."""
    code = "import sys, time; from fftorch.experiments.folder import FolderLock; FolderLock(sys.argv[1]).acquire(); print('held', flush=True); time.sleep(600)"
    p = subprocess.Popen([sys.executable, "-c", code, str(folder)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline() == "held\n"
    return p


# --- 1. one sweep at a time --------------------------------------------------------------------


def test_a_folder_locked_by_another_process_is_refused_until_it_dies(mesh, tmp_path):
    cfg = S.SweepConfig(meshes=[mesh], runs=["dedicated"], seeds=1)
    out = tmp_path / "o"
    list(S.sweep(cfg, out, units=[0]))  # started, not finished
    before = tree(out)
    assert before.pop(LOCK_NAME) == b""  # released by the first sweep
    p = holder(out)
    try:
        with pytest.raises(FolderInUseError, match=rf"^{out}: in use by another sweep \(pid {p.pid}: -c {out}\)$"):
            list(S.sweep(cfg, out))
        other = S.SweepConfig(meshes=[mesh], runs=["dedicated"], seeds=5)  # any settings
        with pytest.raises(FolderInUseError, match="in use by another sweep"):
            list(S.sweep(other, out))
        rc, stdout, stderr = cli(["sweep", mesh, "--runs", "dedicated", "--seeds", "1", "--out", out])
        one_error_line(rc, stdout, stderr, f"{out}: in use by another sweep (pid {p.pid}: ")
        assert {k: v for k, v in tree(out).items() if k != LOCK_NAME} == before  # config.json untouched, nothing new
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    assert len(list(S.sweep(cfg, out))) == 1  # the kill released it
    assert len(S.read_rows(out)) == 2 and (out / LOCK_NAME).read_bytes() == b""  # emptied on release


def test_the_same_process_is_refused_while_its_sweep_runs(mesh, tmp_path):
    cfg = S.SweepConfig(meshes=[mesh], runs=["dedicated", "lbfgs:random"], seeds=2)
    out = tmp_path / "o"
    running = S.sweep(cfg, out, batch=1)
    next(running)  # mid-sweep: holds the lock
    held = json.loads((out / LOCK_NAME).read_text())
    assert held["pid"] == os.getpid()
    with pytest.raises(FolderInUseError, match=rf"in use by another sweep \(pid {os.getpid()}: "):
        list(S.sweep(cfg, out))  # this thread
    seen = []

    def other_thread():
        try:
            list(S.sweep(cfg, out))
        except FolderInUseError as exc:
            seen.append(exc)

    t = threading.Thread(target=other_thread)
    t.start()
    t.join()
    assert len(seen) == 1
    rest = list(running)  # the first sweep is unharmed and finishes
    assert len(rest) + 1 == 2 * (1 + 2)
    assert not (out / "fields" / "parts").exists()
    assert list(S.sweep(cfg, out)) == []  # released: the folder is free again
    with FolderLock(out) as lock:
        assert lock.held
        with pytest.raises(FolderInUseError):
            FolderLock(out).acquire()
    assert not lock.held


def _cli_proc(*args):
    return subprocess.Popen([sys.executable, "-m", "fftorch", *map(str, args)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


SLOW_SWEEP = """
import sys, time
from fftorch.cli import main
import fftorch.experiments.sweep as S
real = S._solve_seeds
def slow(*a, **k):  # the same solves, slower: the sweep outlasts the second one's start
    time.sleep(0.15)
    return real(*a, **k)
S._solve_seeds = slow
sys.exit(main(sys.argv[1:]))
"""


def test_a_second_sweep_started_later_cannot_break_the_first(tmp_mesh, tmp_path):
    m = disk(10)
    path = tmp_mesh("big.obj", m.vertices, m.faces)
    args = ["sweep", path, "--runs", "dedicated,lbfgs:random", "--seeds", "24", "--batch", "1", "--quiet", "--out", tmp_path / "o"]
    first = subprocess.Popen([sys.executable, "-c", SLOW_SWEEP, *map(str, args)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rows = tmp_path / "o" / "runs.csv"
    deadline = time.time() + 120
    while time.time() < deadline and not (rows.exists() and rows.read_text().count("\n") >= 3):
        time.sleep(0.01)  # the first sweep is writing rows and fields
    second = _cli_proc(*args)  # the same command, started while the first runs
    out2, err2 = second.communicate(timeout=300)
    out1, err1 = first.communicate(timeout=300)
    assert first.returncode == 0 and err1 == "", err1  # no "No such file or directory: .../.tmp-..."
    assert second.returncode == 2 and out2 == "" and err2.count("\n") == 1, err2
    assert f"in use by another sweep (pid {first.pid}: " in err2, err2
    assert len(S.read_rows(tmp_path / "o")) == 25 * 2
    assert not list((tmp_path / "o").rglob(".tmp-*")) and not (tmp_path / "o" / "fields" / "parts").exists()


def test_every_rank_stops_on_a_folder_in_use(tmp_path):
    from fftorch.data import model_path

    out = tmp_path / "o"
    p = holder(out)
    try:
        job = subprocess.run(
            [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "fftorch", "sweep", model_path("duck_coarse"),
             "--runs", "dedicated", "--seeds", "2", "--quiet", "--out", str(out)],
            cwd=ROOT, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    lines = [ln for ln in job.stderr.splitlines() if ln.startswith("error: ")]
    assert job.returncode != 0 and len(lines) == 2, job.stderr
    assert all(f"in use by another sweep (pid {p.pid}: " in ln for ln in lines), job.stderr
    assert sorted(x.name for x in out.iterdir()) == [LOCK_NAME]  # nothing written by any rank


# --- 2. config.json of another shape -----------------------------------------------------------


@pytest.mark.parametrize(
    "edit",
    [
        lambda rec: {},
        lambda rec: [{}],
        lambda rec: {"identity": 3},
        lambda rec: {"identity": {}, "invocations": 5},
        lambda rec: {**rec, "invocations": 5},
        lambda rec: {**rec, "invocations": [3]},
        lambda rec: {**rec, "invocations": [{"versions": "x"}]},
        lambda rec: {**rec, "mesh_paths": None},
        lambda rec: {**rec, "identity": {**rec["identity"], "seeds": "1"}},
        lambda rec: {**rec, "identity": {**rec["identity"], "meshes": [7]}},
    ],
    ids=["empty", "list", "identity-3", "empty-identity", "invocations-5", "invocation-3", "versions", "mesh-paths", "seeds-text", "meshes"],
)
def test_config_json_of_another_shape_is_refused_and_kept(mesh, tmp_path, edit):
    cfg = S.SweepConfig(meshes=[mesh], runs=["dedicated"], seeds=1)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    rec = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps(edit(rec)))
    before = tree(out)
    with pytest.raises(S.SweepError, match=r"config\.json: not a configuration written by this package \(.+\)$"):
        list(S.sweep(cfg, out))
    rc, stdout, stderr = cli(["sweep", mesh, "--runs", "dedicated", "--seeds", "1", "--out", out])
    one_error_line(rc, stdout, stderr, "config.json: not a configuration written by this package (")
    for command in ("stats", "figure"):
        one_error_line(*cli([command, out]), "config.json: not a configuration written by this package (")
    assert tree(out) == before  # byte-identical, nothing else written either


# --- 3. and 4. damaged fields files and mesh copies ---------------------------------------------


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_a_truncated_fields_part_is_solved_again(mesh, tmp_path):
    cfg = S.SweepConfig(meshes=[mesh], runs=["lbfgs:random"], seeds=4)
    ref = tmp_path / "ref"
    list(S.sweep(cfg, ref, batch=2))
    out = tmp_path / "o"
    list(S.sweep(cfg, out, batch=2, units=[0]))  # primal done, dual not: parts only
    part = sorted((out / "fields" / "parts").glob("*.npz"))[0]
    _truncate(part)
    with pytest.warns(S.SweepWarning, match=rf"{part}: damaged fields file .*solved again"):
        new = list(S.sweep(cfg, out, batch=2))
    assert len(new) == 4  # the dual rows; the primal rows were there, only their fields are solved again
    assert strip(S.read_rows(out)) == strip(S.read_rows(ref))
    for f in sorted((ref / "fields").glob("*.npz")):
        a, b = np.load(f), np.load(out / "fields" / f.name)
        assert all(np.array_equal(a[k], b[k]) for k in a.files)


@pytest.mark.parametrize("damage", ["truncate", "empty", "flip"])
def test_a_damaged_merged_fields_file_is_replaced(mesh, tmp_path, damage):
    cfg = S.SweepConfig(meshes=[mesh], runs=["dedicated", "lbfgs:random"], seeds=3)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    target = S.fields_path(out, "ann", "dual", "lbfgs:random")
    keep = {k: v.copy() for k, v in np.load(target).items()}
    rows = (out / "runs.csv").read_bytes()
    data = bytearray(target.read_bytes())
    if damage == "truncate":
        _truncate(target)
    elif damage == "empty":
        target.write_bytes(b"")
    else:
        import zipfile

        with zipfile.ZipFile(target) as z:
            info = z.getinfo("theta.npy")
        h = info.header_offset
        start = h + 30 + int.from_bytes(data[h + 26 : h + 28], "little") + int.from_bytes(data[h + 28 : h + 30], "little")  # past the local header
        data[start + info.compress_size // 2] ^= 0xFF  # inside the compressed theta: a bad stream or CRC
        target.write_bytes(bytes(data))
    with pytest.raises(S.SweepError, match=rf"^{target}: damaged fields file"):
        S.load_fields(out, "ann", "dual", "lbfgs:random")
    with pytest.warns(S.SweepWarning, match=rf"{target}: damaged fields file"):
        assert list(S.sweep(cfg, out)) == []  # no new rows; the fields are solved again
    assert (out / "runs.csv").read_bytes() == rows
    again = np.load(target)
    assert all(np.array_equal(again[k], keep[k]) for k in keep)


def test_a_truncated_mesh_copy_is_refused_by_figure_and_rewritten_by_the_sweep(mesh, tmp_path):
    cfg = S.SweepConfig(meshes=[mesh], runs=["dedicated"], seeds=1)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    copy = out / "meshes" / "ann.npz"
    keep = {k: v.copy() for k, v in np.load(copy).items()}
    _truncate(copy)
    rc, stdout, stderr = cli(["figure", out])
    one_error_line(rc, stdout, stderr, f"{copy}: damaged mesh copy (")
    assert not (out / "figures").exists()
    with pytest.warns(S.SweepWarning, match=rf"{copy}: damaged mesh copy"):
        list(S.sweep(cfg, out))
    assert all(np.array_equal(np.load(copy)[k], keep[k]) for k in keep)
    # a copy that reads but holds other arrays (or another digest) is written again too
    np.savez_compressed(copy, vertices=keep["vertices"] * 2, faces=keep["faces"], sha256=keep["sha256"])
    with pytest.warns(S.SweepWarning, match="other arrays than the mesh file"):
        list(S.sweep(cfg, out))
    assert all(np.array_equal(np.load(copy)[k], keep[k]) for k in keep)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        list(S.sweep(cfg, out))  # an intact copy: no warning, left alone


# --- 5. non-finite and malformed cells ----------------------------------------------------------


def _edit_cell(path: Path, line: int, column: str, value: str) -> None:
    lines = path.read_text().splitlines(keepends=True)
    cells = lines[line - 1].rstrip("\n").split(",")
    cells[S.COLUMNS.index(column)] = value
    lines[line - 1] = ",".join(cells) + "\n"
    path.write_text("".join(lines))


def test_a_nan_energy_does_not_block_stats(mesh, tmp_path):
    cfg = S.SweepConfig(meshes=[mesh], graphs=["primal"], runs=["dedicated", "lbfgs:random"], seeds=4)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    _edit_cell(out / "runs.csv", 3, "energy", "nan")  # the first lbfgs row
    _edit_cell(out / "runs.csv", 4, "energy", "inf")
    rows = S.read_rows(out)
    rc, stdout, stderr = cli(["stats", out])
    assert rc == 0, stderr
    assert stderr == f"warning: {out / 'runs.csv'}: 2 rows with an energy that is not finite, left out of the energy quantiles\n"
    summary = json.loads((out / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"non-standard JSON {c}"))
    g = next(g for g in summary["groups"] if g["method"] == "lbfgs")
    assert g["n"] == 4 and g["energy_nonfinite"] == 2
    assert sum(g["histogram"].values()) == 4 and g["mean"] == np.mean([r["n_singularities"] for r in rows if r["method"] == "lbfgs"])
    finite = sorted(r["energy"] for r in rows if r["method"] == "lbfgs" and np.isfinite(r["energy"]))
    assert g["energy_quantiles"]["0.0"] == finite[0] and g["energy_quantiles"]["1.0"] == finite[-1]
    assert "energy_nonfinite" not in next(g for g in summary["groups"] if g["method"] == "dedicated")
    assert "(2 not finite)" in (out / "summary.md").read_text()
    # a group with no finite energy: no quantiles, still its counts
    _edit_cell(out / "runs.csv", 2, "energy", "nan")
    assert cli(["stats", out])[0] == 0
    d = next(g for g in json.loads((out / "summary.json").read_text())["groups"] if g["method"] == "dedicated")
    assert d["energy_quantiles"]["0.5"] is None and d["n"] == 1 and d["energy_nonfinite"] == 1


def test_a_malformed_cell_names_the_file_and_line(mesh, tmp_path):
    cfg = S.SweepConfig(meshes=[mesh], graphs=["primal"], runs=["dedicated", "lbfgs:random"], seeds=2)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    _edit_cell(out / "runs.csv", 3, "energy", "abc")
    with pytest.raises(S.SweepError, match=rf"^{out / 'runs.csv'}: line 3: malformed row"):
        S.read_rows(out)
    one_error_line(*cli(["stats", out]), f"{out / 'runs.csv'}: line 3: malformed row")
    with open(out / "runs.csv", "w") as fh:  # an extra cell
        fh.write(",".join(S.COLUMNS) + "\n" + ",".join(["x"] * (len(S.COLUMNS) + 1)) + "\n")
    with pytest.raises(S.SweepError, match="line 2: malformed row .*more cells"):
        S.read_rows(out)


# --- 6. duplicate rows ---------------------------------------------------------------------------


def _forged(line: str) -> str:
    cells = line.rstrip("\n").split(",")
    cells[S.COLUMNS.index("n_singularities")] = str(int(cells[S.COLUMNS.index("n_singularities")]) + 40)
    cells[S.COLUMNS.index("energy")] = "0.5"
    return ",".join(cells) + "\n"


@pytest.mark.parametrize("where", ["before", "after", "in-a-part"])
def test_a_forged_duplicate_row_cannot_win(mesh, tmp_path, where):
    cfg = S.SweepConfig(meshes=[mesh], runs=["dedicated", "lbfgs:random"], seeds=3)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    final = (out / "runs.csv").read_text()
    lines = final.splitlines(keepends=True)
    forged = _forged(lines[3])  # an lbfgs row
    if where == "before":
        (out / "runs.csv").write_text(lines[0] + forged + "".join(lines[1:]) + lines[3])  # and an exact copy
    elif where == "after":
        (out / "runs.csv").write_text(final + forged)
    else:
        (out / "runs.part-x.csv").write_text(lines[0] + forged)
    assert list(S.sweep(cfg, out)) == []  # complete: finalize rewrites runs.csv
    assert (out / "runs.csv").read_text() == final
    assert not (out / "runs.part-x.csv").exists()


def test_duplicates_that_cannot_be_decided_are_an_error(mesh, tmp_path):
    cfg = S.SweepConfig(meshes=[mesh], runs=["dedicated", "lbfgs:random"], seeds=3)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    lines = (out / "runs.csv").read_text().splitlines(keepends=True)
    cells = lines[3].rstrip("\n").split(",")
    cells[S.COLUMNS.index("iterations")] = "999"  # agrees with the fields (energy, count) like the real row
    (out / "runs.csv").write_text("".join(lines[:3]) + ",".join(cells) + "\n" + "".join(lines[3:]))
    before = tree(out)
    with pytest.raises(S.SweepError, match=rf"^{out / 'runs.csv'}: line 4: row ann primal lbfgs:random seed 1 differs from the row at runs.csv line 5, and more than one agrees"):
        list(S.sweep(cfg, out))
    shutil.rmtree(out / "fields")
    with pytest.raises(S.SweepError):  # fields gone: none agrees, still no choice by position
        S.finalize(out, cfg)
    assert (out / "runs.csv").read_bytes() == before["runs.csv"]


# --- 7. bytes that are not UTF-8 ------------------------------------------------------------------


@pytest.mark.parametrize("name", ["runs.csv", "runs.part-rank1.csv"])
def test_an_invalid_byte_names_the_file_and_line(mesh, tmp_path, name):
    cfg = S.SweepConfig(meshes=[mesh], runs=["dedicated", "lbfgs:random"], seeds=2)
    out = tmp_path / "o"
    list(S.sweep(cfg, out, units=[0, 1]))
    data = (out / "runs.csv").read_bytes().split(b"\n")
    data[2] = data[2].replace(b"lbfgs", b"lb\xfffgs", 1)
    (out / "runs.csv").unlink()
    (out / name).write_bytes(b"\n".join(data))
    before = tree(out)
    with pytest.raises(S.SweepError, match=rf"^{out / name}: line 3: invalid byte 0xff \(not UTF-8 text\)$"):
        S.read_rows(out / name)
    one_error_line(*cli(["sweep", mesh, "--runs", "dedicated,lbfgs:random", "--seeds", "2", "--out", out]), f"{out / name}: line 3: invalid byte 0xff")
    assert tree(out) == before


def test_a_torn_multibyte_character_on_the_last_line_is_dropped(mesh, tmp_path):
    cfg = S.SweepConfig(meshes=[mesh], runs=["dedicated"], seeds=1)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    rows = S.read_rows(out)
    with open(out / "runs.csv", "ab") as fh:
        fh.write("é,primal".encode()[:1])  # a crash cut a mesh name in the middle of its first character
    assert S.read_rows(out) == rows
    assert list(S.sweep(cfg, out)) == [] and S.read_rows(out) == rows


def test_a_cell_the_csv_reader_refuses_names_the_file_and_line(mesh, tmp_path):
    cfg = S.SweepConfig(meshes=[mesh], runs=["dedicated"], seeds=1)
    out = tmp_path / "o"
    list(S.sweep(cfg, out))
    with open(out / "runs.csv", "a") as fh:
        fh.write('"' + "x" * 200_000 + '"\n')  # over the csv module's field limit
    with pytest.raises(S.SweepError, match=r"runs\.csv: line 4: malformed row \(field larger than field limit"):
        S.read_rows(out)


# --- 8. and 9. fftorch solve ----------------------------------------------------------------------


def _no_solve(monkeypatch):
    import fftorch.solvers.dispatch as dispatch

    def solve(*a, **k):
        raise AssertionError("the solve must not start")

    monkeypatch.setattr(dispatch, "solve", solve)


def test_solve_refuses_an_unwritable_output_folder_before_solving(mesh, tmp_path, monkeypatch):
    _no_solve(monkeypatch)
    folder = tmp_path / "ro"
    folder.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **k: False if os.path.abspath(p) == str(folder) and mode & os.W_OK else real(p, mode, **k))
    rc, stdout, stderr = cli(["solve", mesh, "--out", folder / "x.npz"])
    one_error_line(rc, stdout, stderr, f"--out {folder / 'x.npz'}: folder {folder} is not writable")
    rc, stdout, stderr = cli(["sweep", mesh, "--out", folder / "d"])
    one_error_line(rc, stdout, stderr, f"folder {folder} is not writable")
    rc, stdout, stderr = cli(["sweep", mesh, "--out", folder])
    one_error_line(rc, stdout, stderr, f"folder {folder} is not writable")
    for args, fragment in [
        (["--out", tmp_path / "none" / "x.npz"], "does not exist"),
        (["--out", folder], "expected a .npz file name"),
    ]:
        one_error_line(*cli(["solve", mesh, *args]), fragment)
    assert list(folder.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0 if hasattr(os, "geteuid") else True, reason="permissions do not bind root")
def test_solve_refuses_a_read_only_folder(mesh, tmp_path, monkeypatch):
    _no_solve(monkeypatch)
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        one_error_line(*cli(["solve", mesh, "--out", folder / "x.npz"]), "is not writable")
    finally:
        folder.chmod(0o755)


def test_interrupted_solve_says_interrupted_only(mesh, tmp_path, monkeypatch):
    import fftorch.solvers.dispatch as dispatch

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(dispatch, "solve", interrupted)
    rc, stdout, stderr = cli(["solve", mesh, "--out", tmp_path / "x.npz"])
    assert (rc, stdout, stderr) == (130, "", "error: interrupted\n")
    assert not list(tmp_path.glob("*.npz")) and not list(tmp_path.glob(".tmp-*"))
