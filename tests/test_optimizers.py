"""The optimisers of fftorch.solvers' registry, called directly: descent, boundary, per-seed independence, each method's own claims."""

import dataclasses
import math
import runpy
from pathlib import Path

import numpy as np
import pytest
import scipy.optimize
import torch

import fftorch
from fftorch.energy import energy_and_grad, hessian_operator, hessian_vector_product
from fftorch.solvers.base import STATUS, LBFGSOptions
from fftorch.solvers.newton import _steihaug_cg
from fftorch.solvers.objective import field_objective
from fftorch.solvers.lbfgs import LBFGS_FORM
from fftorch.solvers.registry import SOLVERS
from fftorch.solvers.scipy_lbfgsb import numpy_objective, scipy_status
from fftorch.solvers.torch_lbfgs import torch_lbfgs
from _meshes import annulus, disk, duck_files, fan, grid

#: every seeded solver of the registry, called directly: fn(graph, x0, options, **params)
OPTIMIZERS = {name: s.fn for name, s in SOLVERS.items() if s.seeded}
DEFAULTS = {name: SOLVERS[name].defaults for name in OPTIMIZERS}
NAMES = ["gd", "adam", "smooth", "newton", "scipy-lbfgsb", "lbfgs"]
#: shorter budgets for tests that run every optimiser
BUDGETS = {"gd": {}, "lbfgs": {}, "adam": {"iters": 200}, "smooth": {"iters": 200}, "newton": {"max_iter": 15}, "scipy-lbfgsb": {}}
PER_SEED = [("gd", {}), ("adam", {"iters": 300}), ("smooth", {}), ("smooth", {"mode": "jacobi", "iters": 300}), ("newton", {})]
MESHES = {"disk": lambda: disk(5), "annulus": lambda: annulus(4), "grid": lambda: grid(4, 4)}


pytestmark = pytest.mark.usefixtures("one_thread")


def problem(mesh, kind, seeds=range(3), dtype=torch.float64, device="cpu"):
    g = fftorch.build_graph(mesh, kind).to(device=device, dtype=dtype)
    objective, to_full = field_objective(g)
    x0 = fftorch.initial_field(g, "random", seeds)[:, g.free_index]
    return g, objective, to_full, x0


def assert_same_rows(a, b, rows_a, rows_b):
    for name in ("x", "fun", "grad_norm", "nit", "nfev", "status"):
        assert torch.equal(getattr(a, name)[rows_a], getattr(b, name)[rows_b]), name


def check_result(g, objective, to_full, x0, r):
    """Lower energy than the start, boundary exactly fixed, fun/grad_norm of the returned x."""
    b = x0.shape[0]
    assert r.x.shape == x0.shape and r.x.dtype == x0.dtype and r.x.device == x0.device
    assert r.fun.dtype == torch.float64 and r.nit.dtype == torch.int64 and r.status.dtype == torch.int64
    assert ((r.status >= 0) & (r.status < len(STATUS))).all()
    e0, _ = objective(x0)
    assert (r.fun < e0.double()).all(), (r.fun, e0)
    theta = to_full(r.x)
    assert torch.equal(theta[:, g.boundary], g.boundary_angle[g.boundary].expand(b, -1))
    f, grad = objective(r.x)
    tol = 1e-9 if x0.dtype == torch.float64 else 1e-3
    assert torch.allclose(r.fun, f.double(), rtol=tol, atol=tol)
    assert torch.allclose(r.grad_norm, grad.abs().amax(1).double(), rtol=tol, atol=tol)


# -- every optimiser ----------------------------------------------------------------------------------
@pytest.mark.parametrize("mesh", list(MESHES))
@pytest.mark.parametrize("kind", ["primal", "dual"])
@pytest.mark.parametrize("name", NAMES)
def test_lowers_energy_and_keeps_boundary(name, kind, mesh):
    g, objective, to_full, x0 = problem(MESHES[mesh](), kind)
    r = OPTIMIZERS[name](g, x0, LBFGSOptions())
    check_result(g, objective, to_full, x0, r)
    if not (name == "smooth" and kind == "dual"):  # everything else converges on these tiny meshes
        assert r.converged.all() or name == "adam", r.status_names()


