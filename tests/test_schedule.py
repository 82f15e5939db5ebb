"""The batched L-BFGS's two schedules give bitwise the same runs.

``"compact"`` (the CPU's) takes every row in flight through an iteration together and continues
line searches on a compacted sub-batch; ``"masked"`` (a GPU's) evaluates every row once per step,
with fixed shapes, and reads from the device once every ``CHECK_EVERY`` steps. The arithmetic of a
row is the same in both, so every output must be equal, on every status and limit.
"""

import pytest
import torch

import fftorch
from fftorch.solvers.base import STATUS, LBFGSOptions
from fftorch.solvers.objective import field_objective
from _meshes import annulus, disk
from test_lbfgs import assert_same_result, rosenbrock


def _bits(t: torch.Tensor) -> torch.Tensor:
    """The tensor's bit patterns (a zero's sign and NaN payloads included)."""
    if not t.is_floating_point():
        return t
    return t.contiguous().view(torch.int64 if t.element_size() == 8 else torch.int32)


def assert_bitwise(a, b):
    """Every output equal, bit for bit (a zero's sign and NaNs included)."""
    for name in ("x", "fun", "grad_norm", "nit", "nfev", "status"):
        assert torch.equal(_bits(getattr(a, name)), _bits(getattr(b, name))), name


def both(objective, x0, options=None, **kw):
    compact = fftorch.lbfgs(objective, x0, options, schedule="compact", **kw)
    masked = fftorch.lbfgs(objective, x0, options, schedule="masked", **kw)
    assert_bitwise(compact, masked)
    return compact


def field_problem(mesh, kind, seeds, dtype=torch.float64, form="free"):
    g = fftorch.build_graph(mesh, kind).to(dtype=dtype)
    objective, _ = field_objective(g, form)
    x0 = fftorch.initial_field(g, "random", seeds)[:, g.free_index]
    return objective, x0


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_whole_runs_on_the_duck(kind):
    """Default options to convergence, and the refills of a small working set."""
    objective, x0 = field_problem(fftorch.load_mesh("duck_coarse"), kind, range(6))
    res = both(objective, x0)
    assert res.converged.all()
    both(objective, x0, chunk_size=4)  # seeds queue for a row: admissions at the checks


def test_gd_and_no_line_search():
    objective, x0 = field_problem(disk(6), "dual", range(5))
    both(objective, x0, LBFGSOptions(history_size=0, max_iter=300))  # gd
    both(objective, x0, LBFGSOptions(line_search="none", lr=0.05, max_iter=40))
    both(objective, x0, LBFGSOptions(history_size=3, max_iter=120))  # a full, circular history


def test_statuses_and_limits():
    objective, x0 = field_problem(annulus(4), "primal", range(4))
    res = both(objective, x0, LBFGSOptions(max_iter=7, max_eval=100))
    assert res.status_names() == ["max_iter"] * 4
    res = both(objective, x0, LBFGSOptions(max_iter=100, max_eval=9))
    assert set(res.status_names()) == {"max_eval"}
    # a row that starts at a minimum stops at once, beside rows that run
    opt = fftorch.lbfgs(objective, x0[:1], LBFGSOptions(tolerance_grad=1e-6, tolerance_change=0.0, max_iter=5000))
    mixed = torch.cat([x0[1:3], opt.x, x0[3:]])
    res = both(objective, mixed, LBFGSOptions(tolerance_grad=1e-3), chunk_size=2)
    assert res.status_names()[2] == "converged_grad" and res.nit[2] == 0


def test_float32_and_the_per_edge_form():
    objective, x0 = field_problem(disk(5), "primal", range(4), dtype=torch.float32)
    res = both(objective, x0, LBFGSOptions(tolerance_change=1e-6))
    assert res.x.dtype == torch.float32
    objective, x0 = field_problem(disk(5), "dual", range(4), form="gather")
    both(objective, x0)


