"""Batched per-seed L-BFGS: equivalences (alone vs in a batch, against torch.optim.LBFGS), statuses."""

import math

import pytest
import torch

import fftorch
from fftorch.solvers.objective import field_objective
from fftorch.solvers.torch_lbfgs import torch_lbfgs
from fftorch.solvers.base import STATUS, LBFGSOptions
from _meshes import annulus, disk, duck_files


def duck_problem(path, kind, seeds=range(8)):
    """A real mesh: the shipped duck_coarse (always), ../shared's duck.obj (an extra layer)."""
    g = fftorch.build_graph(fftorch.load_mesh(path), kind)
    objective, to_full = field_objective(g)
    x0 = fftorch.initial_field(g, "random", seeds)[:, g.free_index]
    return g, objective, x0


def assert_same_result(a, b, rows_a=slice(None), rows_b=slice(None)):
    assert torch.equal(a.x[rows_a], b.x[rows_b])
    assert torch.equal(a.fun[rows_a], b.fun[rows_b])
    assert torch.equal(a.nit[rows_a], b.nit[rows_b]) and torch.equal(a.nfev[rows_a], b.nfev[rows_b])
    assert torch.equal(a.status[rows_a], b.status[rows_b])


@pytest.mark.parametrize("path", duck_files())
@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_seed_alone_equals_seed_in_batch(path, kind):
    """Full runs on a real mesh: bitwise the same whatever the batch and the working-set size."""
    g, objective, x0 = duck_problem(path, kind, seeds=range(10))
    batch = fftorch.lbfgs(objective, x0, chunk_size=None)
    assert batch.converged.all()
    # the seeds really run for different lengths (re-verified on duck_coarse: nit 163..304 primal,
    # 176..244 dual over the 10 seeds, all converged)
    assert len(set(batch.nit.tolist())) > 1
    for k in (0, 3, 9):
        alone = fftorch.lbfgs(objective, x0[k : k + 1])
        assert_same_result(alone, batch, slice(0, 1), slice(k, k + 1))
    for chunk in (1, 3, 7):
        assert_same_result(fftorch.lbfgs(objective, x0, chunk_size=chunk), batch)
    # a batch in another order: each seed keeps its own run
    perm = torch.tensor([4, 9, 0, 7, 1, 8, 2, 6, 3, 5])
    shuffled = fftorch.lbfgs(objective, x0[perm], chunk_size=4)
    assert_same_result(shuffled, batch, slice(None), perm)


@pytest.mark.parametrize("path", duck_files())
@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_batch_of_one_follows_torch_lbfgs(path, kind):
    """Same iterates (1e-10) and the same evaluation counts as torch.optim.LBFGS for 30 iterations."""
    # bounds re-verified on duck_coarse: |dx| <= 1e-12, |dfun| <= 6e-12 over these steps (as on duck.obj)
    g, objective, x0 = duck_problem(path, kind, seeds=[0, 5])
    for row in range(2):
        for k in (1, 2, 3, 5, 8, 13, 21, 25, 30):
            options = LBFGSOptions(max_iter=k, max_eval=10 * k)  # stop by iterations, not evaluations
            ours = fftorch.lbfgs(objective, x0[row : row + 1], options)
            ref = torch_lbfgs(objective, x0[row : row + 1], options)
            assert ours.nit.item() == ref.nit.item() == k
            assert ours.nfev.item() == ref.nfev.item(), (kind, row, k)
            assert torch.allclose(ours.x, ref.x, rtol=0, atol=1e-10), (kind, row, k, (ours.x - ref.x).abs().max())
            assert abs(ours.fun.item() - ref.fun.item()) < 1e-8