@pytest.mark.parametrize("name", NAMES)
def test_float32_and_device(name, device):
    g, objective, to_full, x0 = problem(disk(5), "primal", dtype=torch.float32, device=device)
    params = {"adam": {"iters": 500}}.get(name, {})
    r = OPTIMIZERS[name](g, x0, LBFGSOptions(tolerance_change=1e-6), **params)
    check_result(g, objective, to_full, x0, r)


@pytest.mark.parametrize("path", duck_files())
def test_real_mesh_every_optimizer(path):
    """A real duck (shipped duck_coarse; ../shared's duck.obj where present), both graphs, reduced
    budgets: every optimiser descends and keeps the boundary."""
    mesh = fftorch.load_mesh(path)
    for kind in ("primal", "dual"):
        g, objective, to_full, x0 = problem(mesh, kind, seeds=[0, 1])
        for name in NAMES:
            options = LBFGSOptions(max_iter=40) if name in ("gd", "lbfgs", "scipy-lbfgsb") else LBFGSOptions()
            check_result(g, objective, to_full, x0, OPTIMIZERS[name](g, x0, options, **BUDGETS[name]))


@pytest.mark.parametrize("name", NAMES)
def test_solvers_leave_the_start_untouched(name):
    """A solver copies its start: a seed passed alone as a view of the caller's batch (where a
    transposed ``[1, n]`` is already contiguous, so ``.contiguous()`` would alias it) stays as it was."""
    g, _, _, x0 = problem(disk(4), "dual", seeds=range(3))
    before = x0.clone()
    OPTIMIZERS[name](g, x0[1:2], None, **BUDGETS[name])
    OPTIMIZERS[name](g, x0, None, **BUDGETS[name])
    assert torch.equal(x0, before)


@pytest.mark.parametrize("name,params", PER_SEED, ids=[f"{n}{'-' + p['mode'] if 'mode' in p else ''}" for n, p in PER_SEED])
@pytest.mark.parametrize("mesh,kind", [("disk", "primal"), ("annulus", "dual")])
def test_seed_alone_equals_seed_in_batch(name, params, mesh, kind):
    g, _, _, x0 = problem(MESHES[mesh](), kind, seeds=range(6))
    batch = OPTIMIZERS[name](g, x0, None, **params)
    for k in (0, 2, 5):
        alone = OPTIMIZERS[name](g, x0[k : k + 1], None, **params)
        assert_same_rows(alone, batch, slice(0, 1), slice(k, k + 1))
    perm = torch.tensor([3, 5, 0, 4, 1, 2])
    assert_same_rows(OPTIMIZERS[name](g, x0[perm], None, **params), batch, slice(None), perm)


@pytest.mark.parametrize("path", duck_files())
@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_seed_alone_equals_seed_in_batch_real_mesh(path, kind):
    g, _, _, x0 = problem(fftorch.load_mesh(path), kind, seeds=range(6))
    for name, params in [("newton", {"max_iter": 25}), ("smooth", {"iters": 150}), ("adam", {"iters": 150})]:
        batch = OPTIMIZERS[name](g, x0, None, **params)
        alone = OPTIMIZERS[name](g, x0[4:5], None, **params)
        assert_same_rows(alone, batch, slice(0, 1), slice(4, 5))


