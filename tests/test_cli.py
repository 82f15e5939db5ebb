"""The command line: ``fftorch solve``, ``info``, ``mesh`` and ``native``, called in-process through
``fftorch.cli.main`` (subprocess tests check the console command's exit code, stderr, and that
``--help`` and argument errors import no torch).

Solves use the shipped ``duck_coarse`` with few L-BFGS iterations (its vertex and triangle counts
are read from the file here, independently of the mesh reader); error paths use tiny meshes
written to ``tmp_path``. ``../shared/meshes/duck.obj`` (a clockwise file) adds one ``info`` case
when that folder is present.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import fftorch
from fftorch.cli import main
from fftorch.data import model_path
from _meshes import SHARED_MESHES, shared_available

MESHES_DIR = Path(__file__).resolve().parents[1] / "meshes"  # the checkout's shipped models


def obj_arrays(path):
    """``(vertices [V, 2], faces [F, 3] 0-based)`` of a plain ``v``/``f`` OBJ file, read here."""
    v, f = [], []
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if parts and parts[0] == "v":
            v.append([float(parts[1]), float(parts[2])])
        elif parts and parts[0] == "f":
            f.append([int(t.split("/")[0]) - 1 for t in parts[1:4]])
    return np.array(v), np.array(f)


def clockwise_faces(path) -> int:
    """Number of faces of an OBJ file listed clockwise (negative signed area)."""
    v, f = obj_arrays(path)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    return int((cross < 0).sum())


DUCK_PATH = model_path("duck_coarse")
DUCK_V, DUCK_F = (len(a) for a in obj_arrays(DUCK_PATH))
SQUARE_OBJ = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n"
BAD_OBJ = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3\nf 1 3 9\n"  # face index 9 of 4 vertices

EXPECTED_KEYS = {"theta", "seeds", "energy", "n_singularities", "iterations", "converged", "graph"}


def run(argv):
    """``main(argv)`` with stdout and stderr captured: ``(exit code, stdout, stderr)``."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def load_npz(path):
    with np.load(path) as d:
        return {k: d[k] for k in d.files}