@pytest.mark.parametrize("path", duck_files())
def test_full_runs_close_to_torch(path):
    """Whole runs: both converge; energies agree closely (long non-convex runs may drift apart)."""
    g, objective, x0 = duck_problem(path, "primal", seeds=range(4))
    ours = fftorch.lbfgs(objective, x0)
    ref = torch_lbfgs(objective, x0)
    assert ours.converged.all() and ref.converged.all()
    # Re-verified on duck_coarse (primal, random seeds 0..15): 15 of 16 seeds agree to 2e-11
    # (rounding only); seed 1 ends in another local minimum (291.06 vs 299.82, both converged, both
    # 7 singularities): the drift the docstring allows. ../shared's duck.obj: all 16 agree to 2e-11.
    # So on duck_coarse one of the 4 seeds may drift, the others keep the 1e-3 bound; on duck.obj the
    # original bound holds for all 4.
    rel = (ours.fun - ref.fun).abs() / ref.fun
    drifted = 1 if path.name == "duck_coarse.obj" else 0
    assert (rel < 1e-3).sum() >= len(rel) - drifted, rel


def test_stacked_torch_lbfgs_couples_seeds():
    """One torch.optim.LBFGS over the stack shares counters and steps; per-seed runs do not."""
    g = fftorch.build_graph(disk(8), "dual")
    objective, to_full = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(6))[:, g.free_index]
    per_seed = fftorch.lbfgs(objective, x0)
    stacked = torch_lbfgs(objective, x0, stacked=True)
    assert len(set(stacked.nit.tolist())) == 1  # one shared iteration counter
    assert len(set(per_seed.nit.tolist())) > 1
    assert (per_seed.x - stacked.x).abs().max() > 1e-2  # different fields, not rounding
    # with a batch of one, the stacked run is the plain per-seed reference
    one = torch_lbfgs(objective, x0[:1], stacked=True)
    assert torch.allclose(one.x, torch_lbfgs(objective, x0[:1]).x, atol=1e-12)


def rosenbrock(x):
    """Separable batched Rosenbrock over pairs of coordinates, row-independent."""
    a, b = x[:, 0::2], x[:, 1::2]
    f = ((1 - a) ** 2 + 100 * (b - a * a) ** 2).sum(1)
    g = torch.empty_like(x)
    g[:, 0::2] = -2 * (1 - a) - 400 * a * (b - a * a)
    g[:, 1::2] = 200 * (b - a * a)
    return f, g


def test_generic_objective_rosenbrock():
    gen = torch.Generator().manual_seed(0)
    x0 = torch.rand(5, 6, generator=gen, dtype=torch.float64) * 4 - 2
    options = LBFGSOptions(max_iter=500, tolerance_grad=1e-9, tolerance_change=1e-14)
    res = fftorch.lbfgs(rosenbrock, x0, options)
    assert torch.allclose(res.x, torch.ones_like(x0), atol=1e-5)
    assert res.status_names() == ["converged_grad"] * 5 or res.converged.all()
    for k in (5, 20):
        ours = fftorch.lbfgs(rosenbrock, x0, LBFGSOptions(max_iter=k))
        ref = torch_lbfgs(rosenbrock, x0, LBFGSOptions(max_iter=k))
        assert torch.equal(ours.nfev, ref.nfev)
        assert torch.allclose(ours.x, ref.x, atol=1e-10)


def test_no_line_search_follows_torch():
    g = fftorch.build_graph(disk(5), "primal")
    objective, _ = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    options = LBFGSOptions(max_iter=15, line_search="none", lr=0.05)
    ours = fftorch.lbfgs(objective, x0, options)
    ref = torch_lbfgs(objective, x0, options)
    assert torch.equal(ours.nfev, ref.nfev) and torch.equal(ours.nit, ref.nit)
    assert torch.allclose(ours.x, ref.x, atol=1e-10)


def test_statuses_and_limits():
    g = fftorch.build_graph(annulus(4), "primal")
    objective, _ = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    res = fftorch.lbfgs(objective, x0, LBFGSOptions(max_iter=4, max_eval=100))
    assert res.status_names() == ["max_iter"] * 3 and res.nit.tolist() == [4, 4, 4] and not res.converged.any()
    res = fftorch.lbfgs(objective, x0, LBFGSOptions(max_iter=100, max_eval=5))
    assert res.status_names() == ["max_eval"] * 3 and (res.nfev >= 5).all()
    # a start that is already optimal stops at once, like torch.optim.LBFGS
    opt = fftorch.lbfgs(objective, x0, LBFGSOptions(tolerance_grad=1e-6, tolerance_change=0.0, max_iter=5000))
    again = fftorch.lbfgs(objective, opt.x[:1], LBFGSOptions(tolerance_grad=1e-3))
    assert again.nit.tolist() == [0] and again.nfev.tolist() == [1] and again.status_names() == ["converged_grad"]
    assert torch.equal(again.x, opt.x[:1])