def test_generic_objectives():
    """Rosenbrock with (fun, grad), the same through autograd, and a row that turns non-finite."""
    gen = torch.Generator().manual_seed(0)
    x0 = torch.rand(5, 6, generator=gen, dtype=torch.float64) * 4 - 2
    options = LBFGSOptions(max_iter=500, tolerance_grad=1e-9, tolerance_change=1e-14)
    both(rosenbrock, x0, options)
    both(lambda x: rosenbrock(x)[0], x0, options)  # losses only: gradients by autograd

    def partly_nan(x):
        f, g = rosenbrock(x)
        bad = x[:, 0] > 1.5  # a row that steps there turns non-finite
        return torch.where(bad, float("nan"), f), torch.where(bad[:, None], float("nan"), g)

    x1 = torch.tensor([[0.5, 0.5], [1.4, 0.0], [-1.0, 2.0], [2e3, 0.0]], dtype=torch.float64)
    res = both(partly_nan, x1, LBFGSOptions(max_iter=50))
    assert STATUS[res.status[3]] == "non_finite" and res.nfev[3] == 1


def test_seed_alone_equals_seed_in_batch_masked():
    objective, x0 = field_problem(fftorch.load_mesh("duck_coarse"), "dual", range(7))
    batch = fftorch.lbfgs(objective, x0, schedule="masked", chunk_size=3)
    for k in (0, 4):
        alone = fftorch.lbfgs(objective, x0[k : k + 1], schedule="masked")
        assert_same_result(alone, batch, slice(0, 1), slice(k, k + 1))


def test_schedule_is_checked():
    with pytest.raises(ValueError, match='Invalid schedule .gpu.. Must be one of {"auto", "compact", "masked"}'):
        fftorch.lbfgs(rosenbrock, torch.zeros(2, 4, dtype=torch.float64), schedule="gpu")
    g = fftorch.build_graph(disk(4), "primal")
    for backend in ("torch", "native"):
        with pytest.raises(ValueError, match="Invalid schedule 'fast'"):
            fftorch.solve(g, "lbfgs", "random", seeds=range(2), backend=backend, schedule="fast")
    # the native backend has one schedule: the parameter is accepted and changes nothing
    native = fftorch.solve(g, "gd", "random", seeds=range(2), backend="native", schedule="masked")
    assert torch.equal(native.theta, fftorch.solve(g, "gd", "random", seeds=range(2), backend="native").theta)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_what_holds_on_cuda():
    """The README's statement for GPUs: the same batch gives bitwise the same run twice (the
    per-node objective has no atomics); a seed alone, in a batch, or on the other schedule agrees
    within rounding (1e-8 over 20 iterations) with the same evaluation counts, not bit for bit,
    because CUDA reductions and the sparse product choose their order by shape."""
    g = fftorch.build_graph(fftorch.load_mesh("duck_coarse"), "dual").to("cuda")
    objective, _ = field_objective(g, "free")
    x0 = fftorch.initial_field(g, "random", range(8))[:, g.free_index]
    options = LBFGSOptions(max_iter=20)
    batch = fftorch.lbfgs(objective, x0, options)  # "auto": masked on CUDA
    assert_bitwise(batch, fftorch.lbfgs(objective, x0, options))
    for other in (fftorch.lbfgs(objective, x0, options, schedule="compact"), fftorch.lbfgs(objective, x0[3:4], options)):
        rows = slice(None) if other.x.shape[0] == 8 else slice(3, 4)
        assert torch.equal(other.nfev.cpu(), batch.nfev[rows].cpu())
        assert torch.allclose(other.x, batch.x[rows], rtol=0, atol=1e-8)


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_newton_schedules_give_the_same_runs(kind):
    from fftorch.solvers.newton import newton

    g = fftorch.build_graph(fftorch.load_mesh("duck_coarse"), kind)
    x0 = fftorch.initial_field(g, "random", range(5))[:, g.free_index]
    for params in ({"max_iter": 25}, {"cg_iter": 3, "max_iter": 25}, {"max_iter": 7}):
        compact = newton(g, x0, None, schedule="compact", **params)
        assert_bitwise(compact, newton(g, x0, None, schedule="masked", **params))
    assert compact.status_names() == ["max_iter"] * 5
    # float32 (where the backtracking search can fail), and a start that is already optimal
    g32 = fftorch.build_graph(disk(5), kind).to(dtype=torch.float32)
    x32 = fftorch.initial_field(g32, "random", range(4))[:, g32.free_index]
    opt = newton(g32, x32[:1], LBFGSOptions(tolerance_grad=1e-4, tolerance_change=0.0))
    x32 = torch.cat([x32[:2], opt.x, x32[2:]])
    options = LBFGSOptions(tolerance_grad=1e-3, tolerance_change=0.0)
    res = newton(g32, x32, options, schedule="compact")
    assert_bitwise(res, newton(g32, x32, options, schedule="masked"))
    assert res.nit[2] == 0 and res.status_names()[2] == "converged_grad"
    with pytest.raises(ValueError, match="newton: Invalid schedule 'gpu'"):
        newton(g, x0, None, schedule="gpu")