def boundary_loops(faces, n_vertices):
    """Components of the graph of undirected edges used by exactly one face."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, cnt = np.unique(e, axis=0, return_counts=True)
    b = uniq[cnt == 1]
    adj = coo_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(n_vertices, n_vertices))
    labels = connected_components(adj, directed=False)[1]
    return len(np.unique(labels[np.unique(b)]))


def assert_one_error_line(rc, out, err, pattern):
    assert rc == 2, (rc, out, err)
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    assert "Traceback" not in err
    assert re.search(pattern, lines[0]), (pattern, lines[0])


# --------------------------------------------------------------------------------------------
# fixtures: the duck, and solves cached for the module


@pytest.fixture(scope="module")
def duck():
    return Path(DUCK_PATH)


@pytest.fixture(scope="module")
def graphs(duck):
    mesh = fftorch.load_mesh(duck)
    cache = {}

    def get(kind, dtype=torch.float64):
        if (kind, dtype) not in cache:
            cache[kind, dtype] = fftorch.build_graph(mesh, kind, dtype=dtype)
        return cache[kind, dtype]

    return get


@pytest.fixture(scope="module")
def solved(duck, tmp_path_factory):
    """``solved(*args)``: run ``fftorch solve duck_coarse.obj *args --out F.npz`` once, return (arrays, stdout)."""
    folder = tmp_path_factory.mktemp("solves")
    cache = {}

    def get(*args):
        if args not in cache:
            out = folder / f"run{len(cache)}.npz"
            rc, stdout, stderr = run(["solve", duck, *args, "--out", out])
            assert rc == 0, stderr
            assert stderr == ""
            cache[args] = (load_npz(out), stdout, out)
        return cache[args]

    return get


LBFGS_ARGS = ("--method", "lbfgs", "--batch", "2", "--max-iter", "30", "--seed", "3")
DEDICATED_ARGS = ("--method", "dedicated", "--batch", "2", "--seed", "5")


# --------------------------------------------------------------------------------------------
# solve: the npz


@pytest.mark.parametrize("kind", ["primal", "dual"])
@pytest.mark.parametrize("method", ["dedicated", "lbfgs"])
def test_solve_npz(solved, graphs, method, kind):
    base = DEDICATED_ARGS if method == "dedicated" else LBFGS_ARGS
    first = 5 if method == "dedicated" else 3
    d, stdout, out = solved(*base, "--graph", kind)
    assert EXPECTED_KEYS <= set(d)
    n = DUCK_V if kind == "primal" else DUCK_F
    b = 2
    assert d["theta"].shape == (b, n) and d["theta"].dtype == np.float64
    assert np.isfinite(d["theta"]).all()
    assert d["seeds"].shape == (b,) and np.issubdtype(d["seeds"].dtype, np.integer)
    np.testing.assert_array_equal(d["seeds"], [first, first + 1])
    assert d["energy"].shape == (b,) and d["energy"].dtype == np.float64
    assert d["n_singularities"].shape == (b,) and np.issubdtype(d["n_singularities"].dtype, np.integer)
    assert d["iterations"].shape == (b,) and np.issubdtype(d["iterations"].dtype, np.integer)
    assert d["converged"].shape == (b,) and d["converged"].dtype == np.bool_
    assert d["graph"].shape == () and str(d["graph"]) == kind

    graph = graphs(kind)
    theta = torch.from_numpy(d["theta"])
    np.testing.assert_allclose(d["energy"], fftorch.energy(theta, graph).numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(d["n_singularities"], fftorch.singularities(theta, graph).count.numpy())

    if method == "dedicated":  # one solution, repeated for each seed
        np.testing.assert_array_equal(d["theta"][0], d["theta"][1])
        np.testing.assert_array_equal(d["iterations"], [0, 0])
        assert d["converged"].all()
    else:
        assert (d["iterations"] >= 1).all() and (d["iterations"] <= 30).all()
        assert not np.array_equal(d["theta"][0], d["theta"][1])  # different random starts

    assert f"wrote {out}" in stdout
    assert f"{kind} graph, {n} nodes" in stdout


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_seed_result_does_not_depend_on_batch(solved, kind):
    """``--seed 3 --batch 2`` rows equal ``--seed 3 --batch 1`` and ``--seed 4 --batch 1``."""
    both = solved(*LBFGS_ARGS, "--graph", kind)[0]
    for row, seed in enumerate((3, 4)):
        one = solved("--method", "lbfgs", "--batch", "1", "--max-iter", "30", "--seed", str(seed), "--graph", kind)[0]
        assert one["theta"].shape == (1, both["theta"].shape[1])
        np.testing.assert_array_equal(one["seeds"], [seed])
        np.testing.assert_allclose(one["theta"][0], both["theta"][row], rtol=0, atol=1e-12)
        np.testing.assert_allclose(one["energy"][0], both["energy"][row], rtol=1e-12)
        assert one["n_singularities"][0] == both["n_singularities"][row]
        assert one["iterations"][0] == both["iterations"][row]


@pytest.mark.parametrize(
    "kind, args",
    [
        ("primal", ("--method", "lbfgs", "--max-iter", "10")),
        ("dual", ("--method", "dedicated")),
    ],
)
def test_solve_float32(solved, graphs, kind, args):
    d = solved(*args, "--graph", kind, "--dtype", "float32")[0]
    assert d["theta"].dtype == np.float32
    assert d["theta"].shape == (1, DUCK_V if kind == "primal" else DUCK_F)
    assert str(d["dtype"]) == "float32"
    graph = graphs(kind, torch.float32)
    theta = torch.from_numpy(d["theta"])
    np.testing.assert_allclose(d["energy"], fftorch.energy(theta, graph).numpy(), rtol=1e-5)
    np.testing.assert_array_equal(d["n_singularities"], fftorch.singularities(theta, graph).count.numpy())


def test_solve_quiet_prints_nothing(tmp_path, tmp_mesh):
    mesh = tmp_mesh("square.obj", SQUARE_OBJ)
    out = tmp_path / "q.npz"
    rc, stdout, stderr = run(["solve", mesh, "--method", "dedicated", "--quiet", "--out", out])
    assert (rc, stdout, stderr) == (0, "", "")
    d = load_npz(out)
    assert d["theta"].shape == (1, 4)
    assert sorted(os.listdir(tmp_path)) == ["q.npz", "square.obj"]  # no temporary file left


def test_solve_overwrites_existing_output_on_success(tmp_path, tmp_mesh):
    mesh = tmp_mesh("square.obj", SQUARE_OBJ)
    out = tmp_path / "old.npz"
    out.write_bytes(b"old contents")
    rc, _, stderr = run(["solve", mesh, "--method", "dedicated", "--quiet", "--out", out])
    assert rc == 0, stderr
    assert load_npz(out)["theta"].shape == (1, 4)


@pytest.mark.parametrize("command", ["info", "solve"])
def test_mesh_without_interior_vertex_dual_graph(tmp_path, tmp_mesh, command):
    mesh = tmp_mesh("square.obj", SQUARE_OBJ)
    out = tmp_path / "sq.npz"
    argv = ["info", mesh] if command == "info" else ["solve", mesh, "--graph", "dual", "--method", "dedicated", "--out", out]
    rc, stdout, err = run(argv)
    assert (rc, err) == (0, "")
    if command == "info":
        assert re.search(r"dual: 2 nodes", stdout)
    else:
        assert load_npz(out)["theta"].shape == (1, 2)


# --------------------------------------------------------------------------------------------
# solve: user errors (exit 2, one 'error: ' line, no output file)


def _error_cases():
    cuda_skip = pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
    return [
        pytest.param(lambda t: ["solve", t / "nosuch.obj", "--out", t / "o.npz"], r"nosuch\.obj: no such file", id="missing-mesh"),
        pytest.param(lambda t: ["solve", "nosuch_model", "--out", t / "o.npz"], r"nosuch_model: no such file", id="missing-model-name"),
        pytest.param(lambda t: ["solve", t / "bad.obj", "--out", t / "o.npz"], r"bad\.obj: face indices out of range", id="bad-mesh"),
        pytest.param(lambda t: ["solve", t / "sq.obj", "--graph", "tree", "--out", t / "o.npz"], r"--graph: invalid choice: 'tree'", id="unknown-graph"),
        pytest.param(lambda t: ["solve", t / "sq.obj", "--method", "sgd", "--out", t / "o.npz"], r"--method: invalid choice: 'sgd'", id="unknown-method"),
        pytest.param(lambda t: ["solve", t / "sq.obj", "--batch", "0", "--out", t / "o.npz"], r"--batch: expected a positive integer, got '0'", id="batch-0"),
        pytest.param(lambda t: ["solve", t / "sq.obj", "--batch", "two", "--out", t / "o.npz"], r"--batch: expected a positive integer", id="batch-text"),
        pytest.param(lambda t: ["solve", t / "sq.obj", "--seed", "-1", "--out", t / "o.npz"], r"--seed: expected a non-negative integer", id="seed-negative"),
        pytest.param(lambda t: ["solve", t / "sq.obj", "--max-iter", "0", "--out", t / "o.npz"], r"--max-iter: expected a positive integer", id="max-iter-0"),
        pytest.param(lambda t: ["solve", t / "sq.obj", "--dtype", "float16", "--out", t / "o.npz"], r"--dtype: invalid choice", id="dtype"),
        pytest.param(
            lambda t: ["solve", t / "sq.obj", "--device", "cuda", "--out", t / "o.npz"],
            r"--device cuda requested but CUDA is not available",
            id="cuda-unavailable",
            marks=cuda_skip,
        ),
        pytest.param(lambda t: ["solve", t / "sq.obj", "--device", "tpu9", "--out", t / "o.npz"], r"invalid --device 'tpu9'", id="bad-device"),
        pytest.param(lambda t: ["solve", t / "sq.obj", "--out", t / "missing" / "o.npz"], r"folder .*missing does not exist", id="out-missing-folder"),
        pytest.param(lambda t: ["solve", t / "sq.obj", "--out", t / "o.txt"], r"o\.txt: expected a \.npz file name", id="out-no-npz"),
        pytest.param(lambda t: ["solve", t / "sq.obj", "--out", t / "o"], r"expected a \.npz file name", id="out-no-suffix"),
        pytest.param(lambda t: ["solve", t / "sq.obj"], r"required: --out", id="out-missing"),
        pytest.param(lambda t: ["solve", "--out", t / "o.npz"], r"required: MESH", id="mesh-missing"),
        pytest.param(lambda t: ["frobnicate"], r"invalid choice: 'frobnicate'", id="unknown-command"),
    ]


@pytest.mark.parametrize("make_argv, pattern", _error_cases())
def test_solve_errors(tmp_path, tmp_mesh, make_argv, pattern):
    tmp_mesh("sq.obj", SQUARE_OBJ)
    tmp_mesh("bad.obj", BAD_OBJ)
    before = sorted(os.listdir(tmp_path))
    rc, out, err = run(make_argv(tmp_path))
    assert_one_error_line(rc, out, err, pattern)
    assert sorted(os.listdir(tmp_path)) == before  # no output (nor temporary) file


def test_out_is_a_directory(tmp_path, tmp_mesh):
    mesh = tmp_mesh("sq.obj", SQUARE_OBJ)
    (tmp_path / "d.npz").mkdir()
    rc, out, err = run(["solve", mesh, "--out", tmp_path / "d.npz"])
    assert_one_error_line(rc, out, err, r"d\.npz: is a directory")
    assert os.listdir(tmp_path / "d.npz") == []


@pytest.mark.parametrize(
    "args, pattern",
    [
        (["bad.obj"], r"face indices out of range"),
        (["nosuch.obj"], r"no such file"),
        (["sq.obj", "--batch", "0"], r"--batch"),
        (["sq.obj", "--graph", "tree"], r"--graph"),
    ],
)
def test_failed_run_leaves_existing_output_untouched(tmp_path, tmp_mesh, args, pattern):
    tmp_mesh("sq.obj", SQUARE_OBJ)
    tmp_mesh("bad.obj", BAD_OBJ)
    out = tmp_path / "keep.npz"
    out.write_bytes(b"previous result")
    stat = out.stat()
    before = sorted(os.listdir(tmp_path))
    rc, stdout, err = run(["solve", tmp_path / args[0], *args[1:], "--out", out])
    assert_one_error_line(rc, stdout, err, pattern)
    assert out.read_bytes() == b"previous result"
    assert out.stat().st_mtime_ns == stat.st_mtime_ns
    assert sorted(os.listdir(tmp_path)) == before


def test_subprocess_exit_code_and_stderr(tmp_path, tmp_mesh):
    mesh = tmp_mesh("bad.obj", BAD_OBJ)
    out = tmp_path / "out.npz"
    proc = subprocess.run(
        [sys.executable, "-m", "fftorch", "solve", str(mesh), "--out", str(out)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ")
    assert "bad.obj: face indices out of range" in lines[0]
    assert proc.stderr.endswith("\n")
    assert not out.exists()


def test_console_command_exits_with_mains_status(tmp_path, duck):
    """The console command (``fftorch.cli:run``, also ``python -m fftorch``) exits with ``main``'s
    status, after a normal interpreter exit: its stdout, stderr and result file are those of
    ``main`` in this process."""
    from importlib.metadata import entry_points

    (script,) = [e for e in entry_points(group="console_scripts") if e.name == "fftorch"]
    assert script.value == "fftorch.cli:run"
    for argv in (["info", str(duck)], ["solve", str(duck), "--batch", "0", "--out", "x.npz"]):
        expected = run(argv)
        proc = subprocess.run([sys.executable, "-m", "fftorch", *argv], capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert (proc.returncode, proc.stdout, proc.stderr) == expected
    alive = subprocess.run([sys.executable, "-c", "import fftorch.__main__; print('alive')"], capture_output=True, text=True, timeout=120)
    assert alive.stdout == "alive\n"  # importing the module runs nothing
    out_sub, out_here = tmp_path / "sub.npz", tmp_path / "here.npz"
    args = ["solve", str(duck), "--batch", "2", "--max-iter", "5", "--backend", "torch", "--quiet"]
    proc = subprocess.run([sys.executable, "-m", "fftorch", *args, "--out", str(out_sub)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert run([*args, "--out", out_here])[0] == 0
    a, b = load_npz(out_sub), load_npz(out_here)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("code", [0, 2, 130])
def test_run_exits_with_mains_code(monkeypatch, code):
    import fftorch.cli as cli

    monkeypatch.setattr(cli, "main", lambda argv=None: code)
    with pytest.raises(SystemExit) as info:
        cli.run()
    assert info.value.code == code


def test_no_process_time_tricks():
    """No os._exit, gc.freeze nor collector pauses in the command's path."""
    import fftorch.cli as cli

    source = Path(cli.__file__).read_text()
    for trick in ("os._exit", "gc.freeze", "gc.disable", "FFTORCH_FAST_EXIT", "_gc"):
        assert trick not in source, trick
    assert "_gc" not in Path(fftorch.__file__).read_text()
    import importlib.util

    assert importlib.util.find_spec("fftorch._gc") is None  # the collector-pause helper is gone


