"""The native C backend (fftorch.solvers.native): the algorithm of fftorch.lbfgs on the frame-field energy.

The two paths run the same algorithm with different rounding (summation order, a polynomial
sin/cos), so short runs agree to 1e-10 with the same evaluation counts and statuses, and full runs
agree on the topology; the native path itself is bitwise reproducible whatever the batch and the
thread count. The library is built explicitly (or by the first native solve), never by a
description: the tests of that use private ``FFTORCH_CACHE`` folders.

Core tests use the shipped models; the meshes of ``../shared`` add a layer where present.
"""

import ctypes
import functools
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import fftorch
from fftorch.data import model_path
from fftorch.solvers import base
from fftorch.solvers import native as _native
from fftorch.solvers.base import STATUS, LBFGSOptions
from fftorch.solvers.native import library
from fftorch.solvers.objective import field_objective
from fftorch.solvers.dispatch import solve
from _meshes import SHARED_MESHES, shared_files


def _build_once() -> str:
    """Build the library in the user's cache once (as `fftorch native build` does): "" or why not."""
    try:
        _native.build()
        return ""
    except RuntimeError as exc:
        return str(exc).splitlines()[0]


BUILD_ERROR = _build_once()
pytestmark = pytest.mark.skipif(BUILD_ERROR != "", reason=f"native backend cannot be built: {BUILD_ERROR}")


SHARED_NAMES = ("duck", "rocker_arm_profile")


@functools.lru_cache(maxsize=None)
def graph(name, kind):
    if name in SHARED_NAMES:  # ../shared meshes: the extra layer (parametrised only where present)
        path = SHARED_MESHES / f"{name}.obj"
    else:
        path = model_path(name)
    return fftorch.build_graph(fftorch.load_mesh(path), kind)


