"""The solver layer's interface: the registry, the one dispatcher, the result types, the autograd form of fftorch.lbfgs."""

import pytest
import torch

import fftorch
from fftorch.energy import energy
from fftorch.solvers import SOLVERS, get_solver, solve
from fftorch.solvers import native as _native
from fftorch.solvers.base import STATUS, LBFGSOptions, OptimizeResult
from fftorch.solvers.dedicated import solve_dedicated
from fftorch.solvers.objective import field_objective
from fftorch.solvers.dispatch import BACKENDS, METHODS
from fftorch.solvers.torch_lbfgs import torch_lbfgs
from _meshes import annulus, disk

#: small budgets, so that every method runs in a moment
PARAMS = {
    "adam": {"iters": 40, "lr": 0.02},
    "smooth": {"iters": 60, "mode": "jacobi"},
    "newton": {"max_iter": 8, "cg_iter": 20},
    "scipy-lbfgsb": {"gtol": 1e-6},
    "torch-lbfgs": {"stack": 2},
}
OPTIONS = LBFGSOptions(max_iter=30)


pytestmark = pytest.mark.usefixtures("one_thread")


def assert_same_solve(result, theta, nit, nfev, status, converged, graph):
    assert torch.equal(result.theta, theta)
    assert torch.equal(result.iterations, nit) and torch.equal(result.evaluations, nfev)
    assert result.status == status and torch.equal(result.converged, converged)
    assert torch.equal(result.energy, energy(theta, graph).detach())
    assert torch.equal(result.singularities.count, fftorch.singularities(theta, graph).count)


# -- the registry ---------------------------------------------------------------------------------
def test_unknown_method_lists_every_name():
    for call in (lambda: get_solver("sgd"), lambda: solve(fftorch.build_graph(disk(3), "primal"), "sgd")):
        with pytest.raises(ValueError) as info:
            call()
        message = str(info.value)
        assert message.startswith("unknown method 'sgd'; valid: ") and "\n" not in message
        listed = message.split("valid: ", 1)[1].split(", ")
        assert listed == list(SOLVERS)
    assert set(METHODS) == set(SOLVERS) >= {"dedicated", "lbfgs", "gd", "torch-lbfgs", "torch-lbfgs-seedwise", "adam", "smooth", "newton", "scipy-lbfgsb"}
    assert get_solver("adam") is SOLVERS["adam"]


def test_registry_entries_are_read_only_and_documented():
    for name, s in SOLVERS.items():
        assert callable(s.fn) and s.description and "\n" not in s.description, name
        with pytest.raises(TypeError):
            s.defaults["bogus"] = 1  # a read-only view
    assert not SOLVERS["dedicated"].seeded and all(s.seeded for n, s in SOLVERS.items() if n != "dedicated")
    assert [n for n, s in SOLVERS.items() if s.native is not None] == ["lbfgs", "gd", "adam", "smooth", "newton"]


# -- solve runs every name, with the same result as the function called directly ------------------
@pytest.mark.parametrize("kind", ["primal", "dual"])
@pytest.mark.parametrize("name", [n for n in SOLVERS if n != "dedicated"])
def test_solve_equals_a_direct_call(name, kind):
    g = fftorch.build_graph(annulus(4), kind)
    seeds = [4, 0, 9]
    x0 = fftorch.initial_field(g, "random", seeds)[:, g.free_index]
    _, to_full = field_objective(g)
    params = PARAMS.get(name, {})
    direct = SOLVERS[name].fn(g, x0, OPTIONS, **params)
    r = solve(g, name, "random", seeds, OPTIONS, backend="torch" if SOLVERS[name].native else "auto", **params)
    assert r.method == name and r.init == "random" and r.seeds.tolist() == seeds
    assert_same_solve(r, to_full(direct.x), direct.nit, direct.nfev, direct.status_names(), direct.converged, g)
    assert r.backend == ("torch" if SOLVERS[name].native else None)


