"""The native C backend (fftorch.solvers.native): the algorithm of fftorch.lbfgs on the frame-field energy.

The two paths run the same algorithm with different rounding (summation order, a polynomial
sin/cos), so short runs agree to 1e-10 with the same evaluation counts and statuses, and full runs
agree on the topology; the native path itself is bitwise reproducible whatever the batch and the
thread count. The library is built explicitly (or by the first native solve), never by a
description: the tests of that use private ``FFTORCH_CACHE`` folders.

Core tests use the shipped models; the meshes of ``../shared`` add a layer where present.
"""

import ctypes
import dataclasses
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
from fftorch.solvers.lbfgs import LBFGS_FORM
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
#: the library built in the user's cache (read only: the tests that damage libraries use copies)
BUILT = library._state.get("path")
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


#: curved surfaces: the edge terms turned by the transport (lbfgs.c's edge_lanes_turned)
SURFACE_KINDS = [("bumps_coarse", "primal"), ("genus2_coarse", "dual"), ("tube_coarse", "dual"), ("sphere_coarse", "primal")]


@pytest.mark.parametrize("name,kind", SURFACE_KINDS)
def test_surface_energy_matches_torch(name, kind):
    g, objective, _, x = problem(name, kind, range(4))
    f_ref, g_ref = objective(x)
    for xx, tol in ((x, 1e-14), (x.float(), 1e-6)):
        f, grad = _native.energy_and_grad_free(g, xx)
        assert ((f - f_ref).abs() / f_ref).max() < tol
        assert ((grad.double() - g_ref).abs().amax(1) / g_ref.abs().amax(1)).max() < tol


@pytest.mark.parametrize("name,kind,iterations,seeds", [(n, k, 30 if n.startswith("duck") else 20, 8 if n.startswith("duck") else 4) for n, k in MESH_KINDS + SHARED_KINDS + SURFACE_KINDS])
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
    # with its double sums the float32 native path follows the float64 torch path (the float32
    # torch path does not: its strong Wolfe tests on float32 sums take other steps within 5
    # iterations on this mesh, 0.6 rad apart)
    short = _native.lbfgs_field(g, x0[:1], LBFGSOptions(max_iter=5, max_eval=50))
    objective64, _ = field_objective(g64)
    ref = fftorch.lbfgs(objective64, x0[:1].double(), LBFGSOptions(max_iter=5, max_eval=50))
    assert short.nit.tolist() == ref.nit.tolist() == [5]
    assert (short.x.double() - ref.x).abs().max() < 1e-5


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
    objective, _ = field_objective(g, LBFGS_FORM)
    assert torch.equal(tor.theta[:, g.free_index], fftorch.lbfgs(objective, x0, options).x)  # torch is fftorch.lbfgs
    assert torch.equal(solve(g, "lbfgs", "random", range(3), options, backend="native", threads=1).theta, nat.theta)
    with pytest.raises(ValueError, match='Invalid backend "gpu"'):
        solve(g, backend="gpu")
    with pytest.raises(ValueError, match='backend "native" runs method "lbfgs" or "gd" or "adam" or "smooth" or "newton" only'):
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


# -- a damaged cache, the flag sets, transient build errors (issue 12) ------------------------------
def fake_compiler(tmp_path, body: str) -> Path:
    """An executable $CC: a shell script (``$@`` the compiler's arguments) that logs each call."""
    cc = tmp_path / "fake-cc"
    cc.write_text(f'#!/bin/sh\necho call >> "{tmp_path}/calls"\n{body}\n')
    cc.chmod(0o755)
    return cc


def calls(tmp_path) -> int:
    p = tmp_path / "calls"
    return len(p.read_text().splitlines()) if p.exists() else 0


#: a fake compiler's body that "compiles" by copying the library built for these tests (the real
#: compiler is tested by the other tests; this keeps the many rebuilds here cheap)
COPY = 'while [ $# -gt 0 ]; do if [ "$1" = "-o" ]; then exec cp "{lib}" "$2"; fi; shift; done; exit 1'


def copying_compiler(monkeypatch, tmp_path, prefix: str = "") -> Path:
    lib = tmp_path / "prebuilt.so"
    lib.write_bytes(BUILT.read_bytes())  # only read from the user's cache
    cc = fake_compiler(tmp_path, prefix + COPY.format(lib=lib))
    monkeypatch.setenv("CC", str(cc))
    return cc


NEXT_RUN = """
import hashlib, sys, torch, fftorch
from fftorch.data import model_path
from fftorch.solvers import native
from fftorch.solvers.base import LBFGSOptions
g = fftorch.build_graph(fftorch.load_mesh(model_path("duck_coarse")), "dual")
x0 = fftorch.initial_field(g, "random", range(4))[:, g.free_index]
r = native.lbfgs_field(g, x0, LBFGSOptions(max_iter=100))
print(native.library_path(), "|", native.status()["flags"], "|", hashlib.sha256(b"".join(t.numpy().tobytes() for t in (r.x, r.fun, r.nit, r.nfev, r.status))).hexdigest())
"""


