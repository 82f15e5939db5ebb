"""Sweeps under torchrun (gloo on the CPU): the same rows as one process, resume after a rank is
killed with another number of ranks, and errors for mismatched ranks or a foreign folder."""

import os
import signal
import socket
import subprocess
import sys
import time
from itertools import product
from pathlib import Path

import pytest

from fftorch.experiments import distributed as D
from fftorch.experiments import sweep as S

from _meshes import annulus, disk

ROOT = Path(__file__).resolve().parents[1]


def _strip(rows):
    return [tuple((k, r[k]) for k in S.COLUMNS if k != "seconds") for r in rows]


def _write(tmp_path, name, m):
    p = tmp_path / name
    lines = [f"v {x!r} {y!r} 0" for x, y in m.vertices[:, :2].tolist()] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in m.faces.tolist()]
    p.write_text("\n".join(lines) + "\n")
    return str(p)


def _torchrun(nproc, *args, **kw):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}", "-m", "fftorch", "sweep", *args]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _local(*args):
    return subprocess.run([sys.executable, "-m", "fftorch", "sweep", *args], cwd=ROOT, capture_output=True, text=True, timeout=600)


def test_assign_is_a_balanced_partition():
    costs = [5.0, 9.0, 1.0, 9.0, 3.0, 3.0, 7.0]
    parts = D.assign(costs, 3)
    assert sorted(k for p in parts for k in p) == list(range(len(costs)))
    assert parts == D.assign(costs, 3)  # deterministic
    # LPT by hand: 9 (#1) -> r0, 9 (#3) -> r1, 7 (#6) -> r2, 5 (#0) -> r2, 3 (#4) -> r0, 3 (#5) -> r1,
    # 1 (#2) -> r0 (all at 12: lowest rank)
    assert parts == [[1, 2, 4], [3, 5], [0, 6]]
    loads = [sum(costs[k] for k in p) for p in parts]
    # LPT bound against the best split found by brute force
    best = min(max(sum(c for c, r in zip(costs, who) if r == q) for q in range(3)) for who in product(range(3), repeat=len(costs)))
    assert max(loads) <= (4 / 3 - 1 / 9) * best + 1e-9
    assert D.assign([1.0, 1.0], 4) == [[0], [1], [], []]


def test_unit_costs(tmp_path):
    path = _write(tmp_path, "ann.obj", annulus(6))
    cfg = S.SweepConfig(meshes=[path], runs=["dedicated", "lbfgs:random"], seeds=3)
    units = S.plan(cfg)
    costs = D.unit_costs(cfg, units)
    m = annulus(6)
    assert costs == [m.n_vertices * 1, m.n_vertices * 3, m.n_faces * 1, m.n_faces * 3]


@pytest.mark.slow  # about 45 s: runs in CI's `-m slow` step
def test_two_ranks_equal_one_process(tmp_path):
    meshes = [_write(tmp_path, "ann.obj", annulus(6)), _write(tmp_path, "dsk.obj", disk(5))]
    args = [*meshes, "--runs", "dedicated,lbfgs:random,lbfgs:zero,torch-lbfgs[stack=2]:random", "--seeds", "5", "--batch", "2", "--backend", "torch", "--quiet"]
    one = _local(*args, "--out", str(tmp_path / "one"))
    assert one.returncode == 0, one.stderr
    two = _torchrun(2, *args, "--out", str(tmp_path / "two"))
    _, err = two.communicate(timeout=600)
    assert two.returncode == 0, err
    assert _strip(S.read_rows(tmp_path / "two")) == _strip(S.read_rows(tmp_path / "one"))
    assert sorted(p.name for p in (tmp_path / "two").glob("runs*.csv")) == ["runs.csv"]
    assert sorted(p.name for p in (tmp_path / "two" / "fields").iterdir()) == sorted(p.name for p in (tmp_path / "one" / "fields").iterdir())
    rows = S.read_rows(tmp_path / "two")
    assert {r["backend"] for r in rows if r["method"] == "lbfgs"} == {"torch"} and {r["backend"] for r in rows if r["method"] != "lbfgs"} == {""}
    rec = S.load_config(tmp_path / "two")
    assert rec["invocations"][-1]["world_size"] == 2 and rec["invocations"][-1]["backend"] == "gloo"
    assert rec["invocations"][-1]["lbfgs_backend"] == "torch"