def test_solve_dedicated_equals_a_direct_call():
    g = fftorch.build_graph(annulus(4), "dual")
    r = solve(g, "dedicated", None, [3, 5])
    theta = solve_dedicated(g).theta.expand(2, -1)
    zeros = torch.zeros(2, dtype=torch.int64)
    assert_same_solve(r, theta, zeros, zeros, ["solved"] * 2, torch.ones(2, dtype=torch.bool), g)
    assert r.init is None and r.backend is None
    assert torch.equal(solve(g, "dedicated", "front", [3, 5]).theta, r.theta)  # the start is ignored


def test_solve_native_backend_equals_the_native_function():
    g = fftorch.build_graph(annulus(4), "dual")
    try:
        _native.ensure_built()
    except RuntimeError as exc:
        pytest.skip(f"native backend unavailable: {exc}")
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    direct = _native.lbfgs_field(g, x0, OPTIONS)
    r = solve(g, "lbfgs", "random", range(3), OPTIONS, backend="native")
    _, to_full = field_objective(g)
    assert_same_solve(r, to_full(direct.x), direct.nit, direct.nfev, direct.status_names(), direct.converged, g)
    assert r.backend == "native"
    assert solve(g, "lbfgs", "random", range(3), OPTIONS).backend == "native"  # auto, on the CPU


def test_solve_parameters_and_backends_are_checked():
    g = fftorch.build_graph(disk(3), "primal")
    with pytest.raises(ValueError, match=r"^adam: unknown parameter\(s\) 'bogus'; allowed: lr, iters$"):
        solve(g, "adam", bogus=1)
    with pytest.raises(ValueError, match=r"^dedicated: unknown parameter\(s\) 'mode'; allowed: none$"):
        solve(g, "dedicated", mode="x")
    with pytest.raises(ValueError, match=r"^lbfgs: unknown parameter\(s\) 'lr'; allowed: none$"):  # chunk_size, progress, schedule: solve's keywords
        solve(g, "lbfgs", backend="torch", lr=0.1)
    with pytest.raises(ValueError, match='backend "native" runs method "lbfgs" or "gd" or "adam" or "smooth" or "newton" only, got method "scipy-lbfgsb"'):
        solve(g, "scipy-lbfgsb", backend="native")
    with pytest.raises(ValueError, match='Invalid backend "gpu"'):
        solve(g, "adam", backend="gpu")
    with pytest.raises(ValueError, match='Invalid init "noise"'):
        solve(g, "newton", "noise")
    with pytest.raises(ValueError, match="smooth: iters must be a positive int"):
        solve(g, "smooth", iters=0)
    assert set(BACKENDS) == {"auto", "torch", "native"}


def test_runtime_keywords_do_not_change_results():
    g = fftorch.build_graph(disk(4), "dual")
    ref = solve(g, "gd", "random", range(5), OPTIONS)
    for kw in ({"chunk_size": 1}, {"chunk_size": None}, {"chunk_size": 2, "progress": True}):
        r = solve(g, "gd", "random", range(5), OPTIONS, **kw)
        assert torch.equal(r.theta, ref.theta) and torch.equal(r.evaluations, ref.evaluations)
    # Adam (native here, or the torch path) has no working set: it ignores them
    a = solve(g, "adam", "random", range(2), iters=20)
    assert torch.equal(solve(g, "adam", "random", range(2), chunk_size=1, progress=True, iters=20).theta, a.theta)