def next_run(cache):
    """A later process, its first native solve in ``cache``: (library, flags, digest of the results), stderr."""
    env = {**os.environ, "FFTORCH_CACHE": str(cache / "cache"), "OMP_NUM_THREADS": "1"}
    env.pop("FFTORCH_NATIVE", None)
    p = subprocess.run([sys.executable, "-c", NEXT_RUN], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, (p.returncode, p.stderr[-2000:])  # a damaged library loaded: SIGBUS / SIGILL (-7 / -4)
    path, flags, digest = (part.strip() for part in p.stdout.strip().splitlines()[-1].split("|"))
    return (Path(path), flags, digest), p.stderr


def damage(path: Path, how: str) -> None:
    """Damage a built library or its record. A new file replaces the library (the one this
    process may have mapped keeps its inode, so this process does not crash)."""
    record = path.with_suffix(".json")
    if how == "no record":
        record.unlink()
        return
    if how == "bad record":
        record.write_text("{")
        return
    data = path.read_bytes()
    mid = len(data) // 2
    new = {"truncated": data[:mid], "overwritten": data[:mid] + b"\x0f\x0b" * 64 + data[mid + 128 :], "empty": b""}[how]
    assert new != data
    tmp = path.with_name(path.name + ".damage")
    tmp.write_bytes(new)
    os.replace(tmp, path)


def run_with_copy(path: Path, tmp_path: Path, g, x0, options):
    """Solve with a copy of the library at ``path`` under a new name (dlopen returns the library
    loaded before for a name it has seen: a copy makes this process run the file now there)."""
    copy = tmp_path / f"copy{len(list(tmp_path.glob('copy*')))}.so"
    copy.write_bytes(path.read_bytes())
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(library, "_state", {"lib": library._open(copy), "path": copy, "flags": [], "built_with": ""})
        return _native.lbfgs_field(g, x0, options)


DAMAGES = ("truncated", "overwritten", "empty", "no record", "bad record")


def test_damaged_library_is_rebuilt_with_the_same_flags(monkeypatch, tmp_path, fresh, capsys):
    """Each damage: descriptions say which file and why (no compiler runs, nothing is loaded); the
    next solve rebuilds it once, with the same flags, and solves bitwise as before the damage."""
    g, _, _, x0 = problem("duck_coarse", "dual", range(4))
    options = LBFGSOptions(max_iter=60)
    copying_compiler(monkeypatch, tmp_path)
    path = _native.build()
    flags = _native.status()["flags"]
    before = run_with_copy(path, tmp_path, g, x0, options)
    real_run = library.subprocess.run
    for how in DAMAGES:
        damage(path, how)
        monkeypatch.setattr(library, "_state", {})
        forbid_compiling(monkeypatch)
        assert not _native.available(), how
        reason = _native.unavailable_reason()
        assert str(path) in reason and "rebuild with `fftorch native build --force`" in reason, (how, reason)
        want = {"no record": "no build record", "bad record": "unreadable build record"}.get(how, "checksum mismatch")
        assert want in reason, (how, reason)
        if how == "bad record":  # the same case as "no record" for the build
            path.with_suffix(".json").unlink()
        compiled = []
        monkeypatch.setattr(library.subprocess, "run", lambda *a, **k: compiled.append(a) or real_run(*a, **k))
        capsys.readouterr()
        assert _native.ensure_built() == path, how
        assert len(compiled) == 1 and _native.status()["flags"] == flags, how  # rebuilt once, the same flag set
        err = capsys.readouterr().err
        assert "rebuilding the native backend" in err and path.name in err, (how, err)
        record = path.with_suffix(".json")
        assert library._unverified(path.read_bytes(), path, record) == "", how
        assert sorted(p.name for p in fresh.iterdir()) == sorted([path.name, record.name]), how
        assert_bitwise(run_with_copy(path, tmp_path, g, x0, options), before)


@pytest.mark.parametrize("how", ["truncated", pytest.param("overwritten", marks=pytest.mark.slow), pytest.param("empty", marks=pytest.mark.slow)])
def test_next_process_rebuilds_a_damaged_library(how, monkeypatch, tmp_path):
    """The reported faults, as a user meets them: a later process (a bus error or an illegal
    instruction before the checksum) rebuilds and gives the same results as before."""
    copying_compiler(monkeypatch, tmp_path)
    before, _ = next_run(tmp_path)
    damage(before[0], how)
    after, err = next_run(tmp_path)
    assert after == before and "rebuilding the native backend" in err


def test_damaged_library_without_a_compiler_is_refused(monkeypatch, tmp_path, fresh):
    """No compiler to rebuild: the native backend is refused in one line naming the file; the
    damaged file is never loaded and no other library is taken instead."""
    g, _, _, x0 = problem("duck_coarse", "dual", range(2))
    copying_compiler(monkeypatch, tmp_path)
    path = _native.build()
    loaded = []
    real_cdll = library.ctypes.CDLL
    monkeypatch.setattr(library.ctypes, "CDLL", lambda name, *a, **k: loaded.append(name) or real_cdll(name, *a, **k))
    monkeypatch.setenv("CC", "/nonexistent")
    for how in ("truncated", "overwritten", "empty"):
        damage(path, how)
        monkeypatch.setattr(library, "_state", {})
        assert not _native.available()
        reason = _native.unavailable_reason()
        assert "\n" not in reason and str(path) in reason and "checksum mismatch" in reason and "fftorch native build --force" in reason
        assert "no C compiler" in reason, reason
        with pytest.raises(RuntimeError, match="checksum mismatch"):
            _native.ensure_built()
        with pytest.raises(ValueError, match='backend "native" is not available: .*checksum mismatch'):
            solve(g, "lbfgs", "random", [0], backend="native")
        with pytest.raises(RuntimeError, match="checksum mismatch"):
            _native.lbfgs_field(g, x0)
    damage(path, "no record")  # nothing records this library any more: not built, no compiler
    monkeypatch.setattr(library, "_state", {})
    assert not _native.available() and "no C compiler" in _native.unavailable_reason()
    assert str(path) not in loaded and loaded == []


def test_every_flag_set_gives_the_same_bits(tmp_path):
    """Every flag set the module knows (where the compiler takes it) builds a library whose runs
    are bitwise identical: no fast-math, no contraction, and no sum whose order the vector width,
    -march or OpenMP picks; so a fallback set cannot change a row. For L-BFGS, Adam, smoothing
    (Gauss-Seidel, and Jacobi on a surface) and Newton."""
    sets = library._flag_sets()
    assert all("-ffp-contract=off" in f and "-O3" in f and not any("fast" in x for x in f) for f in sets)
    cc = library._compiler()
    source = library.SOURCE.read_bytes()
    cases = [problem(name, kind, range(4)) for name, kind in (("duck_coarse", "primal"), ("rocker_coarse", "dual"))]
    surface = problem("bumps_coarse", "dual", range(3))
    results, built = [], []
    for k, flags in enumerate(sets):
        out = tmp_path / f"set{k}.so"
        err, kind = library._compile(cc, flags, out, out.with_suffix(".json"), source)
        if err is not None:
            assert kind == "refused", err
            continue
        lib = library._open(out, out.with_suffix(".json"))
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(library, "_state", {"lib": lib, "path": out, "flags": flags, "built_with": cc})
            mp.setattr(_native, "ensure_built", lambda: out)
            runs = [_native.lbfgs_field(g, x0, threads=2) for g, _, _, x0 in cases]
            for g, _, _, x0 in cases:
                runs += [_native.adam_field(g, x0, iters=100), _native.smooth_field(g, x0, tol=1e-6), _native.newton_field(g, x0, max_iter=20)]
            runs.append(_native.smooth_field(surface[0], surface[3], mode="jacobi", iters=60))
            results.append(runs)
        built.append(" ".join(flags))
    assert len(built) >= 2, built  # at least the default set and the plain one
    for k in range(1, len(results)):
        for a, b in zip(results[0], results[k]):
            assert_bitwise(a, b)
    assert all(r.converged.all() for r in results[0][:2])  # the L-BFGS runs, to the end


@pytest.mark.parametrize(
    "body,expected",
    [
        ('echo "/usr/bin/ld: final link failed: No space left on device" >&2\necho "collect2: error: ld returned 1 exit status" >&2\nexit 1', "No space left on device"),
        ('echo "lbfgs.c: fatal error: error writing to /tmp/cc1.s: No space left on device" >&2\necho "compilation terminated." >&2\nexit 1', "No space left on device"),
        ('echo "gcc: fatal error: Killed signal terminated program cc1" >&2\nexit 1', "Killed signal terminated program cc1"),
        ("kill -9 $$", "killed by signal 9"),
        ('echo "/usr/bin/ld: cannot open output file x.so: Permission denied" >&2\necho "collect2: error: ld returned 1 exit status" >&2\nexit 1', "Permission denied"),
    ],
    ids=["ld-no-space", "cc1-no-space", "cc1-killed", "compiler-killed", "permission"],
)
def test_transient_build_errors_leave_no_marker(monkeypatch, tmp_path, fresh, body, expected):
    """A full disk, a killed compiler, a permission error: the real cause in the first line, no
    ``.failed`` note (a later process builds), and no other flag set tried."""
    mode = tmp_path / "mode"
    mode.write_text("broken")
    copying_compiler(monkeypatch, tmp_path, f'if [ "$(cat {mode})" != ok ]; then\n{body}\nfi\n')
    with pytest.raises(RuntimeError) as info:
        _native.build()
    first = str(info.value).splitlines()[0]
    assert expected in first, first
    assert calls(tmp_path) == 1  # the machine's state, not the flags: no fallback set
    assert [p for p in fresh.iterdir() if p.suffix != ".tmp"] == [] and not list(fresh.glob("*.tmp"))
    assert expected in _native.build_log()
    if expected != "No space left on device":
        return
    mode.write_text("ok")  # the disk has room again: the next process builds with the first set
    monkeypatch.setattr(library, "_state", {})
    path = _native.build()
    assert calls(tmp_path) == 2 and _native.status()["flags"] == " ".join(library._flag_sets()[0])
    assert sorted(p.suffix for p in fresh.iterdir()) == [".json", ".so"] and path.is_file()


def test_timeouts_and_unwritable_caches_leave_no_marker(monkeypatch, fresh):
    def timeout(cmd, **kwargs):
        raise subprocess.TimeoutExpired(cmd, kwargs.get("timeout"))

    monkeypatch.setattr(library.subprocess, "run", timeout)
    with pytest.raises(RuntimeError, match="ran over 300 s"):
        _native.build()
    assert list(fresh.iterdir()) == []

    def unwritable(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(fresh))

    monkeypatch.setattr(library, "_state", {})
    monkeypatch.setattr(library.tempfile, "mkstemp", unwritable)
    with pytest.raises(RuntimeError, match=f"cannot write in the cache folder {re.escape(str(fresh))}: Permission denied"):
        _native.build()
    assert list(fresh.iterdir()) == []


def test_a_refused_flag_is_remembered_with_the_compilers_message(monkeypatch, tmp_path, fresh):
    """A compiler that rejects an option of a set: a ``.failed`` note holding its stderr; the next
    set builds (bitwise the same results: test_every_flag_set_gives_the_same_bits); a later
    process skips the refused set without running the compiler for it."""
    sets = library._flag_sets()
    refused = sets[0][-2] if len(sets) > 3 else "-fopenmp"  # -mprefer-vector-width=512 on x86-64
    copying_compiler(monkeypatch, tmp_path, f'for a in "$@"; do if [ "$a" = "{refused}" ]; then echo "fake-cc: error: unrecognized command-line option \'{refused}\'" >&2; exit 1; fi; done\n')
    path = _native.build()
    markers = list(fresh.glob("*.failed"))
    assert len(markers) == 1 and f"unrecognized command-line option '{refused}'" in markers[0].read_text()
    assert refused not in _native.status()["flags"].split()
    n = calls(tmp_path)
    monkeypatch.setattr(library, "_state", {})
    assert _native.build() == path and calls(tmp_path) == n  # nothing compiled again


def test_compiler_messages_pick_the_informative_line():
    ld = "/usr/bin/ld: final link failed: No space left on device\ncollect2: error: ld returned 1 exit status"
    assert library._headline(ld, 1) == "/usr/bin/ld: final link failed: No space left on device"
    assert library._verdict(ld, 1, ["-fopenmp"]) == "transient"
    code = "lbfgs.c: In function 'f':\nlbfgs.c:3:1: error: expected ';' before '}' token\ncollect2: error: ld returned 1 exit status"
    assert library._headline(code, 1) == "lbfgs.c:3:1: error: expected ';' before '}' token"
    assert library._verdict(code, 1, ["-O3", "-fopenmp"]) == "failed"
    clang = "clang: error: unsupported option '-fopenmp'"
    assert library._verdict(clang, 1, ["-O3", "-fopenmp"]) == "refused"
    gomp = "/usr/bin/ld: cannot find -lgomp: No such file or directory\ncollect2: error: ld returned 1 exit status"
    assert library._headline(gomp, 1).startswith("/usr/bin/ld: cannot find -lgomp") and library._verdict(gomp, 1, ["-fopenmp"]) == "refused"
    assert library._headline("", -9) == "the compiler was killed by signal 9" and library._verdict("", -9, []) == "transient"


def test_chunk_size_is_checked_by_the_native_backend():
    g, _, _, x0 = problem("duck_coarse", "dual", range(2))
    for bad in (0, -1, 1.5, True, "all"):
        with pytest.raises(ValueError, match="chunk_size must be a positive int"):
            _native.lbfgs_field(g, x0, chunk_size=bad)
    options = LBFGSOptions(max_iter=10, max_eval=100)
    assert_bitwise(_native.lbfgs_field(g, x0, options, chunk_size=1), _native.lbfgs_field(g, x0, options))


def test_solve_native_refuses_chunk_size_zero():
    g = graph("duck_coarse", "dual")
    with pytest.raises(ValueError, match="chunk_size"):
        solve(g, "lbfgs", "random", range(2), backend="native", chunk_size=0)


def test_gd_runs_natively():
    """gd has the native backend too: lbfgs_field with history 0, which follows the torch path's gd
    (same counters, iterates within 1e-10); auto picks it on the CPU."""
    g = graph("duck_coarse", "dual")
    options = LBFGSOptions(max_iter=20, max_eval=200)
    nat = solve(g, "gd", "random", range(3), options, backend="native")
    tor = solve(g, "gd", "random", range(3), options, backend="torch")
    assert nat.backend == "native" and tor.backend == "torch" and solve(g, "gd", "random", range(3), options).backend == "native"
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    direct = _native.lbfgs_field(g, x0, dataclasses.replace(options, history_size=0))
    assert torch.equal(nat.theta[:, g.free_index], direct.x)
    assert nat.status == tor.status and torch.equal(nat.iterations, tor.iterations) and torch.equal(nat.evaluations, tor.evaluations)
    assert (nat.theta - tor.theta).abs().max() < 1e-10


def assert_refused_alike(g, name, bads):
    """The native function refuses what the torch one refuses, with the same exception and words:
    called directly (its own checks: parameters, options, x0) and through solve."""
    from fftorch.solvers.registry import SOLVERS

    x0 = fftorch.initial_field(g, "random", range(2))[:, g.free_index]
    cases = [(x0, None, bad) for bad in bads] + [(x0, "fast", {}), (x0[:, :-1], None, {}), (x0[:, :, None], None, {})]
    for x, options, bad in cases:
        with pytest.raises((ValueError, TypeError)) as native_error:
            SOLVERS[name].native(g, x, options, **bad)
        with pytest.raises((ValueError, TypeError)) as torch_error:
            SOLVERS[name].fn(g, x, options, **bad)
        assert (type(native_error.value), str(native_error.value)) == (type(torch_error.value), str(torch_error.value)), (name, bad)
    for bad in bads:
        with pytest.raises(ValueError) as native_error:
            solve(g, name, "random", range(2), backend="native", **bad)
        with pytest.raises(ValueError) as torch_error:
            solve(g, name, "random", range(2), backend="torch", **bad)
        assert str(native_error.value) == str(torch_error.value)


# -- Adam ---------------------------------------------------------------------------------------------
from fftorch.solvers.adam import adam as torch_adam  # noqa: E402


@pytest.mark.parametrize("name,kind", MESH_KINDS + SURFACE_KINDS[:2])
def test_adam_follows_the_torch_path(name, kind):
    """Native Adam against fftorch.solvers.adam on the same starts: the same steps and statuses,
    iterates within 1e-10 and energies within 1e-12 after 60 steps (the gradients differ by
    rounding only)."""
    g, _, _, x0 = problem(name, kind, range(4))
    ours = _native.adam_field(g, x0, iters=60)
    ref = torch_adam(g, x0, iters=60)
    assert_same_counters(ours, ref)
    assert ours.status_names() == ["max_iter"] * 4 and ours.nit.tolist() == [60] * 4 and ours.nfev.tolist() == [61] * 4
    assert (ours.x - ref.x).abs().max() < 1e-10
    assert ((ours.fun - ref.fun).abs() / ref.fun).max() < 1e-12
    assert torch.allclose(ours.grad_norm, ref.grad_norm, rtol=1e-8, atol=0)
    moved = (ours.x - x0).abs().amax(1)
    assert (moved > 0.1).all()  # it stepped: 60 steps of up to lr = 0.01 each


def test_adam_is_torch_optim_adam_on_the_native_gradient():
    """An independent check of the step: torch.optim.Adam fed the native gradient
    (energy_and_grad_free, the gradient native Adam steps on) takes the same steps, to the rounding
    of its own elementwise arithmetic."""
    g, _, _, x0 = problem("rocker_coarse", "dual", range(3))
    p = torch.nn.Parameter(x0.clone())
    opt = torch.optim.Adam([p], lr=0.02)
    for _ in range(25):
        _, grad = _native.energy_and_grad_free(g, p.detach())
        p.grad = grad
        opt.step()
    ours = _native.adam_field(g, x0, iters=25, lr=0.02)
    assert (ours.x - p.detach()).abs().max() < 1e-12
    f, grad = _native.energy_and_grad_free(g, ours.x)
    assert torch.equal(ours.fun, f) and torch.equal(ours.grad_norm, grad.abs().amax(1))


def test_adam_stops_per_seed_like_the_torch_path():
    """tolerance_grad stops seeds at different steps (converged_grad, their point recorded where
    they stopped), a NaN start stops its seed at step 0 (non_finite), the others run to iters; the
    counters are torch's and a stopped seed's energy and max |grad| are those of its point."""
    g, _, _, x0 = problem("duck_coarse", "primal", range(6))
    x0 = x0.clone()
    x0[4, 7] = float("nan")
    tol = 4.0  # Adam hovers at max |grad| 2-11 after 400 steps here: some seeds pass below 4 on the way
    options = LBFGSOptions(tolerance_grad=tol)
    ours = _native.adam_field(g, x0, options, iters=400)
    ref = torch_adam(g, x0, options, iters=400)
    assert_same_counters(ours, ref)
    names = ours.status_names()
    assert names[4] == "non_finite" and ours.nit[4] == 0 and torch.isnan(ours.fun[4])
    assert {"converged_grad", "max_iter"} <= set(names) and len(set(ours.nit.tolist())) > 2
    ok = torch.tensor([k != 4 for k in range(6)])
    f, grad = _native.energy_and_grad_free(g, ours.x[ok])
    assert torch.equal(f, ours.fun[ok]) and torch.equal(grad.abs().amax(1), ours.grad_norm[ok])
    assert ((ours.grad_norm <= tol) == (ours.status == base.GRAD)).all()
    assert (ours.x[ok] - ref.x[ok]).abs().max() < 1e-8


def test_adam_seed_alone_equals_seed_in_batch_on_any_thread_count():
    g, _, _, x0 = problem("rocker_coarse", "primal", range(6))
    batch = _native.adam_field(g, x0, iters=150)
    for k in (0, 5):
        assert_bitwise(_native.adam_field(g, x0[k : k + 1], iters=150), _slice(batch, k))
    assert_bitwise(batch, _native.adam_field(g, x0, iters=150, threads=1))
    assert_bitwise(batch, _native.adam_field(g, x0, iters=150, threads=5))
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    assert_bitwise(_native.adam_field(g, x0[perm], iters=150), _slice(batch, perm))


def _slice(res, index):
    index = torch.as_tensor([index] if isinstance(index, int) else index)
    return base.OptimizeResult(**{f: getattr(res, f)[index] for f in ("x", "fun", "grad_norm", "nit", "nfev", "status")})


def test_adam_float32_fields():
    """float32 fields: x and the moments in float32, the gradient summed in double; 40 steps stay
    within float32 rounding of the float64 run."""
    g64 = graph("duck_coarse", "dual")
    g = g64.to(dtype=torch.float32)
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    ours = _native.adam_field(g, x0, iters=40)
    ref = _native.adam_field(g64, x0.double(), iters=40)
    assert ours.x.dtype == torch.float32 and ours.fun.dtype == torch.float64
    assert ours.nit.tolist() == [40] * 3
    assert (ours.x.double() - ref.x).abs().max() < 1e-4
    f, _ = _native.energy_and_grad_free(g, ours.x)
    assert torch.equal(f, ours.fun)


def test_solve_runs_adam_natively():
    """solve picks native Adam on the CPU (auto), passes its parameters, and refuses what the torch
    path refuses, in the same words."""
    g = graph("duck_coarse", "primal")
    nat = solve(g, "adam", "random", range(3), iters=30)
    tor = solve(g, "adam", "random", range(3), backend="torch", iters=30)
    assert nat.backend == "native" and tor.backend == "torch"
    assert nat.status == tor.status == ["max_iter"] * 3 and torch.equal(nat.iterations, tor.iterations)
    assert (nat.theta - tor.theta).abs().max() < 1e-10
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    assert torch.equal(nat.theta[:, g.free_index], _native.adam_field(g, x0, iters=30).x)
    assert_refused_alike(g, "adam", [dict(lr=0.0), dict(iters=0), dict(betas=(0.9, 0.99))])


# -- smoothing ----------------------------------------------------------------------------------------
from fftorch.solvers.smooth import smooth as torch_smooth  # noqa: E402


@pytest.mark.parametrize("name,kind", MESH_KINDS + SURFACE_KINDS)
@pytest.mark.parametrize("mode", ["gauss-seidel", "jacobi"])
def test_smooth_follows_the_torch_path(name, kind, mode):
    """Native smoothing against fftorch.solvers.smooth: 40 sweeps give the same counters and fields
    within 1e-11 (sin, cos and atan2 round differently), on planar graphs and surfaces, both modes."""
    g, _, _, x0 = problem(name, kind, range(4))
    ours = _native.smooth_field(g, x0, iters=40, mode=mode)
    ref = torch_smooth(g, x0, iters=40, mode=mode)
    assert_same_counters(ours, ref)
    assert ours.status_names() == ["max_iter"] * 4 and ours.nfev.tolist() == [41] * 4
    assert (ours.x - ref.x).abs().max() < 1e-11
    assert ((ours.fun - ref.fun).abs() / ref.fun).max() < 1e-12
    assert (ours.grad_norm - ref.grad_norm).abs().max() < 1e-9
    assert ((ours.x - x0).abs().amax(1) > 0.1).all()  # it moved


@pytest.mark.parametrize("name,kind", [("duck_coarse", "dual"), ("bumps_coarse", "primal")])
def test_smooth_full_runs_stop_with_the_torch_path(name, kind):
    """To the end (tol 1e-9): Gauss-Seidel contracts near its fixed point, so both paths stop
    after the same sweeps, at the same fields to 1e-12, with max |grad| small (a critical point)."""
    g, _, _, x0 = problem(name, kind, range(4))
    ours = _native.smooth_field(g, x0)
    ref = torch_smooth(g, x0)
    assert_same_counters(ours, ref)
    assert ours.status_names() == ["converged_change"] * 4 and len(set(ours.nit.tolist())) > 1
    assert (ours.x - ref.x).abs().max() < 1e-12
    assert (ours.grad_norm < 1e-5).all()
    f, grad = _native.energy_and_grad_free(g, ours.x)
    assert torch.equal(f, ours.fun) and torch.equal(grad.abs().amax(1), ours.grad_norm)


def test_smooth_sweep_is_the_exact_node_minimiser():
    """An independent check of one Gauss-Seidel sweep, node by node in numpy: every free node of a
    class turned to arg(sum of its neighbours' exp(4i theta)) / 4, the one nearest its old angle."""
    g, _, to_full, x0 = problem("rocker_coarse", "primal", range(2))
    ours = _native.smooth_field(g, x0, iters=1)
    theta = to_full(x0).numpy().copy()
    i, j = g.edge_index.numpy()
    nbrs = [[] for _ in range(g.n_nodes)]
    for a, b in zip(i.tolist(), j.tolist()):
        nbrs[a].append(b)
        nbrs[b].append(a)
    for nodes, _, _ in g.smoothing_classes("gauss-seidel"):
        new = theta.copy()
        for v in nodes.tolist():
            z = np.exp(4j * theta[:, nbrs[v]]).sum(1)
            new[:, v] = theta[:, v] + np.angle(z * np.exp(-4j * theta[:, v])) / 4
        theta = new
    assert np.abs(theta[:, g.free_index.numpy()] - ours.x.numpy()).max() < 1e-12


def test_smooth_seed_alone_equals_seed_in_batch_on_any_thread_count():
    g, _, _, x0 = problem("tube_coarse", "dual", range(6))
    batch = _native.smooth_field(g, x0, tol=1e-6)
    assert len(set(batch.nit.tolist())) > 1
    for k in (1, 4):
        assert_bitwise(_native.smooth_field(g, x0[k : k + 1], tol=1e-6), _slice(batch, k))
    assert_bitwise(batch, _native.smooth_field(g, x0, tol=1e-6, threads=1))
    assert_bitwise(batch, _native.smooth_field(g, x0, tol=1e-6, threads=5))
    perm = torch.tensor([2, 5, 0, 3, 1, 4])
    assert_bitwise(_native.smooth_field(g, x0[perm], tol=1e-6), _slice(batch, perm))


def test_smooth_non_finite_and_float32():
    """A NaN start runs to the limit and ends non_finite, alone in its row; float32 fields keep
    float32 angles (tol floored at 10 eps) and follow the float64 run to float32 rounding."""
    g64 = graph("duck_coarse", "primal")
    x0 = fftorch.initial_field(g64, "random", range(3))[:, g64.free_index].clone()
    x0[1, 3] = float("nan")
    ours = _native.smooth_field(g64, x0, iters=50)
    ref = torch_smooth(g64, x0, iters=50)
    assert_same_counters(ours, ref)
    assert ours.status_names()[1] == "non_finite" and torch.isnan(ours.fun[1])
    assert torch.equal(_native.smooth_field(g64, x0[[0, 2]], iters=50).x, ours.x[[0, 2]])
    g = g64.to(dtype=torch.float32)
    x32 = x0[[0, 2]].float()
    res = _native.smooth_field(g, x32, iters=30)
    assert res.x.dtype == torch.float32 and res.fun.dtype == torch.float64
    assert (res.x.double() - _native.smooth_field(g64, x32.double(), iters=30).x).abs().max() < 1e-4


def test_solve_runs_smooth_natively():
    """solve picks native smoothing on the CPU (auto), passes mode, iters and tol, and refuses what
    the torch path refuses, in the same words (a graph with no free node: tests/test_refusals.py)."""
    g = graph("duck_coarse", "dual")
    nat = solve(g, "smooth", "random", range(3), iters=25, mode="jacobi")
    tor = solve(g, "smooth", "random", range(3), backend="torch", iters=25, mode="jacobi")
    assert nat.backend == "native" and tor.backend == "torch"
    assert nat.status == tor.status and torch.equal(nat.iterations, tor.iterations)
    assert (nat.theta - tor.theta).abs().max() < 1e-11
    assert_refused_alike(g, "smooth", [dict(mode="sor"), dict(iters=0), dict(tol=-1.0), dict(omega=1.5)])


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_adam_full_runs_agree_with_the_torch_path(kind):
    """The default 2000 steps: Adam's constant step hovers near a minimum, amplifying rounding, so
    the fields part by a few 1e-3 rad; the energies stay within 1e-5 relative, the counters and the
    singularity counts are the same."""
    g, _, to_full, x0 = problem("duck_coarse", kind, range(4))
    ours = _native.adam_field(g, x0)
    ref = torch_adam(g, x0)
    assert_same_counters(ours, ref)
    assert ((ours.fun - ref.fun).abs() / ref.fun).max() < 1e-5
    assert (ours.x - ref.x).abs().max() < 0.05
    assert torch.equal(fftorch.singularities(to_full(ours.x), g).count, fftorch.singularities(to_full(ref.x), g).count)


# -- Newton -------------------------------------------------------------------------------------------
from fftorch.solvers.newton import newton as torch_newton  # noqa: E402


@pytest.mark.parametrize("name,kind", MESH_KINDS + SURFACE_KINDS[:2])
def test_newton_follows_the_torch_path(name, kind):
    """Native Newton against fftorch.solvers.newton: 3 iterations give the same evaluations and
    statuses, iterates within 1e-7, and within 1e-12 after one. (Newton's CG amplifies rounding
    fast: closer agreement over longer runs is not to be had.)"""
    g, _, _, x0 = problem(name, kind, range(4))
    for max_iter in (1, 3):
        ours = _native.newton_field(g, x0, max_iter=max_iter)
        ref = torch_newton(g, x0, max_iter=max_iter)
        assert_same_counters(ours, ref)
        assert ours.status_names() == ["max_iter"] * 4
        assert (ours.x - ref.x).abs().max() < (1e-12 if max_iter == 1 else 1e-7)
        assert ((ours.fun - ref.fun).abs() / ref.fun).max() < 1e-9


def test_newton_full_runs_same_topology():
    """To the end: like two implementations of any non-convex descent, a rare seed ends in a
    neighbouring minimum. Over duck and rocker, both graphs, 8 seeds each: at most one seed in
    eight may, every run converges, and the iteration totals stay within 5%."""
    differ, total_ours, total_ref = 0, 0, 0
    for name, kind in MESH_KINDS:
        g, _, to_full, x0 = problem(name, kind, range(8))
        ours, ref = _native.newton_field(g, x0), torch_newton(g, x0)
        assert ours.converged.all() and ref.converged.all()
        a, b = to_full(ours.x), to_full(ref.x)
        same = (fftorch.singularities(a, g).count == fftorch.singularities(b, g).count) & (fftorch.twist(a, g) == fftorch.twist(b, g)).all(1)
        differ += int((~same).sum())
        total_ours, total_ref = total_ours + int(ours.nit.sum()), total_ref + int(ref.nit.sum())
    assert differ <= 4
    assert abs(total_ours / total_ref - 1) < 0.05


def test_newton_reaches_a_zero_energy_minimum_to_1e_9():
    """On a regular grid (a zero-energy minimum) Newton converges to max |grad| 1e-9, as the torch
    path does (its edge energy keeps the last bits, tests/test_optimizers.py): the native energy is
    a compensated sum of 4 sin^2(2 delta), whose terms vanish at the minimum without cancelling."""
    from _meshes import grid

    g = fftorch.build_graph(grid(4, 4), "dual")
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    res = _native.newton_field(g, x0, LBFGSOptions(tolerance_change=0.0, tolerance_grad=1e-9))
    assert res.status_names() == ["converged_grad"] * 3 and (res.grad_norm <= 1e-9).all()
    assert (res.nit < 200).all()


def test_newton_seed_alone_equals_seed_in_batch_on_any_thread_count():
    g, _, _, x0 = problem("genus2_coarse", "dual", range(6))
    batch = _native.newton_field(g, x0)
    assert len(set(batch.nit.tolist())) > 1
    for k in (0, 4):
        assert_bitwise(_native.newton_field(g, x0[k : k + 1]), _slice(batch, k))
    assert_bitwise(batch, _native.newton_field(g, x0, threads=1))
    assert_bitwise(batch, _native.newton_field(g, x0, threads=5))
    perm = torch.tensor([1, 3, 5, 0, 2, 4])
    assert_bitwise(_native.newton_field(g, x0[perm]), _slice(batch, perm))


def test_newton_hessian_products_are_the_torch_paths():
    """The native CG's products: one Newton iteration with cg_iter 1 takes the direction -g scaled
    by the CG step alpha = g.g / g.H g, so its step, from the same start, checks H g against
    fftorch.energy.hessian_operator (the torch path's Hessian)."""
    from fftorch.energy import hessian_operator

    g, _, to_full, x0 = problem("bumps_coarse", "primal", range(2))
    # near a minimum, where the Hessian is positive along g (a random start may curve down there)
    x0 = _native.lbfgs_field(g, x0).x + 0.05 * torch.randn(x0.shape, generator=torch.Generator().manual_seed(0), dtype=x0.dtype)
    ours = _native.newton_field(g, x0, max_iter=1, cg_iter=1)
    _, grad = _native.energy_and_grad_free(g, x0)
    v = torch.zeros(2, g.n_nodes, dtype=torch.float64)
    v[:, g.free_index] = grad
    hg = hessian_operator(to_full(x0), g)(v)[:, g.free_index]
    alpha = (grad * grad).sum(1) / (grad * hg).sum(1)
    assert (alpha > 0).all()  # positive curvature along g: CG takes its step (else -g itself)
    t = 0.5 ** (ours.nfev - 2).double()  # the accepted trial: nfev - 1 trials, halving from 1
    step = x0 - alpha[:, None] * t[:, None] * grad
    assert (ours.x - step).abs().max() < 1e-12


def test_solve_runs_newton_natively():
    g = graph("rocker_coarse", "primal")
    nat = solve(g, "newton", "random", range(3), max_iter=2)
    tor = solve(g, "newton", "random", range(3), backend="torch", max_iter=2)
    assert nat.backend == "native" and tor.backend == "torch"
    assert nat.status == tor.status and torch.equal(nat.evaluations, tor.evaluations)
    assert (nat.theta - tor.theta).abs().max() < 1e-9
    assert_refused_alike(g, "newton", [dict(cg_iter=0), dict(max_iter=-1), dict(schedule="later"), dict(lr=1.0)])


def test_newton_float32_fields():
    """float32 fields: x and the CG vectors in float32, energies and sums in double, the line
    search's slack 16 eps of float32; a full run converges below the start's energy and matches
    its own energy evaluation."""
    g = graph("duck_coarse", "dual").to(dtype=torch.float32)
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    res = _native.newton_field(g, x0)
    assert res.x.dtype == torch.float32 and res.fun.dtype == torch.float64
    assert res.converged.all()
    f0, _ = _native.energy_and_grad_free(g, x0)
    f, _ = _native.energy_and_grad_free(g, res.x)
    assert (res.fun < f0).all() and torch.equal(f, res.fun)



@pytest.mark.parametrize("name,params", [("adam", dict(iters=30)), ("smooth", dict(iters=30)), ("newton", dict(max_iter=2))])
def test_float32_short_runs_follow_the_float32_torch_path(name, params):
    """float32 fields against the float32 torch path: the same counters and statuses, fields within
    float32 rounding (the native sums are in double, the torch path's in float32; Newton's CG
    amplifies the difference to a few 1e-5 of the energy in two iterations)."""
    from fftorch.solvers.registry import SOLVERS

    g = graph("rocker_coarse", "dual").to(dtype=torch.float32)
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    ours, ref = SOLVERS[name].native(g, x0, None, **params), SOLVERS[name].fn(g, x0, None, **params)
    assert ours.x.dtype == ref.x.dtype == torch.float32
    assert_same_counters(ours, ref)
    assert (ours.x - ref.x).abs().max() < 1e-3
    assert ((ours.fun - ref.fun).abs() / ref.fun).max() < 1e-4
