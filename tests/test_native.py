"""The native C backend (fftorch._native): the algorithm of fftorch.lbfgs on the frame-field energy.

The two paths run the same algorithm with different rounding (summation order, a polynomial
sin/cos), so short runs agree to 1e-10 with the same evaluation counts and statuses, and full runs
agree on the topology; the native path itself is bitwise reproducible whatever the batch and the
thread count.
"""

import functools
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import fftorch
from fftorch.solvers import native as _native
from fftorch.solvers.base import STATUS, LBFGSOptions
from fftorch.solvers.solve import solve

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"

pytestmark = pytest.mark.skipif(not _native.available(), reason=f"native backend unavailable: {_native.unavailable_reason()}")


@functools.lru_cache(maxsize=None)
def graph(name, kind):
    path = SHARED_MESHES / f"{name}.obj"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return fftorch.build_graph(fftorch.load_mesh(path), kind)


def problem(name, kind, seeds):
    g = graph(name, kind)
    objective, to_full = fftorch.field_objective(g)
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


MESH_KINDS = [("duck", "primal"), ("duck", "dual"), ("rocker_arm_profile", "primal"), ("rocker_arm_profile", "dual")]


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


@pytest.mark.parametrize("name,kind,iterations,seeds", [(n, k, 30 if n == "duck" else 20, 8 if n == "duck" else 4) for n, k in MESH_KINDS])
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
    g, objective, _, x0 = problem("duck", "primal", range(6))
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
    g, _, _, x0 = problem("rocker_arm_profile", kind, range(8))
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
    g, _, _, x0 = problem("rocker_arm_profile", "dual", range(6))
    one = _native.lbfgs_field(g, x0, threads=1)
    assert_bitwise(one, _native.lbfgs_field(g, x0, threads=2))
    assert_bitwise(one, _native.lbfgs_field(g, x0, threads=5))  # more threads than cores


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_solve_native_keeps_the_boundary(kind):
    g = graph("duck", kind)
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
    g, objective, _, x0 = problem("duck", kind, range(3))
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
    g, objective, _, x0 = problem("duck", "dual", range(4))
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
    g, objective, _, x0 = problem("duck", "primal", range(3))
    ours = _native.lbfgs_field(g, x0, options)
    ref = fftorch.lbfgs(objective, x0, options)
    assert_same_counters(ours, ref)
    assert (ours.x - ref.x).abs().max() < 1e-10


def test_non_finite_start_is_reported_per_seed():
    g, objective, _, x0 = problem("duck", "primal", range(3))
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
    g64 = graph("duck", "primal")
    g = g64.to(dtype=torch.float32)
    objective, to_full = fftorch.field_objective(g)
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
    g, _, _, x0 = problem("duck", "dual", range(3))
    plain = _native.lbfgs_field(g, x0, LBFGSOptions(max_iter=30))
    shown = _native.lbfgs_field(g, x0, LBFGSOptions(max_iter=30), progress=True)
    assert_bitwise(plain, shown)


def test_input_errors():
    g, _, _, x0 = problem("duck", "dual", range(2))
    with pytest.raises(ValueError, match=r"x must be \[B, n_free\] with n_free=1818, got \[2, 5\]"):
        _native.lbfgs_field(g, x0[:, :5])
    with pytest.raises(ValueError, match="float64 or float32"):
        _native.lbfgs_field(g, x0.to(torch.float16))
    with pytest.raises(ValueError, match="at least one seed"):
        _native.lbfgs_field(g, x0[:0])
    with pytest.raises(ValueError, match="threads must be a positive int"):
        _native.lbfgs_field(g, x0, threads=0)


def test_solve_backends():
    g = graph("duck", "dual")
    options = LBFGSOptions(max_iter=25, max_eval=250)
    nat = solve(g, "lbfgs", "random", range(3), options, backend="native")
    tor = solve(g, "lbfgs", "random", range(3), options, backend="torch")
    auto = solve(g, "lbfgs", "random", range(3), options)
    assert torch.equal(auto.theta, nat.theta)  # auto picks native on the CPU
    assert nat.status == tor.status and torch.equal(nat.evaluations, tor.evaluations)
    assert (nat.theta - tor.theta).abs().max() < 1e-10
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    objective, _ = fftorch.field_objective(g)
    assert torch.equal(tor.theta[:, g.free_index], fftorch.lbfgs(objective, x0, options).x)  # torch is fftorch.lbfgs
    assert torch.equal(solve(g, "lbfgs", "random", range(3), options, backend="native", threads=1).theta, nat.theta)
    with pytest.raises(ValueError, match='Invalid backend "gpu"'):
        solve(g, backend="gpu")
    with pytest.raises(ValueError, match='backend "native" runs method "lbfgs" only'):
        solve(g, "dedicated", backend="native")
    with pytest.raises(ValueError, match='backend "native" supports float64 and float32'):
        solve(g.to(dtype=torch.float16), "lbfgs", "random", [0], backend="native")


def test_solve_falls_back_when_unavailable(monkeypatch):
    g = graph("duck", "dual")
    options = LBFGSOptions(max_iter=10, max_eval=100)
    monkeypatch.setattr(_native, "_state", {"reason": "no compiler in this test"})
    assert not _native.available() and _native.unavailable_reason() == "no compiler in this test"
    with pytest.raises(ValueError, match='backend "native" is not available: no compiler in this test'):
        solve(g, "lbfgs", "random", [0], options, backend="native")
    with pytest.raises(RuntimeError, match="no compiler in this test"):
        _native.lbfgs_field(g, fftorch.initial_field(g, "random", [0])[:, g.free_index])
    auto = solve(g, "lbfgs", "random", range(2), options)
    torch_path = solve(g, "lbfgs", "random", range(2), options, backend="torch")
    assert torch.equal(auto.theta, torch_path.theta)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graph_uses_torch():
    g = graph("duck", "dual").to("cuda")
    with pytest.raises(ValueError, match='backend "native" runs on the CPU'):
        solve(g, "lbfgs", "random", [0], backend="native")
    r = solve(g, "lbfgs", "random", [0], LBFGSOptions(max_iter=5))
    assert r.theta.device.type == "cuda"


def test_unavailable_reasons(monkeypatch, tmp_path):
    monkeypatch.setenv("FFTORCH_CACHE", str(tmp_path))
    monkeypatch.setattr(_native, "_state", {})
    monkeypatch.setenv("FFTORCH_NATIVE", "0")
    assert not _native.available() and "disabled" in _native.unavailable_reason()
    monkeypatch.setattr(_native, "_state", {})
    monkeypatch.delenv("FFTORCH_NATIVE")
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    assert not _native.available() and "no C compiler" in _native.unavailable_reason()
    assert list(tmp_path.iterdir()) == []


BUILD = """
import fftorch.solvers.native as n
ok = n.available()
print(ok, n.library_path() if ok else n.unavailable_reason())
"""


def test_build_in_a_fresh_cache_concurrently(tmp_path):
    """Two processes building into an empty cache at once: both load a complete library, one file
    stays, no temporary is left behind."""
    env = {**os.environ, "FFTORCH_CACHE": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", BUILD], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err
        assert out.startswith("True"), out
    names = sorted(f.name for f in tmp_path.iterdir())
    assert len(names) == 1 and names[0].startswith("fftorch_native_") and names[0].endswith(".so"), names