def test_more_limits_and_options():
    """A line search cut off by max_eval, lr != 1 with strong Wolfe, tolerance_change 0, and a
    row turning non-finite while queued seeds refill the working set."""
    objective, x0 = field_problem(disk(5), "primal", range(5))
    res = both(objective, x0, LBFGSOptions(max_eval=2, max_iter=50))
    assert set(res.status_names()) == {"max_eval"}
    both(objective, x0, LBFGSOptions(lr=0.3, tolerance_change=0.0, max_iter=60))

    def partly_nan(x):
        f, g = rosenbrock(x)
        bad = x[:, 0].abs() > 3.0
        return torch.where(bad, float("nan"), f), torch.where(bad[:, None], float("nan"), g)

    gen = torch.Generator().manual_seed(1)
    x1 = torch.rand(7, 4, generator=gen, dtype=torch.float64) * 4 - 2
    x1[2, 0] = 50.0  # non-finite from its start
    res = both(partly_nan, x1, LBFGSOptions(max_iter=80), chunk_size=3)
    assert STATUS[res.status[2]] == "non_finite"


def test_masked_schedule_evaluates_finished_rows_at_their_own_point():
    """A row waiting for the next check is evaluated at its final x (not beyond it): the objective
    sees no point that the compact schedule would not also have seen for that row."""
    seen = []

    def objective(x):
        seen.append(x.abs().max().item())
        return ((x - 1) ** 2).sum(1), 2 * (x - 1)

    x0 = torch.tensor([[0.0], [-50.0]], dtype=torch.float64)
    options = LBFGSOptions(line_search="none", max_iter=40)
    both(objective, x0, options)
    masked_max = max(seen)
    seen.clear()
    fftorch.lbfgs(objective, x0, options, schedule="compact")
    assert masked_max <= max(seen)


def test_newton_no_descent_and_failed_searches(monkeypatch):
    from fftorch.solvers import newton as newton_module

    g = fftorch.build_graph(disk(5), "dual")
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    options = LBFGSOptions(tolerance_change=1e6)  # g.p > -1e6: no descent at the first iteration
    res = newton_module.newton(g, x0, options, schedule="compact")
    assert_bitwise(res, newton_module.newton(g, x0, options, schedule="masked"))
    assert res.status_names() == ["converged_change"] * 3 and res.nit.tolist() == [1] * 3
    monkeypatch.setattr(newton_module, "ARMIJO_C1", 1e6)  # no trial is ever accepted
    res = newton_module.newton(g, x0, None, schedule="compact")
    assert_bitwise(res, newton_module.newton(g, x0, None, schedule="masked"))
    assert res.status_names() == ["line_search_failed"] * 3
    assert res.nfev.tolist() == [1 + newton_module.MAX_BACKTRACK] * 3


@pytest.mark.parametrize("history", [1, 7, 11, 21, 33])
def test_any_history_size_is_batch_independent(history):
    """Histories that are not a multiple of 8 (the small algebra's padding) and above 20 (where a
    batched product of one matrix takes another kernel): a seed alone, in a batch with refills,
    and on either schedule give the same bits."""
    objective, x0 = field_problem(fftorch.load_mesh("duck_coarse"), "dual", range(6))
    options = LBFGSOptions(history_size=history, max_iter=60)
    batch = both(objective, x0, options, chunk_size=4)
    for k in (0, 5):
        alone = fftorch.lbfgs(objective, x0[k : k + 1], options)
        for name in ("x", "fun", "grad_norm", "nit", "nfev", "status"):
            assert torch.equal(_bits(getattr(alone, name))[0], _bits(getattr(batch, name))[k]), (history, k, name)
    assert int(batch.nit.max()) > history  # the history filled and wrapped around