def test_torch_lbfgs_stacks():
    """stack=k is consecutive stacks of k seeds, each one torch.optim.LBFGS; None is one stack."""
    g = fftorch.build_graph(disk(5), "dual")
    objective, to_full = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(5))[:, g.free_index]
    whole = solve(g, "torch-lbfgs", "random", range(5), OPTIONS)
    assert torch.equal(whole.theta, to_full(torch_lbfgs(objective, x0, OPTIONS, stacked=True).x))
    split = solve(g, "torch-lbfgs", "random", range(5), OPTIONS, stack=2)
    parts = [torch_lbfgs(objective, x0[k : k + 2], OPTIONS, stacked=True) for k in (0, 2, 4)]
    assert torch.equal(split.theta, to_full(torch.cat([p.x for p in parts])))
    assert split.iterations.tolist() == [n for p in parts for n in p.nit.tolist()]
    assert torch.equal(solve(g, "torch-lbfgs", "random", range(5), OPTIONS, stack=9).theta, whole.theta)
    with pytest.raises(ValueError, match="torch-lbfgs: stack must be a positive int"):
        solve(g, "torch-lbfgs", "random", range(2), stack=0)


# -- OptimizeResult: success, message, repr -----------------------------------------------------------
def test_success_message_and_repr():
    codes = [0, 1, 2, 3, 4, 5, 1]
    b = len(codes)
    r = OptimizeResult(
        x=torch.zeros(b, 3, dtype=torch.float32),
        fun=torch.zeros(b, dtype=torch.float64),
        grad_norm=torch.zeros(b, dtype=torch.float64),
        nit=torch.tensor([3, 4, 10, 7, 2, 1, 8]),
        nfev=torch.tensor([4, 5, 12, 9, 3, 2, 9]),
        status=torch.tensor(codes),
    )
    assert r.success.tolist() == [STATUS[c] in ("converged_grad", "converged_change") for c in codes]
    msg = r.message
    assert len(msg) == b and all(isinstance(m, str) and m and "\n" not in m for m in msg)
    assert msg[1] == msg[6] and len(set(msg)) == len(STATUS)  # one line per status code
    assert [m.startswith("converged") for m in msg] == r.success.tolist()
    for word, code in (("iteration", 2), ("evaluation", 3), ("line search", 4), ("NaN", 5)):
        assert word in msg[codes.index(code)]
    text = repr(r)
    assert text.startswith("OptimizeResult(") and "tensor(" not in text and "\n" not in text
    assert "7x3" in text and "float32" in text and "success 3/7" in text
    assert "converged_change: 2" in text and "line_search_failed: 1" in text
    assert f"mean nit {sum([3, 4, 10, 7, 2, 1, 8]) / b:.1f}" in text
    big = OptimizeResult(**{k: v.repeat(200, *([1] * (v.dim() - 1))) for k, v in vars(r).items()})
    assert len(repr(big)) < 250 and "1400x3" in repr(big)  # counts, no dump, however many seeds


def test_result_of_a_real_run_has_success_and_message():
    g = fftorch.build_graph(disk(4), "primal")
    objective, _ = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    r = fftorch.lbfgs(objective, x0, LBFGSOptions(max_iter=3, max_eval=100))
    assert r.status_names() == ["max_iter"] * 3 and not r.success.any()
    assert r.message == [r.message[0]] * 3 and "iteration limit" in r.message[0]
    assert "max_iter: 3" in repr(r)