def test_bad_params_and_inputs():
    g, _, _, x0 = problem(disk(4), "primal", seeds=[0])
    for name in OPTIMIZERS:
        allowed = ", ".join(DEFAULTS[name]) or "none"
        with pytest.raises(ValueError, match=rf"{name}: unknown parameter\(s\) 'bogus'; allowed: {allowed}"):
            OPTIMIZERS[name](g, x0, None, bogus=1)
        with pytest.raises(ValueError, match=r"x0 must be \[B, n_free\] with B >= 1 and n_free="):
            OPTIMIZERS[name](g, x0[:, :-1])
        with pytest.raises(ValueError, match="x0 must be a floating point tensor"):
            OPTIMIZERS[name](g, x0[0])
        with pytest.raises(TypeError, match="options must be a fftorch.LBFGSOptions"):
            OPTIMIZERS[name](g, x0, {"max_iter": 3})
        with pytest.raises(TypeError, match="graph must be a fftorch.Graph"):
            OPTIMIZERS[name](None, x0)
    bad = [
        ("adam", {"lr": 0.0}, "lr must be a positive finite number"),
        ("adam", {"lr": float("nan")}, "lr must be a positive"),
        ("adam", {"iters": 0}, "iters must be a positive int"),
        ("adam", {"iters": 2.5}, "iters must be a positive int"),
        ("smooth", {"mode": "sor"}, 'Invalid mode "sor"'),
        ("smooth", {"tol": -1.0}, "tol must be a non-negative"),
        ("smooth", {"iters": True}, "iters must be a positive int"),
        ("newton", {"cg_iter": 0}, "cg_iter must be a positive int"),
        ("newton", {"max_iter": -3}, "max_iter must be a positive int"),
        ("scipy-lbfgsb", {"maxls": 0}, "maxls must be a positive int"),
        ("scipy-lbfgsb", {"gtol": "x"}, "gtol must be a non-negative"),
        ("gd", {"chunk_size": 0}, "chunk_size must be a positive int"),
    ]
    for name, params, message in bad:
        with pytest.raises(ValueError, match=message):
            OPTIMIZERS[name](g, x0, None, **params)
    with pytest.raises(ValueError, match=r"scipy-lbfgsb: L-BFGS-B needs history_size \(maxcor\) >= 1, got 0"):
        OPTIMIZERS["scipy-lbfgsb"](g, x0, LBFGSOptions(history_size=0))
    with pytest.raises(ValueError, match='Invalid smoothing mode "x"'):
        g.smoothing_classes("x")


# -- gd: L-BFGS with m = 0 --------------------------------------------------------------------------
def test_history_zero_options_and_torch_rejects_it():
    assert LBFGSOptions(history_size=0).history_size == 0
    with pytest.raises(ValueError, match="history_size must be >= 0, got -1"):
        LBFGSOptions(history_size=-1)
    x0 = torch.zeros(2, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"torch.optim.LBFGS needs history_size >= 1, got 0"):
        torch_lbfgs(lambda x: ((x * x).sum(1), 2 * x), x0, LBFGSOptions(history_size=0))


def test_gd_hand_computation_on_a_quadratic():
    """f = sum a x^2 / 2: iteration 1 is x0 - g0 (first step 1 as |g|_1 < 1), iteration 2 is x1 - gamma g1."""
    a = torch.tensor([0.5, 1.0, 1.5], dtype=torch.float64)

    def quad(x):
        return 0.5 * (a * x * x).sum(1), a * x

    x0 = torch.tensor([[0.2, -0.1, 0.15]], dtype=torch.float64)
    f0, g0 = quad(x0)
    assert g0.abs().sum() < 1  # so that the first step min(1, 1/|g|_1) is 1
    x1 = x0 - g0
    f1, g1 = quad(x1)
    d0 = -g0
    assert f1 <= f0 + 1e-4 * (g0 * d0).sum() and (g1 * d0).sum().abs() <= 0.9 * (g0 * d0).sum().abs()  # strong Wolfe at t = 1
    r1 = fftorch.lbfgs(quad, x0, LBFGSOptions(history_size=0, max_iter=1))
    assert torch.equal(r1.x, x1) and r1.nfev.item() == 2 and r1.nit.item() == 1
    s, y = x1 - x0, g1 - g0
    gamma = (s * y).sum() / (y * y).sum()
    d1 = -gamma * g1
    x2 = x1 + d1
    f2, g2 = quad(x2)
    assert f2 <= f1 + 1e-4 * (g1 * d1).sum() and (g2 * d1).sum().abs() <= 0.9 * (g1 * d1).sum().abs()  # t = 1 accepted
    r2 = fftorch.lbfgs(quad, x0, LBFGSOptions(history_size=0, max_iter=2, max_eval=20))
    assert torch.allclose(r2.x, x2, rtol=0, atol=1e-15)
    m1 = fftorch.lbfgs(quad, x0, LBFGSOptions(history_size=1, max_iter=2, max_eval=20))
    assert (m1.x - r2.x).abs().max() > 1e-6  # m = 1 takes another second step


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_gd_first_iteration_is_a_wolfe_step_along_minus_g(kind):
    g, _, _, x0 = problem(annulus(4), kind, seeds=range(4))
    objective, _ = field_objective(g, LBFGS_FORM)  # the form of gd's torch path
    options = LBFGSOptions(max_iter=1, max_eval=50)  # the line search is not cut short by max_eval
    one = OPTIMIZERS["gd"](g, x0, options)
    f0, g0 = objective(x0)
    f1, g1 = objective(one.x)
    t = ((one.x - x0) * -g0).sum(1) / (g0 * g0).sum(1)  # the step length along d = -g
    assert (t > 0).all()
    assert torch.allclose(one.x, x0 - t[:, None] * g0, rtol=0, atol=1e-13)
    gtd = -(g0 * g0).sum(1)
    assert (f1 <= f0 + 1e-4 * t * gtd).all() and ((g1 * -g0).sum(1).abs() <= 0.9 * gtd.abs()).all()
    # the first iteration of L-BFGS is the same for every history size, and follows torch.optim.LBFGS
    assert (one.nfev > 2).any()  # the line search took more than the first trial somewhere
    m1 = fftorch.lbfgs(objective, x0, dataclasses.replace(options, history_size=1))
    assert_same_rows(one, m1, slice(None), slice(None))
    ref = torch_lbfgs(objective, x0, dataclasses.replace(options, history_size=1))
    assert torch.allclose(one.x, ref.x, rtol=0, atol=1e-12) and torch.equal(one.nfev, ref.nfev)