# --------------------------------------------------------------------------------------------
# info and mesh


@pytest.mark.parametrize("where", ["shipped"] + (["shared"] if shared_available() else []))
def test_info_duck(where):
    """Counts read from the file here; ``re-oriented`` = the faces listed clockwise (all of the
    shared duck.obj, a clockwise file)."""
    duck = Path(DUCK_PATH) if where == "shipped" else SHARED_MESHES / "duck.obj"
    if not duck.is_file():
        pytest.skip(f"{duck} not found")
    v, f = obj_arrays(duck)
    rc, out, err = run(["info", duck])
    assert rc == 0 and err == ""
    lines = out.splitlines()
    assert lines[0].startswith(f"{duck}: {len(v)} vertices, {len(f)} triangles")
    assert f"({clockwise_faces(duck)} re-oriented)" in lines[0]
    assert any(re.match(rf"\s+primal: {len(v)} nodes", line) for line in lines)
    assert any(re.match(rf"\s+dual: {len(f)} nodes", line) for line in lines)


def test_info_shipped_model_name(monkeypatch, tmp_path):
    """A bare name (no suffix, no folder) is looked up in the package's meshes/ folder."""
    from fftorch.data import model_path

    shipped = model_path("duck_coarse")
    monkeypatch.chdir(tmp_path)  # resolution must not depend on the working directory
    rc, out, err = run(["info", "duck_coarse"])
    assert rc == 0, err
    mesh = fftorch.load_mesh(shipped)
    assert out.splitlines()[0].startswith(f"{shipped}: {mesh.n_vertices} vertices, {mesh.n_faces} triangles")