# -- fftorch.lbfgs with an objective that returns the losses only ---------------------------------------
def test_losses_only_objective_on_a_quadratic():
    a = torch.tensor([0.5, 1.0, 1.5, 2.0], dtype=torch.float64)
    x0 = torch.randn(3, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    options = LBFGSOptions(tolerance_grad=1e-12, tolerance_change=0.0)
    explicit = fftorch.lbfgs(lambda x: (0.5 * (a * x * x).sum(1), a * x), x0, options)
    losses = fftorch.lbfgs(lambda x: 0.5 * (a * x * x).sum(1), x0, options)
    # autograd's gradient of 0.5 a x^2 is a x exactly (halving and doubling are exact), so the runs agree bitwise
    for name in ("x", "fun", "grad_norm", "nit", "nfev", "status"):
        assert torch.equal(getattr(losses, name), getattr(explicit, name)), name
    assert losses.status_names() == ["converged_grad"] * 3 and torch.allclose(losses.x, torch.zeros_like(x0), atol=1e-12)
    with torch.no_grad():  # gradients are taken even inside no_grad
        inside = fftorch.lbfgs(lambda x: 0.5 * (a * x * x).sum(1), x0, options)
    assert torch.equal(inside.x, losses.x)


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_losses_only_objective_on_the_frame_field_energy(kind):
    """fftorch.energy of the full field, gradients by autograd: the run of field_objective's (fun, grad)."""
    g = fftorch.build_graph(annulus(4), kind)
    objective, to_full = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(4))[:, g.free_index]
    for options in (LBFGSOptions(max_iter=20), LBFGSOptions()):
        explicit = fftorch.lbfgs(objective, x0, options)
        losses = fftorch.lbfgs(lambda x: energy(to_full(x), g), x0, options)
        # the energies agree bitwise; the gradients' sums are added in another order (1e-15)
        assert torch.equal(losses.nit, explicit.nit) and torch.equal(losses.nfev, explicit.nfev)
        assert torch.equal(losses.status, explicit.status)
        assert torch.allclose(losses.x, explicit.x, rtol=0, atol=1e-9)
        assert torch.allclose(losses.fun, explicit.fun, rtol=1e-12, atol=0)
    # float32 fields: x keeps its dtype
    g32 = g.to(dtype=torch.float32)
    _, to_full32 = field_objective(g32)
    r = fftorch.lbfgs(lambda x: energy(to_full32(x), g32), x0.float(), LBFGSOptions(max_iter=10))
    assert r.x.dtype == torch.float32 and (r.fun < energy(to_full32(x0.float()), g32).double()).all()


def test_losses_only_objective_errors():
    x0 = torch.zeros(2, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"objective must return fun \[2\] \(one loss per row\), got \[\]"):
        fftorch.lbfgs(lambda x: (x * x).sum(), x0)
    with pytest.raises(ValueError, match="do not depend on x through autograd"):
        fftorch.lbfgs(lambda x: torch.ones(x.shape[0], dtype=x.dtype), x0)


def test_start_is_the_start_evaluated():
    """``start`` returns the start as it is, with the energy and max |grad| there (checked against
    the energy module and autograd), no iteration, ``converged_grad`` only where the start is
    already stationary."""
    g = fftorch.build_graph(annulus(4), "primal")
    theta = fftorch.initial_field(g, "random", [3, 1])
    r = solve(g, "start", "random", [3, 1])
    assert torch.equal(r.theta, theta) and r.status == ["max_iter"] * 2
    assert torch.equal(r.iterations, torch.zeros(2, dtype=torch.int64)) and torch.equal(r.evaluations, torch.ones(2, dtype=torch.int64))
    assert torch.allclose(r.energy, energy(theta, g), rtol=1e-14, atol=0)
    x = theta[:, g.free_index].clone().requires_grad_(True)
    _, to_full = field_objective(g)
    energy(to_full(x), g).sum().backward()
    direct = SOLVERS["start"].fn(g, theta[:, g.free_index])
    assert torch.allclose(direct.grad_norm, x.grad.abs().amax(1).double(), rtol=1e-12, atol=1e-14)
    dedicated = solve(g, "lbfgs", "dedicated", backend="torch")  # a minimum: the start solver calls it stationary
    loose = LBFGSOptions(tolerance_grad=1e-3)
    polished = SOLVERS["start"].fn(g, dedicated.theta[:, g.free_index], loose)
    assert polished.grad_norm.item() <= 1e-3 and polished.status_names() == ["converged_grad"]
    assert SOLVERS["start"].fn(g, theta[:, g.free_index], loose).status_names() == ["max_iter"] * 2
    with pytest.raises(ValueError, match=r"^start: unknown parameter\(s\) 'iters'; allowed: none$"):
        solve(g, "start", "front", iters=3)