def test_gd_is_lbfgs_with_history_zero():
    g, _, _, x0 = problem(disk(5), "dual", seeds=range(5))
    objective, _ = field_objective(g, LBFGS_FORM)  # the form of gd's torch path
    gd = OPTIMIZERS["gd"](g, x0, LBFGSOptions(history_size=7))  # the history is forced to 0
    ref = fftorch.lbfgs(objective, x0, LBFGSOptions(history_size=0))
    assert_same_rows(gd, ref, slice(None), slice(None))
    for chunk in (1, 2):
        assert_same_rows(OPTIMIZERS["gd"](g, x0, None, chunk_size=chunk), gd, slice(None), slice(None))
    m1 = fftorch.lbfgs(objective, x0, LBFGSOptions(history_size=1))
    assert (gd.x - m1.x).abs().max() > 1e-3 and gd.nit.sum() > m1.nit.sum()
    lim = OPTIMIZERS["gd"](g, x0, LBFGSOptions(max_iter=5, max_eval=100))
    assert lim.status_names() == ["max_iter"] * 5


# -- adam -----------------------------------------------------------------------------------------
def test_adam_stacking_is_exact_and_converged_seeds_freeze():
    g, _, _, x0 = problem(grid(4, 4), "primal", seeds=range(8))
    batch = OPTIMIZERS["adam"](g, x0, LBFGSOptions(tolerance_grad=1e-6), iters=3000)
    for k in range(8):
        assert_same_rows(OPTIMIZERS["adam"](g, x0[k : k + 1], LBFGSOptions(tolerance_grad=1e-6), iters=3000), batch, slice(0, 1), slice(k, k + 1))
    assert batch.status_names() == ["converged_grad"] * 8 and (batch.grad_norm <= 1e-6).all()
    assert len(set(batch.nit.tolist())) > 1 and torch.equal(batch.nfev, batch.nit + 1)
    # a converged seed is frozen where it stopped: a larger budget changes nothing
    longer = OPTIMIZERS["adam"](g, x0, LBFGSOptions(tolerance_grad=1e-6), iters=5000)
    assert_same_rows(longer, batch, slice(None), slice(None))
    short = OPTIMIZERS["adam"](g, x0, None, iters=10)
    assert short.status_names() == ["max_iter"] * 8 and short.nit.tolist() == [10] * 8


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("name,params", [("adam", {"iters": 100}), ("smooth", {"iters": 100})])
@pytest.mark.parametrize("mesh,kind", [("duck_coarse", "dual"), ("torus_coarse", "primal")])
def test_repeats_bitwise_on_cuda(name, params, mesh, kind):
    """Adam's objective (the per-node form, its constants summed on the CPU) and smoothing's
    class sums are sparse products, with no atomic sum: on CUDA the same batch gives bitwise the
    same run twice (the README's statement; smoothing's ``grad_norm`` is the edge form's, whose
    gradient scatters, so within rounding), and it agrees with the CPU and with a seed alone
    within rounding."""
    g = fftorch.build_graph(fftorch.load_mesh(mesh), kind)
    x0 = fftorch.initial_field(g, "random", range(8))[:, g.free_index]
    gpu, x0_gpu = g.to("cuda"), x0.to("cuda")
    first = OPTIMIZERS[name](gpu, x0_gpu, None, **params)
    again = OPTIMIZERS[name](gpu, x0_gpu, None, **params)
    for field in ("x", "fun", "nit", "nfev", "status") + (("grad_norm",) if name == "adam" else ()):
        assert torch.equal(getattr(first, field), getattr(again, field)), field
    assert torch.allclose(first.grad_norm, again.grad_norm, rtol=1e-10, atol=1e-12)
    alone = OPTIMIZERS[name](gpu, x0_gpu[3:4], None, **params)
    assert torch.allclose(alone.x, first.x[3:4], rtol=0, atol=1e-8)
    cpu = OPTIMIZERS[name](g, x0, None, **params)
    assert torch.allclose(first.x.cpu(), cpu.x, rtol=0, atol=1e-8) and torch.allclose(first.fun.cpu(), cpu.fun, rtol=1e-10)