def test_info_bad_mesh(tmp_mesh):
    mesh = tmp_mesh("bad.obj", BAD_OBJ)
    rc, out, err = run(["info", mesh])
    assert_one_error_line(rc, out, err, r"bad\.obj: face indices out of range")


def test_version(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"fftorch {fftorch.__version__}"


def test_mesh_ring(tmp_path):
    out = tmp_path / "X.obj"
    rc, stdout, err = run(["mesh", "ring", "--edge-length", "0.1", "--out", out])
    assert rc == 0, err
    assert err == ""
    mesh = fftorch.load_mesh(out)
    assert boundary_loops(mesh.faces, mesh.n_vertices) == 2
    assert f"ring: {mesh.n_vertices} vertices, {mesh.n_faces} triangles" in stdout


def test_mesh_unknown_name(tmp_path):
    import fftorch.mesh as shapes
    out = tmp_path / "X.obj"
    rc, stdout, err = run(["mesh", "nosuch", "--edge-length", "0.1", "--out", out])
    assert_one_error_line(rc, stdout, err, r'unknown model "nosuch"')
    for name in shapes.SHAPES + shapes.EXTRA_SHAPES:
        assert name in err
    assert "ring" in err
    assert not out.exists()
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    "args, pattern",
    [
        (["--edge-length", "0", "--out", "X.obj"], r"--edge-length: expected a positive number"),
        (["--edge-length", "inf", "--out", "X.obj"], r"--edge-length: expected a positive number"),
        (["--edge-length", "0.1", "--out", "X.npz"], r"expected a \.obj file name"),
    ],
)
def test_mesh_argument_errors(tmp_path, monkeypatch, args, pattern):
    monkeypatch.chdir(tmp_path)
    rc, stdout, err = run(["mesh", "ring", *args])
    assert_one_error_line(rc, stdout, err, pattern)
    assert os.listdir(tmp_path) == []


# --------------------------------------------------------------------------------------------
# the L-BFGS methods behind one command


@pytest.mark.parametrize("method", ["lbfgs", "torch-lbfgs", "torch-lbfgs-seedwise"])
def test_solve_lbfgs_methods(tmp_path, duck, method):
    out = tmp_path / f"{method}.npz"
    rc, stdout, err = run(["solve", duck, "--graph", "dual", "--method", method, "--batch", "3", "--max-iter", "25", "--out", out])
    assert rc == 0, err
    d = load_npz(out)
    assert str(d["method"]) == method and d["theta"].shape == (3, DUCK_F)
    assert (d["iterations"] <= 25).all()
    if method == "torch-lbfgs":  # one coupled run: one shared iteration counter
        assert len(set(d["iterations"].tolist())) == 1


def test_solve_lbfgs_equals_seedwise_on_short_runs(tmp_path, duck):
    """The batched per-seed L-BFGS and torch.optim.LBFGS seed by seed agree over 20 iterations."""
    outs = {}
    for method in ("lbfgs", "torch-lbfgs-seedwise"):
        outs[method] = tmp_path / f"{method}.npz"
        rc, _, err = run(["solve", duck, "--method", method, "--batch", "4", "--max-iter", "20", "--max-eval", "200", "--out", outs[method], "--quiet"])
        assert rc == 0, err
    a, b = load_npz(outs["lbfgs"]), load_npz(outs["torch-lbfgs-seedwise"])
    assert np.array_equal(a["evaluations"], b["evaluations"])
    assert np.allclose(a["theta"], b["theta"], atol=1e-10)