@pytest.fixture
def fresh(monkeypatch, tmp_path):
    """An empty private cache and a process that has loaded no library (the loaded one comes back after)."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("FFTORCH_CACHE", str(cache))
    monkeypatch.delenv("FFTORCH_NATIVE", raising=False)
    monkeypatch.setattr(library, "_state", {})
    return cache


def no_compiler(monkeypatch, tmp_path):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))


def forbid_compiling(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError(f"a compiler ran: {args}")

    monkeypatch.setattr(library.subprocess, "run", refuse)


def problem(name, kind, seeds):
    g = graph(name, kind)
    objective, to_full = field_objective(g)
    x0 = fftorch.initial_field(g, "random", seeds)[:, g.free_index]
    return g, objective, to_full, x0


def assert_bitwise(a, b):
    for field in ("x", "fun", "grad_norm", "nit", "nfev", "status"):
        assert torch.equal(getattr(a, field), getattr(b, field)), field


def assert_same_counters(ours, ref):
    assert ours.nit.tolist() == ref.nit.tolist()
    assert ours.nfev.tolist() == ref.nfev.tolist()
    assert ours.status.tolist() == ref.status.tolist()


def energy_exact(g, x_free):
    """Energy and free gradient of one field at 30 significant digits (mpmath; torch depends on
    it), rounded to float64: an independent reference where float64 angle differences round."""
    import mpmath

    mpmath.mp.dps = 30
    theta = g.boundary_angle.numpy().copy()
    free = g.free_index.numpy()
    theta[free] = x_free.numpy()
    t = [mpmath.mpf(float(v)) for v in theta]  # exact: every float64 is an mpf
    i, j = g.edge_index.numpy()
    f = mpmath.mpf(0)
    grad = [mpmath.mpf(0)] * g.n_nodes
    for a, b in zip(i.tolist(), j.tolist()):
        d = 4 * (t[a] - t[b])
        f += 2 * (1 - mpmath.cos(d))
        term = 8 * mpmath.sin(d)
        grad[a] += term
        grad[b] -= term
    return float(f), np.array([float(grad[k]) for k in free])


MESH_KINDS = [("duck_coarse", "primal"), ("duck_coarse", "dual"), ("rocker_coarse", "primal"), ("rocker_coarse", "dual")]
#: the ../shared layer: its duck and rocker profile, both graphs, where that folder is present (else none)
SHARED_KINDS = [(p.stem, k) for p in shared_files((".obj",)) if p.stem in SHARED_NAMES for k in ("primal", "dual")]


@pytest.mark.parametrize("name,kind", MESH_KINDS)
def test_energy_matches_torch(name, kind):
    g, objective, _, x = problem(name, kind, range(4))
    x = x.clone()
    x[2, 5] = 3e7  # a huge angle takes the libm path (checked against a 30-digit reference below)
    f_ref, g_ref = objective(x)
    f, grad = _native.energy_and_grad_free(g, x)
    assert f.dtype == torch.float64 and grad.dtype == torch.float64
    rows = [0, 1, 3]
    assert ((f - f_ref).abs() / f_ref)[rows].max() < 2e-15
    assert ((grad - g_ref).abs().amax(1) / g_ref.abs().amax(1))[rows].max() < 2e-15
    # at 3e7 the torch path's float64 angle difference is rounded (ulp 4e-9): exact reference
    f_ld, g_ld = energy_exact(g, x[2])
    assert abs(float(f[2]) - f_ld) / f_ld < 1e-14
    assert np.abs(grad[2].numpy() - g_ld).max() / np.abs(g_ld).max() < 1e-14
    f32, g32 = _native.energy_and_grad_free(g, x[:2].float())
    assert g32.dtype == torch.float32
    assert ((f32 - f_ref[:2]).abs() / f_ref[:2]).max() < 1e-6
    assert ((g32.double() - g_ref[:2]).abs().amax(1) / g_ref[:2].abs().amax(1)).max() < 1e-6
    x[3, 0] = float("nan")
    f, grad = _native.energy_and_grad_free(g, x)
    assert torch.isnan(f[3]) and torch.isfinite(f[:3]).all()


@pytest.mark.parametrize("name,kind,iterations,seeds", [(n, k, 30 if n.startswith("duck") else 20, 8 if n.startswith("duck") else 4) for n, k in MESH_KINDS + SHARED_KINDS])
def test_short_runs_follow_torch_path(name, kind, iterations, seeds):
    """Same iterations, evaluations and statuses as fftorch.lbfgs, iterates within 1e-10."""
    g, objective, _, x0 = problem(name, kind, range(seeds))
    options = LBFGSOptions(max_iter=iterations, max_eval=10 * iterations)
    ours = _native.lbfgs_field(g, x0, options)
    ref = fftorch.lbfgs(objective, x0, options)
    assert_same_counters(ours, ref)
    assert (ours.nit == iterations).all()
    assert (ours.x - ref.x).abs().max() < 1e-10
    assert ((ours.fun - ref.fun).abs() / ref.fun).max() < 1e-10
    assert torch.allclose(ours.grad_norm, ref.grad_norm, rtol=1e-8, atol=0)


@pytest.mark.parametrize("lr", [3.0, 0.03])
def test_line_search_branches_follow_torch_path(lr):
    """lr 3: most steps zoom; lr 0.03: most steps extrapolate (cubic steps, bracketing)."""
    g, objective, _, x0 = problem("duck_coarse", "primal", range(6))
    options = LBFGSOptions(max_iter=20, max_eval=400, lr=lr)
    ours = _native.lbfgs_field(g, x0, options)
    ref = fftorch.lbfgs(objective, x0, options)
    assert_same_counters(ours, ref)
    assert (ours.nfev > 1.5 * ours.nit).all()  # the line search really took several trials
    assert (ours.x - ref.x).abs().max() < 1e-8


def full_run_disagreements(name, kind, seeds):
    """Default options to the end on both paths: (seeds with another topology, seeds with an
    energy off by more than 1e-6, total iterations native, total iterations torch)."""
    g, objective, to_full, x0 = problem(name, kind, range(seeds))
    ours = _native.lbfgs_field(g, x0)
    ref = fftorch.lbfgs(objective, x0)
    assert ours.converged.all() and ref.converged.all()
    t_ours, t_ref = to_full(ours.x), to_full(ref.x)
    same = fftorch.singularities(t_ours, g).count == fftorch.singularities(t_ref, g).count
    same &= (fftorch.twist(t_ours, g) == fftorch.twist(t_ref, g)).all(1)
    close = ((ours.fun - ref.fun).abs() / ref.fun) < 1e-6
    return int((~same).sum()), int((~close).sum()), int(ours.nit.sum()), int(ref.nit.sum())


@pytest.mark.parametrize("seeds", [4, pytest.param(16, marks=pytest.mark.slow)])
def test_full_runs_same_topology(seeds):
    """Rounding differences grow over hundreds of iterations (about tenfold every ten), so a rare
    seed ends in a neighbouring minimum; over duck and rocker, both graphs, at most one seed in
    eight may (`scripts/bench_lbfgs.py --section agreement`: 127 of 128 agree), and the total
    iteration count moves by under 5%."""
    results = [full_run_disagreements(name, kind, seeds) for name, kind in MESH_KINDS]
    total = seeds * len(MESH_KINDS)
    assert sum(r[0] for r in results) <= total // 8, results
    assert sum(r[1] for r in results) <= total // 8, results
    assert abs(sum(r[2] for r in results) / sum(r[3] for r in results) - 1) < 0.05, results


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_seed_alone_equals_seed_in_batch(kind):
    g, _, _, x0 = problem("rocker_coarse", kind, range(8))
    batch = _native.lbfgs_field(g, x0)
    assert batch.converged.all() and len(set(batch.nit.tolist())) > 1
    for k in (0, 3, 7):
        alone = _native.lbfgs_field(g, x0[k : k + 1])
        for field in ("x", "fun", "grad_norm", "nit", "nfev", "status"):
            assert torch.equal(getattr(alone, field), getattr(batch, field)[k : k + 1]), (k, field)
    perm = torch.tensor([5, 2, 7, 0, 4, 1, 6, 3])
    shuffled = _native.lbfgs_field(g, x0[perm])
    for field in ("x", "fun", "nit", "nfev", "status"):
        assert torch.equal(getattr(shuffled, field), getattr(batch, field)[perm]), field


def test_thread_count_does_not_change_results():
    g, _, _, x0 = problem("rocker_coarse", "dual", range(6))
    one = _native.lbfgs_field(g, x0, threads=1)
    assert_bitwise(one, _native.lbfgs_field(g, x0, threads=2))
    assert_bitwise(one, _native.lbfgs_field(g, x0, threads=5))  # more threads than cores


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_solve_native_keeps_the_boundary(kind):
    g = graph("duck_coarse", kind)
    r = solve(g, "lbfgs", "random", range(4), backend="native")
    boundary = g.boundary
    assert torch.equal(r.theta[:, boundary], g.boundary_angle[boundary].expand(4, -1))
    x0 = fftorch.initial_field(g, "random", range(4))
    assert not torch.equal(r.theta[:, ~boundary], x0[:, ~boundary])
    assert r.converged.all()
    assert torch.allclose(r.energy, fftorch.energy(r.theta, g))
    assert r.theta.dtype == torch.float64 and r.iterations.dtype == torch.int64


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_no_line_search_follows_torch_path(kind):
    g, objective, _, x0 = problem("duck_coarse", kind, range(3))
    options = LBFGSOptions(max_iter=15, line_search="none", lr=0.01)
    ours = _native.lbfgs_field(g, x0, options)
    ref = fftorch.lbfgs(objective, x0, options)
    assert_same_counters(ours, ref)
    assert ours.status_names() == ["max_iter"] * 3 and ours.nfev.tolist() == [15] * 3  # no evaluation counted on the last one
    assert (ours.x - ref.x).abs().max() < 1e-10
    fun, grad = _native.energy_and_grad_free(g, ours.x)  # fun/grad belong to the final x
    assert torch.equal(ours.fun, fun) and torch.equal(ours.grad_norm, grad.abs().amax(1))


@pytest.mark.parametrize(
    "options,expected",
    [
        (LBFGSOptions(max_iter=4, max_eval=100), "max_iter"),
        (LBFGSOptions(max_iter=100, max_eval=7), "max_eval"),
        (LBFGSOptions(max_eval=1), "max_eval"),  # the first line search has no evaluation left
        (LBFGSOptions(max_iter=3), "max_eval"),  # max_eval = 3 * 5 // 4 = 3
        (LBFGSOptions(tolerance_grad=1e3), "converged_grad"),  # optimal at the start
        (LBFGSOptions(tolerance_change=1e-2), "converged_change"),
        (LBFGSOptions(max_iter=12, history_size=3), "max_eval"),
    ],
)
def test_limits_and_statuses(options, expected):
    g, objective, _, x0 = problem("duck_coarse", "dual", range(4))
    ours = _native.lbfgs_field(g, x0, options)
    ref = fftorch.lbfgs(objective, x0, options)
    assert_same_counters(ours, ref)
    assert ours.status_names() == [expected] * 4
    if ours.nit.max() <= 30:  # longer runs drift apart by rounding (test_full_runs_same_topology)
        assert (ours.x - ref.x).abs().max() < 1e-10
    if expected == "converged_grad":
        assert ours.nit.tolist() == [0] * 4 and ours.nfev.tolist() == [1] * 4 and torch.equal(ours.x, x0)
    if expected == "max_iter":
        assert ours.nit.tolist() == [options.max_iter] * 4
    if expected == "max_eval":
        assert (ours.nfev >= options.eval_limit).all()


def test_history_zero_is_gradient_descent():
    options = LBFGSOptions(history_size=0, max_iter=20, max_eval=200)
    g, objective, _, x0 = problem("duck_coarse", "primal", range(3))
    ours = _native.lbfgs_field(g, x0, options)
    ref = fftorch.lbfgs(objective, x0, options)
    assert_same_counters(ours, ref)
    assert (ours.x - ref.x).abs().max() < 1e-10


def test_non_finite_start_is_reported_per_seed():
    g, objective, _, x0 = problem("duck_coarse", "primal", range(3))
    x0 = x0.clone()
    x0[1, 10] = float("nan")
    ours = _native.lbfgs_field(g, x0, LBFGSOptions(max_iter=20))
    ref = fftorch.lbfgs(objective, x0, LBFGSOptions(max_iter=20))
    assert STATUS[ours.status[1]] == "non_finite" and ours.nit[1] == 0 and ours.nfev[1] == 1
    assert torch.isnan(ours.fun[1]) and torch.isnan(ours.grad_norm[1]) and torch.isnan(ref.grad_norm[1])
    assert_same_counters(ours, ref)
    alone = _native.lbfgs_field(g, x0[2:], LBFGSOptions(max_iter=20))
    assert torch.equal(alone.x, ours.x[2:])


def test_float32_fields():
    """float32 fields: the native path sums energies and gradients in double (more accurate than
    the float32 torch path, so it does not follow it step for step; see the module docstring)."""
    g64 = graph("duck_coarse", "primal")
    g = g64.to(dtype=torch.float32)
    objective, to_full = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(4))[:, g.free_index]
    res = _native.lbfgs_field(g, x0, LBFGSOptions(tolerance_change=1e-6))
    assert res.x.dtype == torch.float32 and res.fun.dtype == torch.float64
    assert res.converged.all()
    e0, _ = objective(x0)
    assert (res.fun < e0.double()).all()
    f, _ = _native.energy_and_grad_free(g, res.x)
    assert torch.equal(f, res.fun)
    theta = to_full(res.x)
    assert torch.equal(theta[:, g.boundary], g.boundary_angle[g.boundary].expand(4, -1))
    short = _native.lbfgs_field(g, x0[:1], LBFGSOptions(max_iter=5, max_eval=50))
    ref = fftorch.lbfgs(objective, x0[:1], LBFGSOptions(max_iter=5, max_eval=50))
    assert short.nit.tolist() == ref.nit.tolist() == [5]
    assert (short.x - ref.x).abs().max() < 1e-4


def test_progress_bar_does_not_change_results(capsys):
    g, _, _, x0 = problem("duck_coarse", "dual", range(3))
    plain = _native.lbfgs_field(g, x0, LBFGSOptions(max_iter=30))
    shown = _native.lbfgs_field(g, x0, LBFGSOptions(max_iter=30), progress=True)
    assert_bitwise(plain, shown)


def test_input_errors():
    g, _, _, x0 = problem("duck_coarse", "dual", range(2))
    with pytest.raises(ValueError, match=rf"x must be \[B, n_free\] with n_free={g.n_free}, got \[2, 5\]"):
        _native.lbfgs_field(g, x0[:, :5])
    with pytest.raises(ValueError, match="float64 or float32"):
        _native.lbfgs_field(g, x0.to(torch.float16))
    with pytest.raises(ValueError, match="at least one seed"):
        _native.lbfgs_field(g, x0[:0])
    with pytest.raises(ValueError, match="threads must be a positive int"):
        _native.lbfgs_field(g, x0, threads=0)


def test_solve_backends():
    g = graph("duck_coarse", "dual")
    options = LBFGSOptions(max_iter=25, max_eval=250)
    nat = solve(g, "lbfgs", "random", range(3), options, backend="native")
    tor = solve(g, "lbfgs", "random", range(3), options, backend="torch")
    auto = solve(g, "lbfgs", "random", range(3), options)
    assert torch.equal(auto.theta, nat.theta)  # auto picks native on the CPU
    assert nat.status == tor.status and torch.equal(nat.evaluations, tor.evaluations)
    assert (nat.theta - tor.theta).abs().max() < 1e-10
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    objective, _ = field_objective(g)
    assert torch.equal(tor.theta[:, g.free_index], fftorch.lbfgs(objective, x0, options).x)  # torch is fftorch.lbfgs
    assert torch.equal(solve(g, "lbfgs", "random", range(3), options, backend="native", threads=1).theta, nat.theta)
    with pytest.raises(ValueError, match='Invalid backend "gpu"'):
        solve(g, backend="gpu")
    with pytest.raises(ValueError, match='backend "native" runs method "lbfgs" only'):
        solve(g, "dedicated", backend="native")
    with pytest.raises(ValueError, match='backend "native" supports float64 and float32'):
        solve(g.to(dtype=torch.float16), "lbfgs", "random", [0], backend="native")


def test_solve_falls_back_when_unavailable(monkeypatch, tmp_path, fresh, capsys):
    """No compiler and an empty cache: "native" says why, "auto" is the torch path and says so once."""
    g = graph("duck_coarse", "dual")
    options = LBFGSOptions(max_iter=10, max_eval=100)
    no_compiler(monkeypatch, tmp_path)
    assert not _native.available() and "no C compiler" in _native.unavailable_reason()
    with pytest.raises(ValueError, match='backend "native" is not available: .*no C compiler'):
        solve(g, "lbfgs", "random", [0], options, backend="native")
    with pytest.raises(RuntimeError, match="no C compiler"):
        _native.lbfgs_field(g, fftorch.initial_field(g, "random", [0])[:, g.free_index])
    auto = solve(g, "lbfgs", "random", range(2), options)
    torch_path = solve(g, "lbfgs", "random", range(2), options, backend="torch")
    assert torch.equal(auto.theta, torch_path.theta)
    capsys.readouterr()
    assert [_native.auto_backend(g, torch.float64) for _ in range(3)] == ["torch"] * 3
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) <= 1  # once per process: solve's "auto" above may already have said it
    assert all(line.startswith("fftorch: native backend unavailable (no C compiler") and "torch path" in line for line in lines)
    assert not fresh.exists()  # nothing was built, nothing written


def test_auto_backend_fallback_message(monkeypatch, tmp_path, fresh, capsys):
    g = graph("duck_coarse", "primal")
    no_compiler(monkeypatch, tmp_path)
    assert _native.auto_backend(g, torch.float64) == "torch"
    assert _native.auto_backend(g, torch.float32) == "torch"
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "native backend unavailable" in err and "fftorch native build" in err
    # where the native backend does not apply, or is turned off, the torch path is chosen silently
    monkeypatch.setattr(library, "_state", {})
    assert _native.auto_backend(g, torch.float16) == "torch"
    assert _native.auto_backend(g.to(dtype=torch.float16), torch.float16) == "torch"
    monkeypatch.setenv("FFTORCH_NATIVE", "0")
    assert _native.auto_backend(g, torch.float64) == "torch"
    assert capsys.readouterr().err == ""


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graph_uses_torch():
    g = graph("duck_coarse", "dual").to("cuda")
    with pytest.raises(ValueError, match='backend "native" runs on the CPU'):
        solve(g, "lbfgs", "random", [0], backend="native")
    r = solve(g, "lbfgs", "random", [0], LBFGSOptions(max_iter=5))
    assert r.theta.device.type == "cuda"
    assert _native.auto_backend(g, torch.float64) == "torch"


def test_unavailable_reasons(monkeypatch, tmp_path, fresh):
    forbid_compiling(monkeypatch)
    monkeypatch.setenv("FFTORCH_NATIVE", "0")
    assert not _native.available() and "disabled" in _native.unavailable_reason()
    st = _native.status()
    assert st["disabled"] and not st["available"] and "disabled" in st["reason"]
    with pytest.raises(RuntimeError, match="disabled"):
        _native.ensure_built()
    monkeypatch.delenv("FFTORCH_NATIVE")
    no_compiler(monkeypatch, tmp_path)
    assert not _native.available() and "no C compiler" in _native.unavailable_reason()
    st = _native.status()
    assert not st["built"] and st["compiler"] is None and st["path"] is None and "no C compiler" in st["reason"]
    with pytest.raises(RuntimeError, match="no C compiler"):
        _native.ensure_built()
    with pytest.raises(RuntimeError, match="no C compiler"):
        _native.build()
    assert not fresh.exists()


def test_descriptions_never_compile(monkeypatch, fresh):
    """available(), status(), library_path() and unavailable_reason() only look; build() builds."""
    real_run = library.subprocess.run
    forbid_compiling(monkeypatch)
    assert not _native.available()
    assert "not built" in _native.unavailable_reason() and "fftorch native build" in _native.unavailable_reason()
    st = _native.status()
    assert (st["available"], st["built"], st["path"], st["flags"]) == (False, False, None, None)
    assert st["compiler"] is not None and st["cache"] == str(fresh)
    with pytest.raises(RuntimeError, match="not built"):
        _native.library_path()
    assert not fresh.exists() or list(fresh.iterdir()) == []
    monkeypatch.setattr(library.subprocess, "run", real_run)
    path = _native.build()
    forbid_compiling(monkeypatch)
    assert path.parent == fresh and path.is_file()
    assert _native.available() and _native.library_path() == path and _native.unavailable_reason() == ""
    st = _native.status()
    assert st["available"] and st["built"] and st["path"] == str(path) and "-O3" in st["flags"] and "-ffp-contract=off" in st["flags"]
    # another process (a fresh state) finds it without compiling
    monkeypatch.setattr(library, "_state", {})
    assert _native.available() and _native.library_path() == path
    assert _native.build() == path  # present: build() does not compile again
    # the record lets a machine without the compiler use it, for this source and CPU only
    monkeypatch.setattr(library, "_state", {})
    monkeypatch.setenv("CC", str(fresh / "no-such-cc"))
    assert _native.available() and _native.library_path() == path
    st = _native.status()
    assert st["compiler"] is None and st["flags"] is not None and st["built_with"]
    record = path.with_suffix(".json")
    rec = json.loads(record.read_text())
    record.write_text(json.dumps({**rec, "cpu_sha256": "another CPU"}))
    monkeypatch.setattr(library, "_state", {})
    assert not _native.available() and "no C compiler" in _native.unavailable_reason()


def test_force_rebuilds(monkeypatch, fresh):
    path = _native.build()
    before = path.stat().st_mtime_ns
    calls = []
    real_run = library.subprocess.run
    monkeypatch.setattr(library.subprocess, "run", lambda *a, **k: calls.append(a) or real_run(*a, **k))
    assert _native.build(force=True) == path
    assert len(calls) == 1 and path.stat().st_mtime_ns != before
    assert sorted(p.suffix for p in fresh.iterdir()) == [".json", ".so"]


def test_first_auto_solve_builds(fresh, capsys):
    """solve(..., backend="auto") in an empty cache builds the library (the solve path may; a
    description may not) and runs natively: the rows of a fresh machine are the native ones."""
    g = graph("duck_coarse", "dual")
    options = LBFGSOptions(max_iter=15, max_eval=150)
    assert not _native.available()
    auto = solve(g, "lbfgs", "random", range(2), options)
    assert "building the native backend" in capsys.readouterr().err
    assert _native.available() and _native.library_path().parent == fresh
    assert torch.equal(auto.theta, solve(g, "lbfgs", "random", range(2), options, backend="native").theta)


def test_status_codes_match_base():
    """The C enum (read from lbfgs.c's text), the compiled library and fftorch.solvers.base agree."""
    text = library.SOURCE.read_text()
    enum = re.search(r"enum \{ (ST_RUNNING = [^}]*)\}", text).group(1)
    from_source = {k.strip()[3:]: int(v) for k, v in (item.split("=") for item in enum.split(","))}
    ours = {name: getattr(base, name) for name in library.STATUS_NAMES}
    assert from_source == ours
    assert _native.available()
    lib = library.loaded_library()
    out = (ctypes.c_int32 * 7)()
    assert lib.ff_status_codes(out, 7) == 7 and list(out) == [ours[n] for n in library.STATUS_NAMES]
    assert [STATUS[ours[n]] for n in library.STATUS_NAMES[1:]] == list(STATUS)  # every final status, in order
    # a library whose codes differ from base's is refused
    wrong = (*library.STATUS_NAMES[:1], *reversed(library.STATUS_NAMES[1:]))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(library, "STATUS_NAMES", wrong)
        with pytest.raises(OSError, match="status codes"):
            library._check_status_codes(lib)


FIRST_SOLVE = """
import torch, fftorch
from fftorch.data import model_path
from fftorch.solvers import native
g = fftorch.build_graph(fftorch.load_mesh(model_path("duck_coarse")), "primal")
before = native.available()
print(before, native.auto_backend(g, torch.float64), native.library_path())
"""


def test_first_solve_builds_in_a_fresh_cache_concurrently(tmp_path):
    """Two processes reach their first native solve in an empty cache at once: each builds (or
    finds) a complete library and runs natively; one library and its record stay, no temporary."""
    env = {**os.environ, "FFTORCH_CACHE": str(tmp_path)}
    env.pop("FFTORCH_NATIVE", None)
    procs = [subprocess.Popen([sys.executable, "-c", FIRST_SOLVE], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err
        before, backend, path = out.split()
        assert (before, backend) == ("False", "native"), out  # looking did not build; solving did
        assert Path(path).parent == tmp_path
    assert any("building the native backend" in err for _, err in outs)
    names = sorted(f.name for f in tmp_path.iterdir())
    assert len(names) == 2 and names[0].startswith("fftorch_native_") and [n.rsplit(".", 1)[1] for n in names] == ["json", "so"], names