# -- smooth ---------------------------------------------------------------------------------------
def naive_sweep(g, theta, mode):
    """One sweep with Python loops over nodes: the reference for the vectorised smoothing."""
    nb = {i: [] for i in range(g.n_nodes)}
    for i, j in g.edge_index.T.tolist():
        nb[i].append(j)
        nb[j].append(i)
    colour = g.free_colouring().tolist()
    old = theta.tolist()
    new = list(old)
    order = sorted((c, i) for i, c in enumerate(colour) if c >= 0) if mode == "gauss-seidel" else [(0, i) for i in range(g.n_nodes) if colour[i] >= 0]
    for _, i in order:
        src = new if mode == "gauss-seidel" else old
        z = sum(complex(math.cos(4 * src[j]), math.sin(4 * src[j])) for j in nb[i])
        step = math.atan2((z * complex(math.cos(4 * src[i]), -math.sin(4 * src[i]))).imag, (z * complex(math.cos(4 * src[i]), -math.sin(4 * src[i]))).real) / 4
        new[i] = src[i] + step
    return torch.tensor(new, dtype=theta.dtype)


@pytest.mark.parametrize("mode", ["gauss-seidel", "jacobi"])
@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_smooth_sweep_matches_naive_loop(mode, kind):
    g, _, to_full, x0 = problem(annulus(4), kind, seeds=[3])
    r = OPTIMIZERS["smooth"](g, x0, None, mode=mode, iters=1)
    ref = naive_sweep(g, to_full(x0)[0], mode)
    assert torch.allclose(to_full(r.x)[0], ref, rtol=0, atol=1e-12)
    assert r.status_names() == ["max_iter"] and r.nit.tolist() == [1]


def test_colouring_is_proper_and_cached():
    for mesh in (disk(6), annulus(5)):
        for kind in ("primal", "dual"):
            g = fftorch.build_graph(mesh, kind)
            col = g.free_colouring()
            assert g.free_colouring() is col and g.smoothing_classes() is g.smoothing_classes()
            assert (col[g.free] >= 0).all() and (col[g.boundary] == -1).all()
            i, j = g.edge_index
            both = g.free[i] & g.free[j]
            assert not (col[i][both] == col[j][both]).any()
            assert int(col.max()) + 1 <= int(torch.bincount(g.edge_index.reshape(-1)).max()) + 1  # greedy bound
            classes = g.smoothing_classes()
            assert sorted(torch.cat([c[0] for c in classes]).tolist()) == g.free_index.tolist()