def _children(pid):
    out = []
    try:
        kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return out
    for k in map(int, kids):
        out.append(k)
        out += _children(k)
    return out


@pytest.mark.slow  # about 45 s: runs in CI's `-m slow` step
def test_kill_a_rank_then_resume_with_other_counts(tmp_path):
    mesh = _write(tmp_path, "big.obj", disk(10))
    args = [mesh, "--runs", "dedicated,lbfgs:random", "--seeds", "20", "--batch", "1", "--quiet"]
    ref = _local(*args, "--out", str(tmp_path / "ref"))
    assert ref.returncode == 0, ref.stderr
    rows_ref = S.read_rows(tmp_path / "ref")

    out = tmp_path / "out"
    job = _torchrun(2, *args, "--out", str(out))
    deadline = time.time() + 180
    victim = None
    while time.time() < deadline and victim is None:
        for r in (0, 1):
            f = out / f"runs.part-rank{r}.csv"
            if f.exists() and f.read_text().count("\n") - 1 >= 4:
                workers = [p for p in _children(job.pid) if b"fftorch" in Path(f"/proc/{p}/cmdline").read_bytes()]
                victim = workers[-1] if workers else None
                break
        time.sleep(0.01)
    assert victim is not None, "no rank wrote rows in time"
    os.kill(victim, signal.SIGKILL)
    job.communicate(timeout=120)
    assert job.returncode != 0
    done = len({(r["graph"], r["method"], r["seed"]) for p in out.glob("runs*.csv") for r in S.read_rows(p)})
    assert 0 < done < len(rows_ref), "the sweep must be cut mid-way"

    # resume with three ranks, then check; a fourth run in one process finds nothing to do
    again = _torchrun(3, *args, "--out", str(out))
    _, err = again.communicate(timeout=600)
    assert again.returncode == 0, err
    assert _strip(S.read_rows(out)) == _strip(rows_ref)
    last = _local(*args[:-1], "--out", str(out))
    assert last.returncode == 0 and last.stdout.startswith("0 new rows"), last.stdout + last.stderr
    assert _strip(S.read_rows(out)) == _strip(rows_ref)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ranks_with_different_configurations_stop(tmp_path):
    mesh = _write(tmp_path, "ann.obj", annulus(6))
    env = dict(os.environ, WORLD_SIZE="2", MASTER_ADDR="127.0.0.1", MASTER_PORT=str(_free_port()), FFTORCH_DIST_TIMEOUT="60")
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "fftorch", "sweep", mesh, "--seeds", str(4 + rank), "--out", str(tmp_path / "o")],
            cwd=ROOT,
            env=dict(env, RANK=str(rank), LOCAL_RANK=str(rank)),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for rank in (0, 1)
    ]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 2
        assert err.strip() == "error: ranks 1 have a different sweep configuration from rank 0 (check their arguments and mesh files)"
    assert not (tmp_path / "o").exists()


def test_foreign_folder_is_refused_on_every_rank(tmp_path):
    mesh = _write(tmp_path, "ann.obj", annulus(6))
    first = _local(mesh, "--runs", "dedicated", "--seeds", "2", "--out", str(tmp_path / "o"), "--quiet")
    assert first.returncode == 0, first.stderr
    before = (tmp_path / "o" / "runs.csv").read_bytes()
    job = _torchrun(2, mesh, "--runs", "dedicated", "--seeds", "3", "--out", str(tmp_path / "o"))
    _, err = job.communicate(timeout=300)
    assert job.returncode != 0
    assert err.count("error: ") == 2 and "holds a sweep with a different configuration (seeds differ)" in err
    assert "Traceback" not in "\n".join(line for line in err.splitlines() if line.startswith("error"))
    assert (tmp_path / "o" / "runs.csv").read_bytes() == before