def test_non_finite_is_reported_per_seed():
    def objective(x):
        f, g = rosenbrock(x)
        bad = x[:, 0] > 1e3  # row 1 starts out of range
        return torch.where(bad, float("nan"), f), torch.where(bad[:, None], float("nan"), g)

    x0 = torch.tensor([[0.5, 0.5], [2e3, 0.0]], dtype=torch.float64)
    res = fftorch.lbfgs(objective, x0, LBFGSOptions(max_iter=50))
    assert STATUS[res.status[1]] == "non_finite" and res.nfev[1] == 1
    assert STATUS[res.status[0]] != "non_finite"


def test_float32_fields(device):
    g = fftorch.build_graph(disk(6), "primal").to(device=device, dtype=torch.float32)
    objective, to_full = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(4))[:, g.free_index]
    res = fftorch.lbfgs(objective, x0, LBFGSOptions(tolerance_change=1e-6))
    assert res.x.dtype == torch.float32 and res.fun.dtype == torch.float64
    assert res.x.device.type == torch.device(device).type
    e0, _ = objective(x0)
    assert (res.fun < e0.double()).all()
    theta = to_full(res.x)
    assert torch.equal(theta[:, g.boundary], g.boundary_angle[g.boundary].expand(4, -1))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    g = fftorch.build_graph(disk(6), "dual")
    objective, _ = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(4))[:, g.free_index]
    cpu = fftorch.lbfgs(objective, x0, LBFGSOptions(max_iter=20))
    gg = g.to("cuda")
    obj_cuda, _ = field_objective(gg)
    gpu = fftorch.lbfgs(obj_cuda, x0.cuda(), LBFGSOptions(max_iter=20))
    assert torch.equal(cpu.nfev, gpu.nfev.cpu())
    assert torch.allclose(cpu.x, gpu.x.cpu(), atol=1e-8)


def test_progress_bar_does_not_change_results(capsys):
    g = fftorch.build_graph(disk(4), "primal")
    objective, _ = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    quiet = fftorch.lbfgs(objective, x0)
    shown = fftorch.lbfgs(objective, x0, progress=True)
    assert_same_result(quiet, shown)