def column_sweeps(g, x0, sweeps, mode="gauss-seidel"):
    """Smoothing sweeps on the row-per-seed layout ``[W, N]`` with ``index_add_`` into each class:
    the vectorised formulation the node-major solver replaced, kept here as its reference."""
    from fftorch.solvers.smooth import _atan2

    theta = field_objective(g)[1](x0)
    c, s = torch.cos(4 * theta), torch.sin(4 * theta)
    deg = torch.bincount(g.edge_index.reshape(-1), minlength=g.n_nodes).to(x0.dtype)
    for _ in range(sweeps):
        for nodes, src, dst in g.smoothing_classes(mode):
            cj, sj = c[:, src], s[:, src]
            if g.is_surface:
                i = nodes[dst]
                rho = g.transport[g.edge_ids(i, src)].to(torch.float64)
                rho = torch.where(i < src, rho, -rho)
                tc, ts = torch.cos(4.0 * rho).to(x0.dtype), torch.sin(4.0 * rho).to(x0.dtype)
                cj, sj = cj * tc - sj * ts, sj * tc + cj * ts
            zc = torch.zeros(len(theta), len(nodes), dtype=x0.dtype).index_add_(1, dst, cj)
            zs = torch.zeros(len(theta), len(nodes), dtype=x0.dtype).index_add_(1, dst, sj)
            ci, si = c[:, nodes], s[:, nodes]
            step = _atan2(zs * ci - zc * si, zc * ci + zs * si) / 4
            guard = (64 * torch.finfo(x0.dtype).eps * deg[nodes]).square()
            new = theta[:, nodes] + torch.where(zc * zc + zs * zs > guard, step, torch.zeros_like(step))
            theta[:, nodes], c[:, nodes], s[:, nodes] = new, torch.cos(4 * new), torch.sin(4 * new)
    return theta[:, g.free_index]


@pytest.mark.parametrize("name,kind", [("duck_coarse", "primal"), ("duck_coarse", "dual"), ("torus_coarse", "primal"), ("bumps_coarse", "dual")])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("mode", ["gauss-seidel", "jacobi"])
def test_smooth_sums_in_index_add_order_bitwise(name, kind, dtype, mode):
    """The node-major sweep (class blocks of rows, CSR sums) gives the bits of the row-per-seed
    sweep with ``index_add_`` into each class, on planar graphs and surfaces, in both modes."""
    g = fftorch.build_graph(fftorch.load_mesh(name), kind).to(dtype=dtype)
    x0 = fftorch.initial_field(g, "random", range(5))[:, g.free_index].to(dtype)
    r = OPTIMIZERS["smooth"](g, x0, None, mode=mode, iters=6, tol=0.0)
    assert r.status_names() == ["max_iter"] * 5
    assert torch.equal(r.x, column_sweeps(g, x0, 6, mode))


def test_smooth_gauss_seidel_never_raises_the_energy():
    g, objective, _, x0 = problem(disk(5), "dual", seeds=range(4))
    energies = torch.stack([OPTIMIZERS["smooth"](g, x0, None, iters=k).fun for k in range(1, 8)])
    assert (energies[1:] <= energies[:-1] + 1e-12).all()


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_smooth_fixed_point_is_a_critical_point(kind):
    """At convergence sum_j sin(4 (theta_j - theta_i)) = 0 at every free node: zero gradient."""
    g, _, _, x0 = problem(annulus(4), kind, seeds=range(2))
    r = OPTIMIZERS["smooth"](g, x0, None, tol=1e-13, iters=20000)
    assert r.status_names() == ["converged_change"] * 2
    assert (r.grad_norm < 1e-10).all()


def test_smooth_keeps_the_angle_where_the_average_is_undefined():
    """Hexagonal fan: the six boundary crosses cancel, so the centre's 4-fold sum is 0."""
    g, _, _, x0 = problem(fan(6), "primal", seeds=range(3))
    assert g.n_free == 1
    for mode in ("gauss-seidel", "jacobi"):
        r = OPTIMIZERS["smooth"](g, x0, None, mode=mode)
        assert torch.equal(r.x, x0) and r.status_names() == ["converged_change"] * 3 and r.nit.tolist() == [1] * 3