def test_solve_chunk_size_does_not_change_results(tmp_path, duck):
    res = []
    for chunk in ("1", "4"):
        out = tmp_path / f"c{chunk}.npz"
        rc, _, err = run(["solve", duck, "--batch", "4", "--max-iter", "40", "--chunk-size", chunk, "--out", out, "--quiet"])
        assert rc == 0, err
        res.append(load_npz(out))
    assert np.array_equal(res[0]["theta"], res[1]["theta"])
    assert np.array_equal(res[0]["evaluations"], res[1]["evaluations"])


def test_solve_rejects_unknown_method(tmp_path, duck):
    out = tmp_path / "x.npz"
    assert_one_error_line(*run(["solve", duck, "--method", "sgd", "--out", out]), r"invalid choice: 'sgd'")
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# the parser: light (no torch), every option explained, constants equal to the library's


def _parsers(parser):
    """``parser`` and every subparser below it."""
    import argparse

    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _parsers(sub)


def test_every_option_has_help():
    import argparse

    import fftorch.cli as cli

    missing = []
    for parser in _parsers(cli._build_parser()):
        parser.format_help()  # a stray % in a help text fails here
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            if isinstance(action, argparse._SubParsersAction):
                missing += [f"{parser.prog} {c.dest}" for c in action._choices_actions if not (c.help or "").strip()]
            if not (action.help or "").strip():
                missing.append(f"{parser.prog} {'/'.join(action.option_strings) or action.dest}")
    assert missing == []


def test_cli_constants_equal_the_librarys():
    """cli.py keeps its choice lists locally (the parser must not import torch); they must be the library's."""
    import dataclasses
    import importlib

    import fftorch.cli as cli
    from fftorch.experiments import figures, reproduce, study
    from fftorch.graph import GRAPH_KINDS
    from fftorch.init import INITS
    from fftorch.mesh import DOMAIN_SHAPES, EXTRA_SHAPES, SHAPES
    from fftorch.solvers.base import LBFGSOptions

    solve_module = importlib.import_module("fftorch.solvers.dispatch")
    assert cli.GRAPH_KINDS == tuple(GRAPH_KINDS)
    assert cli.INITS == tuple(INITS)
    assert cli.METHODS == tuple(solve_module.METHODS)  # the command offers every solver of the registry
    from fftorch.solvers.registry import SOLVERS

    assert cli.METHODS == tuple(SOLVERS)  # the order of the sweep's "unknown method" message
    assert cli.UNSEEDED == tuple(name for name, solver in SOLVERS.items() if not solver.seeded)
    assert cli.BACKENDS == tuple(solve_module.BACKENDS)
    assert cli.FORMATS == tuple(figures.FORMATS)
    assert cli.MAX_CROSSES == figures.MAX_CROSSES
    assert set(cli.DEFAULT_RUNS) < set(reproduce.RUNS)  # the sweep's default: the study's runs, no yardstick or start rows
    assert cli.STUDIES == tuple(study.STUDIES)
    assert cli.MODELS == tuple(SHAPES) + tuple(EXTRA_SHAPES) + tuple(DOMAIN_SHAPES)
    defaults = {f.name: f.default for f in dataclasses.fields(LBFGSOptions)}
    for name, value in vars(cli.LBFGS_DEFAULTS).items():
        assert defaults[name] == value, name
    for line_search in cli.LINE_SEARCHES:
        assert LBFGSOptions(line_search=line_search).line_search == line_search


LIGHT_PARSER = """
import sys
import fftorch.cli
fftorch.cli._build_parser()
print('torch' in sys.modules, 'numpy' in sys.modules)
print(' '.join(sorted(m for m in sys.modules if m.startswith('fftorch'))))
"""