def test_input_errors():
    with pytest.raises(ValueError, match=r"x0 must be a floating point tensor \[B, n\]"):
        fftorch.lbfgs(rosenbrock, torch.zeros(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="chunk_size"):
        fftorch.lbfgs(rosenbrock, torch.zeros(2, 2, dtype=torch.float64), chunk_size=0)
    with pytest.raises(ValueError, match=r"objective must return fun \[2\]"):
        fftorch.lbfgs(lambda x: (x.sum(), x), torch.zeros(2, 2, dtype=torch.float64))


def test_solve_methods_agree_on_topology_rules():
    g = fftorch.build_graph(annulus(5), "primal")
    options = LBFGSOptions(max_iter=300)
    batched = fftorch.solve(g, "lbfgs", "random", range(3), options)
    seedwise = fftorch.solve(g, "torch-lbfgs-seedwise", "random", range(3), options)
    stacked = fftorch.solve(g, "torch-lbfgs", "random", range(3), options)
    for r in (batched, seedwise, stacked):
        assert r.theta.shape == (3, g.n_nodes)
        assert (r.singularities.index_sum == r.singularities.index_sum[0]).all()  # fixed by the boundary
    assert batched.converged.all() and seedwise.converged.all()
    start = fftorch.energy(fftorch.initial_field(g, "random", range(3)), g)
    assert (batched.energy < start).all() and (stacked.energy < start).all()
    assert torch.allclose(batched.energy, seedwise.energy, rtol=1e-3)
    assert math.isfinite(stacked.energy.sum().item())


def test_line_search_failure_is_reported_and_matches_torch():
    """A gradient that points uphill: no trial is better than the start, the step is 0."""

    def wrong_gradient(x):
        return (x * x).sum(1), -2 * x

    x0 = torch.tensor([[1.0, -2.0], [0.5, 0.25]], dtype=torch.float64)
    res = fftorch.lbfgs(wrong_gradient, x0, LBFGSOptions(max_iter=50))
    ref = torch_lbfgs(wrong_gradient, x0, LBFGSOptions(max_iter=50))
    assert res.status_names() == ["line_search_failed"] * 2 and not res.converged.any()
    assert torch.equal(res.x, x0) and torch.equal(ref.x, x0)
    assert torch.equal(res.nfev, ref.nfev) and torch.equal(res.nit, ref.nit)


def test_no_line_search_reports_fun_of_final_x():
    x0 = torch.tensor([[0.3, -0.2, 1.5, 0.7]], dtype=torch.float64)
    res = fftorch.lbfgs(rosenbrock, x0, LBFGSOptions(max_iter=5, line_search="none", lr=0.01))
    fun, grad = rosenbrock(res.x)
    assert torch.equal(res.fun, fun) and torch.equal(res.grad_norm, grad.abs().amax(1))


def _two_loop_reference(g, pairs, gamma):
    """The two-loop recursion written out for one row (pairs oldest first), in Python floats."""
    q = [-v for v in g]
    alphas = []
    for s, y in reversed(pairs):
        rho = 1.0 / sum(a * b for a, b in zip(y, s))
        a = rho * sum(a * b for a, b in zip(s, q))
        q = [qi - a * yi for qi, yi in zip(q, y)]
        alphas.append((a, rho))
    r = [gamma * v for v in q]
    for (s, y), (a, rho) in zip(pairs, reversed(alphas)):
        b = rho * sum(u * v for u, v in zip(y, r))
        r = [ri + (a - b) * si for ri, si in zip(r, s)]
    return r


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_compact_direction_is_the_two_loop_recursion(dtype):
    """The direction of every row, from its spare slot, count and dot products, equals the
    two-loop recursion written out in Python on the same pairs: rows with no pair (-gamma g), a
    full history, and positions that wrap around the circular buffer."""
    from fftorch.solvers._common import padded
    from fftorch.solvers.lbfgs import combine, compact_direction, pair_dots

    m, n, w = 4, 13, 7
    gen = torch.Generator().manual_seed(3)
    k1, n_pad = m + 1, padded(n, torch.tensor([], dtype=dtype).element_size())
    hist = torch.zeros(w, 2 * k1, n_pad, dtype=dtype)
    s = torch.randn(w, k1, n, generator=gen, dtype=torch.float64)
    y = s + 0.3 * torch.randn(w, k1, n, generator=gen, dtype=torch.float64)  # y.s > 0
    hist[:, :k1, :n], hist[:, k1:, :n] = s.to(dtype), y.to(dtype)
    g = torch.randn(w, n, generator=gen, dtype=torch.float64).to(dtype)
    pair = torch.zeros(w, 2, n_pad, dtype=dtype)
    pair[:, 1, :n] = g
    s64, y64 = hist[:, :k1, :n].double(), hist[:, k1:, :n].double()
    sy, yy = s64 @ y64.mT, y64 @ y64.mT
    count = torch.tensor([0, 1, 2, 4, 4, 3, 4])
    head = torch.tensor([0, 3, 1, 0, 4, 2, 1])  # the spare slot; the pairs are the count slots before it
    gamma = torch.rand(w, generator=gen, dtype=torch.float64) + 0.5
    coef, c_g = compact_direction(sy, yy, pair_dots(pair, hist)[:, 1], count, head, gamma, m)
    d = combine(hist, coef, c_g, g)
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    for r in range(w):
        slots = [(int(head[r]) - count[r].item() + k) % k1 for k in range(int(count[r]))]  # oldest first
        pairs = [(s64[r, i].tolist(), y64[r, i].tolist()) for i in slots]
        want = torch.tensor(_two_loop_reference(g[r].double().tolist(), pairs, float(gamma[r])), dtype=torch.float64)
        assert torch.allclose(d[r].double(), want, rtol=0, atol=tol * want.abs().max().item()), r
        unused = [i for i in range(k1) if i not in slots]
        assert (coef[r, unused] == 0).all() and (coef[r, [i + k1 for i in unused]] == 0).all()