# -- newton ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_hessian_vector_product_against_autograd_and_differences(kind):
    g = fftorch.build_graph(annulus(4), kind)
    gen = torch.Generator().manual_seed(1)
    theta = torch.rand(3, g.n_nodes, generator=gen, dtype=torch.float64) * 2
    v = torch.randn(3, g.n_nodes, generator=gen, dtype=torch.float64)
    hv = hessian_vector_product(theta, v, g)
    t = theta.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(fftorch.energy(t, g).sum(), t, create_graph=True)
    (ref,) = torch.autograd.grad((grad * v).sum(), t)
    assert torch.allclose(hv, ref, rtol=1e-12, atol=1e-10)
    h = 1e-5
    fd = (energy_and_grad(theta + h * v, g)[1] - energy_and_grad(theta - h * v, g)[1]) / (2 * h)
    assert torch.allclose(hv, fd, rtol=0, atol=1e-6 * hv.abs().max().item())
    assert torch.allclose(hessian_vector_product(theta[0], v[0], g), hv[0], rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="v must be"):
        hessian_operator(theta, g)(v[:, :-1])


def dense_free_hessian(g, x):
    """Dense Hessian of the energy over the free nodes by autograd (tiny meshes only)."""
    _, to_full = field_objective(g)
    return torch.autograd.functional.hessian(lambda y: fftorch.energy(to_full(y[None]), g).sum(), x)


def test_steihaug_cg_rules():
    gen = torch.Generator().manual_seed(0)
    q = torch.linalg.qr(torch.randn(6, 6, generator=gen, dtype=torch.float64))[0]
    spd = q @ torch.diag(torch.tensor([1.0, 2, 3, 4, 5, 6], dtype=torch.float64)) @ q.T
    indefinite = q @ torch.diag(torch.tensor([-5.0, -4, -3, 1, 2, 3], dtype=torch.float64)) @ q.T
    g = torch.randn(2, 6, generator=gen, dtype=torch.float64)
    # SPD, enough steps: the Newton step to the forcing tolerance
    p = _steihaug_cg(lambda v: v @ spd, g, 50)
    res = (p @ spd + g).norm(dim=1)
    gn = g.norm(dim=1)
    assert (res <= torch.clamp(gn.sqrt(), max=0.5) * gn).all()
    # negative curvature along -g at the first step: steepest descent
    g_neg = (q[:, 0] * 3)[None].expand(2, -1).clone()  # an eigenvector of eigenvalue -5
    assert torch.equal(_steihaug_cg(lambda v: v @ indefinite, g_neg, 50), -g_neg)
    # rows are independent: one row alone gives the same direction
    both = _steihaug_cg(lambda v: v @ indefinite, g, 50)
    assert torch.equal(_steihaug_cg(lambda v: v @ indefinite, g[1:], 50), both[1:])
    assert ((both * g).sum(1) < 0).all()  # a descent direction even for an indefinite matrix


@pytest.mark.parametrize("mesh,kind", [("disk", "primal"), ("annulus", "dual"), ("grid", "dual")])
def test_newton_converges_to_a_local_minimum(mesh, kind):
    g, objective, _, x0 = problem(MESHES[mesh](), kind, seeds=range(3))
    r = OPTIMIZERS["newton"](g, x0, LBFGSOptions(tolerance_change=0.0, tolerance_grad=1e-9))
    assert r.status_names() == ["converged_grad"] * 3 and (r.grad_norm <= 1e-9).all()
    assert (r.nit < DEFAULTS["newton"]["max_iter"]).all()
    _, to_full = field_objective(g)
    eye = torch.zeros(g.n_free, g.n_nodes, dtype=torch.float64)
    eye[torch.arange(g.n_free), g.free_index] = 1
    for k in range(3):
        # the dense free Hessian from the operator Newton uses (one batched product, a column per row)
        op = hessian_operator(to_full(r.x[k : k + 1]).expand(g.n_free, -1), g)
        hess = op(eye)[:, g.free_index]
        if k == 0:  # equals the autograd Hessian
            assert torch.allclose(hess, dense_free_hessian(g, r.x[k]), rtol=0, atol=1e-10)
        assert torch.linalg.eigvalsh(hess).min() > -1e-8  # positive semi-definite: a local minimum