def test_building_the_parser_imports_no_torch():
    proc = subprocess.run([sys.executable, "-c", LIGHT_PARSER], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    flags, modules = proc.stdout.splitlines()
    assert flags == "False False"
    assert set(modules.split()) <= {"fftorch", "fftorch.cli", "fftorch.data"}


MAIN_IN_SUBPROCESS = """
import sys
import fftorch.cli
try:
    code = fftorch.cli.main(sys.argv[2:])
except SystemExit as exc:  # --help, --version
    code = exc.code
with open(sys.argv[1], "w") as fh:
    fh.write(f"{code} {'torch' in sys.modules} {'numpy' in sys.modules}")
"""


@pytest.mark.parametrize(
    "argv, code",
    [
        ([], 2),
        (["--help"], 0),
        (["--version"], 0),
        *[([command, "--help"], 0) for command in ("solve", "sweep", "stats", "figure", "study", "reproduce", "mesh", "info", "native")],
        (["frobnicate"], 2),
        (["solve", "x.obj", "--batch", "0", "--out", "o.npz"], 2),
        (["solve", "x.obj", "--graph", "tree", "--out", "o.npz"], 2),
        (["solve", "x.obj", "--method", "dedicated", "--init", "zero", "--out", "o.npz"], 2),
        (["solve", "x.obj", "--out", "o.txt"], 2),
        (["solve", "duck", "--out", "o.npz"], 2),  # not a file nor a shipped model
        (["info", "duck"], 2),
        (["sweep", "x.obj"], 2),
        (["native", "compile"], 2),
    ],
)
def test_help_and_argument_errors_import_no_torch(tmp_path, argv, code):
    result = tmp_path / "result.txt"
    proc = subprocess.run([sys.executable, "-c", MAIN_IN_SUBPROCESS, str(result), *argv], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert result.read_text() == f"{code} False False", (proc.stdout, proc.stderr)
    if code == 2 and argv:
        assert proc.stderr.startswith("error: ") and len(proc.stderr.splitlines()) == 1, proc.stderr


def test_console_help_imports_no_torch(tmp_path):
    """``python -m fftorch --help`` as the user runs it: ``-X importtime`` lists no torch module."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "fftorch", "--help"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "usage: fftorch" in proc.stdout
    imported = [line.rsplit("|", 1)[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")]
    assert "fftorch.cli" in imported
    assert not [m for m in imported if m == "torch" or m.startswith("torch.") or m == "numpy"]


BAD_SWEEP_FOLDER = "nodir"  # a folder name that does not exist in the test's working folder


def _torch_free_error_cases():
    """``(argv, pattern of the one error line)``: argument errors that must answer before torch loads."""
    out = ["--out", "swept"]
    return [
        (["sweep", "duck_coarse", "--runs", "bogus:random", *out], r'invalid run "bogus:random": unknown method "bogus", expected one of dedicated, lbfgs'),
        (["sweep", "duck_coarse", "--runs", "dedicated,lbfgs:randon", *out], r'invalid run "lbfgs:randon": unknown start "randon"'),
        (["sweep", "duck_coarse", "--runs", "lbfgs", *out], r'invalid run "lbfgs": lbfgs needs a start'),
        (["sweep", "duck_coarse", "--runs", "dedicated:zero", *out], r'invalid run "dedicated:zero": dedicated takes no start'),
        (["sweep", "duck_coarse", "--runs", "lbfgs random", *out], r'invalid run "lbfgs random": expected METHOD\[:INIT\]'),
        (["sweep", "duck_coarse", "--runs", "lbfgs:random,", *out], r"--runs 'lbfgs:random,': expected a comma-separated list"),
        (["sweep", "duck_coarse", "--graphs", "primal,tree", *out], r'invalid graph "tree", expected primal or dual'),
        (["sweep", "duck", *out], r"duck: no such file, nor a shipped model \(did you mean duck_coarse or duck_fine\?\)"),
        (["sweep", "duck_coarse", "--device", "tpu", *out], r"invalid --device 'tpu': expected cpu, cuda or cuda:K"),
        (["sweep", "duck_coarse", "--out", "no/such/folder"], r"--out no/such/folder: folder .* does not exist"),
        (["stats", BAD_SWEEP_FOLDER], rf"^error: {BAD_SWEEP_FOLDER}: not a sweep folder \(no config.json\)$"),
        (["figure", BAD_SWEEP_FOLDER], rf"^error: {BAD_SWEEP_FOLDER}: not a sweep folder \(no config.json\)$"),
        (["reproduce", "--device", "tpu", "--out", "results"], r"invalid --device 'tpu'"),
        (["reproduce", "--device", "cuda:01", "--out", "results"], r"invalid --device 'cuda:01'"),
        (["study", "history", "--device", "gpu"], r"invalid --device 'gpu'"),
        (["solve", "duck_coarse", "--device", "tpu", "--out", "o.npz"], r"invalid --device 'tpu'"),
        (["info", "nofile.obj"], r"^error: nofile.obj: no such file$"),
        (["info", "folder.obj"], r"^error: folder.obj: is a directory, expected a mesh file$"),
        (["info", "bad.obj"], r"^error: bad.obj: face indices out of range"),
        (["info", "qqq"], r"^error: qqq: no such file, nor a shipped model \(shipped models: "),
    ]


@pytest.mark.parametrize("argv, pattern", _torch_free_error_cases(), ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_argument_errors_answer_without_torch(tmp_path, argv, pattern):
    """``python -X importtime -m fftorch ...`` as the user runs it: one ``error:`` line, exit 2, no
    torch module in the import log, and nothing written in the working folder."""
    (tmp_path / "folder.obj").mkdir()
    (tmp_path / "bad.obj").write_text(BAD_OBJ)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "fftorch", *argv], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    imported = [line.rsplit("|", 1)[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")]
    lines = [line for line in proc.stderr.splitlines() if not line.startswith("import time:")]
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert re.search(pattern, lines[0]), (pattern, lines[0])
    assert "fftorch.cli" in imported  # the log is there: it lists what was imported
    assert [m for m in imported if m == "torch" or m.startswith("torch.")] == []
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_torch_free_run_check_agrees_with_the_library():
    """The CLI's early check of a run text gives the library's own message, or lets the run through
    to the library's full parse (which also checks the parameters in brackets)."""
    import fftorch.cli as cli
    from fftorch.experiments.errors import SweepError
    from fftorch.experiments.runs import parse_run

    texts = [
        "dedicated", "lbfgs:random", "lbfgs[m=5]:front", "torch-lbfgs[stack=16]:random", "adam[lr=0.02]:zero",
        "bogus:random", "lbfgs:randon", "lbfgs", "dedicated:zero", "lbfgs random", "Lbfgs:random", "lbfgs[m=5:front",
        "lbfgs[q=1]:random", "lbfgs[m=0]:random", " lbfgs:random ", "smooth[mode=jacobi]:front", "torch-lbfgs-seedwise:random",
    ]
    for text in texts:
        try:
            parse_run(text)
            library = None
        except SweepError as exc:
            library = str(exc)
        try:
            cli._check_runs([text])
            ours = None
        except cli.CLIError as exc:
            ours = str(exc)
        if ours is not None:
            assert ours == library, text
        elif library is not None:
            assert "parameter" in library or "expects" in library or "must be" in library, (text, library)  # left to the library


@pytest.mark.parametrize("command", ["reproduce", "study"])
def test_reproduce_and_study_pass_the_backend(monkeypatch, tmp_path, command):
    """``--backend {auto,torch,native}`` (default auto) reaches ``reproduce(..., backend=)`` and
    ``run_study(..., backend=)``; another value is an argument error."""
    import fftorch.experiments.reproduce as reproduce_module
    import fftorch.experiments.study as study_module

    calls = []

    def record(*args, **kw):
        calls.append(kw["backend"])
        return tmp_path / "report.md"

    monkeypatch.setattr(reproduce_module, "reproduce", record)
    monkeypatch.setattr(study_module, "run_study", record)
    argv = ["reproduce"] if command == "reproduce" else ["study", "history"]
    argv += ["--out", tmp_path / "out", "--quiet"]
    assert run(argv) == (0, "", "")
    for backend in ("auto", "torch", "native"):
        assert run([*argv, "--backend", backend]) == (0, "", "")
    assert calls == ["auto", "auto", "torch", "native"]
    rc, out, err = run([*argv, "--backend", "c"])
    assert_one_error_line(rc, out, err, r"argument --backend: invalid choice: 'c'")
    assert calls == ["auto", "auto", "torch", "native"]


# --------------------------------------------------------------------------------------------
# output wording, mesh names, --init with dedicated, interrupts


SINGLE_TRIANGLE_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
WRONG_PLURAL = re.compile(r"(?<![\d.])1 (vertices|triangles|nodes|edges|cycles|holes|seeds)\b")


def test_counts_are_pluralised(tmp_mesh):
    """``1 triangle``, ``1 node``, ``0 holes``: on a single triangle, whose counts are known."""
    mesh = tmp_mesh("tri.obj", SINGLE_TRIANGLE_OBJ)
    rc, out, err = run(["info", mesh])
    assert (rc, err) == (0, "")
    assert not WRONG_PLURAL.search(out), out
    first, primal, dual = out.splitlines()
    assert "3 vertices, 1 triangle (" in first
    assert re.match(r"\s+primal: 3 nodes \(0 free\), 3 edges, 1 cycle, 0 holes$", primal), primal
    assert re.match(r"\s+dual: 1 node \(0 free\), 0 edges, 0 cycles, 0 holes$", dual), dual


def test_one_hole_and_one_seed(tmp_path):
    """The shipped ring has one hole (boundary loops counted here, minus the outer one)."""
    ring = model_path("ring_coarse")
    v, f = obj_arrays(ring)
    assert boundary_loops(f, len(v)) - 1 == 1
    rc, out, err = run(["info", ring])
    assert (rc, err) == (0, "")
    assert not WRONG_PLURAL.search(out), out
    assert out.count(", 1 hole\n") == 2
    rc, out, err = run(["solve", ring, "--method", "dedicated", "--graph", "dual", "--out", tmp_path / "r.npz"])
    assert (rc, err) == (0, "")
    assert not WRONG_PLURAL.search(out), out
    assert ", 1 hole\n" in out and ", 1 seed 0..0," in out


def test_init_with_dedicated_is_an_error(tmp_path, tmp_mesh):
    mesh = tmp_mesh("sq.obj", SQUARE_OBJ)
    before = sorted(os.listdir(tmp_path))
    for init in ("random", "zero"):
        rc, out, err = run(["solve", mesh, "--method", "dedicated", "--init", init, "--out", tmp_path / "o.npz"])
        assert_one_error_line(rc, out, err, r"^error: --init does not apply to --method dedicated$")
    assert sorted(os.listdir(tmp_path)) == before
    rc, _, err = run(["solve", mesh, "--method", "dedicated", "--quiet", "--out", tmp_path / "d.npz"])
    assert rc == 0, err
    assert str(load_npz(tmp_path / "d.npz")["init"]) == ""
    rc, _, err = run(["solve", mesh, "--init", "zero", "--quiet", "--out", tmp_path / "z.npz"])
    assert rc == 0, err
    assert str(load_npz(tmp_path / "z.npz")["init"]) == "zero"


def test_default_init_is_random(tmp_path, duck):
    """No --init is --init random (the same npz)."""
    args = ["solve", duck, "--batch", "2", "--max-iter", "5", "--quiet"]
    assert run([*args, "--out", tmp_path / "a.npz"])[0] == 0
    assert run([*args, "--init", "random", "--out", tmp_path / "b.npz"])[0] == 0
    a, b = load_npz(tmp_path / "a.npz"), load_npz(tmp_path / "b.npz")
    assert str(a["init"]) == "random"
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("command", ["solve", "info"])
def test_unknown_model_name_suggests_close_shipped_names(tmp_path, monkeypatch, command):
    if not MESHES_DIR.is_dir():
        pytest.skip(f"{MESHES_DIR} not found")
    shipped = sorted(p.stem for p in MESHES_DIR.glob("*.obj"))  # listed here, not by fftorch.data
    monkeypatch.chdir(tmp_path)
    extra = ["--out", "o.npz"] if command == "solve" else []
    rc, out, err = run([command, "duck", *extra])
    assert_one_error_line(rc, out, err, r"^error: duck: no such file")
    ducks = [n for n in shipped if n.startswith("duck_")]
    assert ducks and all(n in err for n in ducks)
    assert not [n for n in shipped if n not in ducks and n in err]
    rc, out, err = run([command, "qqq", *extra])  # nothing close: every shipped name
    assert_one_error_line(rc, out, err, r"^error: qqq: no such file")
    assert all(n in err for n in shipped)
    assert os.listdir(tmp_path) == []


RESUME_WORDS = re.compile(r"rows|resume")


@pytest.mark.parametrize(
    "argv, resumable",
    [
        (["solve", "x.obj", "--out", "o.npz"], False),
        (["info", "x.obj"], False),
        (["stats", "d"], False),
        (["sweep", "x.obj", "--out", "d"], True),
        (["reproduce"], True),
        (["study", "history"], True),
    ],
)
def test_interrupt_message_depends_on_the_command(monkeypatch, argv, resumable):
    import fftorch.cli as cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, f"_cmd_{argv[0]}", interrupted)
    rc, out, err = run(argv)
    assert (rc, out) == (130, "")
    assert err.startswith("error: interrupted") and len(err.splitlines()) == 1, err
    assert bool(RESUME_WORDS.search(err)) == resumable, err


# --------------------------------------------------------------------------------------------
# fftorch native {build,status}


@pytest.fixture
def native(monkeypatch):
    from fftorch.solvers import native as module

    def no_build(force=False):
        raise AssertionError("status must not build")

    monkeypatch.setattr(module, "build", no_build, raising=False)
    return module


def test_native_status_prints_each_field(monkeypatch, native):
    fake = {"built": False, "path": "/cache/libfftorch.so", "reason": "no C compiler found"}
    monkeypatch.setattr(native, "status", lambda: dict(fake), raising=False)
    rc, out, err = run(["native", "status"])
    assert (rc, err) == (0, "")
    assert out.splitlines() == [f"{k}: {v}" for k, v in fake.items()]


def test_native_build_prints_the_library(monkeypatch, native):
    calls = []

    def build(force=False):
        calls.append(force)
        return Path("/cache/libfftorch.so")

    monkeypatch.setattr(native, "build", build)
    assert run(["native", "build"]) == (0, "built /cache/libfftorch.so\n", "")
    assert run(["native", "build", "--force"])[0] == 0
    assert calls == [False, True]


def test_native_build_failure_is_exit_2_with_the_compilers_message(monkeypatch, native):
    def build(force=False):
        raise RuntimeError("gcc: error: unrecognized command-line option '-mfoo'")

    monkeypatch.setattr(native, "build", build)
    rc, out, err = run(["native", "build"])
    assert (rc, out) == (2, "")
    assert err.startswith("error: native backend build failed: ") and "gcc: error: unrecognized" in err


RECORDING_CC = """#!/bin/sh
echo "$@" >> "{log}"
exit 1
"""


def _native_env(tmp_path, cc):
    """The environment of a fresh process with an empty native cache and ``CC`` set to ``cc``."""
    env = {k: v for k, v in os.environ.items() if k != "FFTORCH_NATIVE"}
    env["FFTORCH_CACHE"] = str(tmp_path / "cache")
    env["CC"] = cc
    return env


def _recording_cc(tmp_path):
    """A stand-in C compiler that records each call in ``cc-calls.txt`` and fails: ``(path, log)``."""
    log = tmp_path / "cc-calls.txt"
    cc = tmp_path / "record-cc"
    cc.write_text(RECORDING_CC.format(log=log))
    cc.chmod(0o755)
    return cc, log


@pytest.mark.parametrize("compiler", ["recording", "missing"])
def test_native_status_never_compiles(tmp_path, compiler):
    """The real ``fftorch native status`` in a fresh process (no library loaded by another test),
    with an empty cache: it reports "not built" and never calls the compiler, whether one is
    there (a stand-in that records its calls) or not."""
    cc, log = _recording_cc(tmp_path)
    env = _native_env(tmp_path, str(cc) if compiler == "recording" else str(tmp_path / "no-such-cc"))
    proc = subprocess.run([sys.executable, "-m", "fftorch", "native", "status"], capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert (proc.returncode, proc.stderr) == (0, ""), proc.stderr
    fields = dict(line.split(": ", 1) for line in proc.stdout.splitlines())
    assert (fields["available"], fields["built"], fields["path"]) == ("False", "False", "-")
    assert fields["cache"] == env["FFTORCH_CACHE"]
    assert "not built" in fields["reason"]
    if compiler == "recording":
        assert fields["compiler"] == str(cc)
    else:
        assert fields["compiler"] == "-" and "no C compiler" in fields["reason"]
    assert not log.exists()  # the compiler was never called
    cache = Path(env["FFTORCH_CACHE"])
    assert not cache.exists() or list(cache.iterdir()) == []


@pytest.mark.parametrize("compiler", ["missing", "failing"])
def test_auto_backend_fallback_says_what_to_do(tmp_path, duck, compiler):
    """``--backend auto`` that cannot build the native library solves on the torch path and says so
    in one line: install a compiler first when there is none, else build."""
    cc, log = _recording_cc(tmp_path)
    env = _native_env(tmp_path, str(cc) if compiler == "failing" else str(tmp_path / "no-such-cc"))
    argv = ["solve", str(duck), "--batch", "2", "--max-iter", "3", "--quiet", "--out", "o.npz"]
    proc = subprocess.run([sys.executable, "-m", "fftorch", *argv], capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    note = [line for line in proc.stderr.splitlines() if line.startswith("fftorch: native backend unavailable")]
    assert len(note) == 1, proc.stderr
    assert "using the torch path" in note[0] and note[0].endswith("run `fftorch native build`")
    if compiler == "missing":
        assert "no C compiler" in note[0] and "install a C compiler (gcc) and run `fftorch native build`" in note[0]
        assert not log.exists()
    else:
        assert "install a C compiler" not in note[0]
        assert log.exists()  # the build was tried, and failed
    assert load_npz(tmp_path / "o.npz")["theta"].shape[0] == 2  # solved all the same