def test_newton_statuses():
    g, _, _, x0 = problem(disk(5), "primal", seeds=range(3))
    assert OPTIMIZERS["newton"](g, x0, None, max_iter=2).status_names() == ["max_iter"] * 3
    opt = OPTIMIZERS["newton"](g, x0, LBFGSOptions(tolerance_change=0.0, tolerance_grad=1e-10))
    again = OPTIMIZERS["newton"](g, opt.x, LBFGSOptions(tolerance_grad=1e-6))
    assert again.status_names() == ["converged_grad"] * 3 and again.nit.tolist() == [0] * 3 and again.nfev.tolist() == [1] * 3
    assert torch.equal(again.x, opt.x)


# -- scipy-lbfgsb ---------------------------------------------------------------------------------
def test_scipy_matches_a_direct_scipy_call_and_numpy_energy():
    g, objective, _, x0 = problem(annulus(4), "primal", seeds=range(3))
    fg = numpy_objective(g)
    f, grad = objective(x0)
    for k in range(3):
        e, gr = fg(x0[k].numpy())
        assert abs(e - f[k].item()) < 1e-10 and np.allclose(gr, grad[k].numpy(), atol=1e-10)
    r = OPTIMIZERS["scipy-lbfgsb"](g, x0, LBFGSOptions(history_size=5, max_iter=300))
    direct = scipy.optimize.minimize(fg, x0[1].numpy(), jac=True, method="L-BFGS-B", options=dict(maxcor=5, maxiter=300, ftol=2.2e-9, gtol=1e-5))
    assert np.array_equal(r.x[1].numpy(), direct.x) and r.nit[1] == direct.nit and r.nfev[1] == direct.nfev
    assert r.converged.all()
    lim = OPTIMIZERS["scipy-lbfgsb"](g, x0, LBFGSOptions(max_iter=3))
    assert lim.status_names() == ["max_iter"] * 3


def test_scipy_status_mapping():
    class R:
        def __init__(self, message):
            self.message = message

    ok = np.zeros(3)
    cases = {
        "CONVERGENCE: NORM OF PROJECTED GRADIENT <= PGTOL": "converged_grad",
        "CONVERGENCE: NORM_OF_PROJECTED_GRADIENT_<=_PGTOL": "converged_grad",
        "CONVERGENCE: RELATIVE REDUCTION OF F <= FACTR*EPSMCH": "converged_change",
        "CONVERGENCE: REL_REDUCTION_OF_F_<=_FACTR*EPSMCH": "converged_change",
        "STOP: TOTAL NO. OF ITERATIONS REACHED LIMIT": "max_iter",
        "STOP: TOTAL NO. OF F,G EVALUATIONS EXCEEDS LIMIT": "max_eval",
        "ABNORMAL: ": "line_search_failed",
        "ABNORMAL_TERMINATION_IN_LNSRCH": "line_search_failed",
        "WARNING: ROUNDING ERRORS PREVENT PROGRESS": "line_search_failed",
    }
    for message, name in cases.items():
        assert STATUS[scipy_status(R(message), 1.0, ok)] == name, message
    assert STATUS[scipy_status(R("CONVERGENCE: NORM OF PROJECTED GRADIENT <= PGTOL"), float("nan"), ok)] == "non_finite"


def test_scipy_baseline_script_uses_the_package(tmp_mesh, capsys):
    m = grid(3, 3)
    path = tmp_mesh("g.obj", m.vertices, m.faces)
    script = runpy.run_path(str(Path(__file__).resolve().parents[1] / "scripts" / "scipy_baseline.py"), run_name="scipy_baseline")
    assert script["numpy_objective"] is numpy_objective
    assert script["main"]([str(path), "--seeds", "2"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("scipy L-BFGS-B: 2 seeds, solve ") and "mean energy" in out
