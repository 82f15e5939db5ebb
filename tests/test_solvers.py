"""Dedicated solver, initialisations and torch.optim.LBFGS runs."""

import cmath
import math

import numpy as np
import pytest
import torch

import fftorch
from fftorch.init import front_field
from fftorch.solvers.dedicated import solve_dedicated
from fftorch.solvers.objective import field_objective
from fftorch.solvers.torch_lbfgs import torch_lbfgs
from fftorch.solvers.base import LBFGSOptions
from _meshes import annulus, disk, fan, grid


def neighbours(g):
    nb = {i: [] for i in range(g.n_nodes)}
    for i, j in g.edge_index.T.tolist():
        nb[i].append(j)
        nb[j].append(i)
    return nb


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_dedicated_solves_the_relaxed_system(kind):
    """Every free node's relaxed vector is the mean of its neighbours' (checked by a loop)."""
    g = fftorch.build_graph(annulus(5), kind)
    r = solve_dedicated(g)
    assert r.residual < 1e-8
    v = r.vector.numpy()
    nb = neighbours(g)
    for i in torch.nonzero(g.free).reshape(-1).tolist():
        assert np.allclose(v[i] * len(nb[i]), v[nb[i]].sum(axis=0), atol=1e-10)
    b = g.boundary
    assert torch.equal(r.theta[b], g.boundary_angle[b])
    assert torch.allclose(r.vector[b], torch.stack([torch.cos(4 * g.boundary_angle[b]), torch.sin(4 * g.boundary_angle[b])], 1))
    free = g.free
    assert torch.allclose(torch.cos(4 * r.theta[free]) * r.norm[free], r.vector[free, 0], atol=1e-12)


def test_dedicated_lower_energy_than_random_relaxed():
    """The relaxed solution minimises v^T L v: any perturbation of the free vectors raises it."""
    g = fftorch.build_graph(disk(5), "primal")
    r = solve_dedicated(g)
    i, j = g.edge_index

    def quad(v):
        return ((v[i] - v[j]) ** 2).sum()

    base = quad(r.vector)
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        dv = torch.randn(r.vector.shape, generator=gen, dtype=torch.float64) * 1e-3
        dv[g.boundary] = 0
        assert quad(r.vector + dv) > base


def test_dedicated_zero_vector_keeps_an_angle():
    """Hexagonal fan: the six boundary vectors exp(4i phi) cancel, so the centre's relaxed vector is 0."""
    g = fftorch.build_graph(fan(6), "primal")
    r = solve_dedicated(g)
    assert r.norm[0].item() < 1e-12
    assert torch.isfinite(r.theta).all()


def test_dedicated_dtype_device(device, dtype):
    g = fftorch.build_graph(disk(4), "dual").to(device=device, dtype=dtype)
    r = solve_dedicated(g)
    assert r.theta.dtype == dtype and r.theta.device.type == torch.device(device).type


def test_random_init_seed_independent_of_batch(device):
    g = fftorch.build_graph(disk(4), "primal").to(device=device)
    batch = fftorch.initial_field(g, "random", [5, 0, 7, 3])
    for row, s in enumerate([5, 0, 7, 3]):
        assert torch.equal(batch[row], fftorch.initial_field(g, "random", s)[0])
    free = g.free
    assert ((batch[:, free] >= 0) & (batch[:, free] < math.pi / 2)).all()
    assert torch.equal(batch[:, g.boundary], g.boundary_angle[g.boundary].expand(4, -1))
    assert not torch.equal(batch[0], batch[1])
    # the same seed gives the same field on another device and dtype (up to the cast)
    cpu32 = fftorch.initial_field(fftorch.build_graph(disk(4), "primal").to(dtype=torch.float32), "random", 5)
    assert torch.equal(cpu32[0], batch[0].cpu().float())


def naive_front(g):
    """Breadth-first layers with a queue; each node of a layer averages its earlier-set neighbours."""
    nb = neighbours(g)
    theta = {i: g.boundary_angle[i].item() for i in range(g.n_nodes) if g.boundary[i]}
    frontier = set(theta)
    while len(theta) < g.n_nodes:
        layer = {j for i in frontier for j in nb[i] if j not in theta}
        new = {}
        for j in layer:
            z = sum(cmath.exp(4j * theta[k]) for k in nb[j] if k in theta)
            new[j] = math.atan2(z.imag, z.real) / 4
        theta.update(new)
        frontier = set(new)
    return torch.tensor([theta[i] for i in range(g.n_nodes)], dtype=torch.float64)


@pytest.mark.parametrize("kind", ["primal", "dual"])
@pytest.mark.parametrize("make", [grid, disk, annulus])
def test_front_matches_naive(kind, make):
    g = fftorch.build_graph(make(), kind)
    assert torch.allclose(front_field(g), naive_front(g), atol=1e-12)
    assert torch.allclose(fftorch.initial_field(g, "front", [0, 1])[1], naive_front(g), atol=1e-12)


def test_zero_and_dedicated_inits():
    g = fftorch.build_graph(annulus(4), "dual")
    z = fftorch.initial_field(g, "zero", [0, 1])
    assert (z[:, g.free] == 0).all() and torch.equal(z[:, g.boundary], g.boundary_angle[g.boundary].expand(2, -1))
    d = fftorch.initial_field(g, "dedicated", 3)
    assert torch.equal(d[0], solve_dedicated(g).theta)


def test_init_errors():
    g = fftorch.build_graph(disk(3), "primal")
    with pytest.raises(ValueError, match='Invalid init "noise"'):
        fftorch.initial_field(g, "noise")
    with pytest.raises(ValueError, match="non-negative"):
        fftorch.initial_field(g, "random", [-1])
    with pytest.raises(ValueError, match="must not be empty"):
        fftorch.initial_field(g, "random", [])


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_torch_lbfgs_seed_by_seed(kind):
    g = fftorch.build_graph(disk(6), kind)
    objective, to_full = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    res = torch_lbfgs(objective, x0, LBFGSOptions(max_iter=500))
    e0, _ = objective(x0)
    assert (res.fun < e0).all()
    assert res.converged.all() and (res.nit > 0).all() and (res.nfev >= res.nit).all()
    theta = to_full(res.x)
    assert torch.equal(theta[:, g.boundary], g.boundary_angle[g.boundary].expand(3, -1))
    assert (res.grad_norm < 1e-3).all()
    # a seed's run does not depend on the other seeds
    alone = torch_lbfgs(objective, x0[1:2], LBFGSOptions(max_iter=500))
    assert torch.equal(alone.x[0], res.x[1])


def test_torch_lbfgs_limits_and_float32():
    g = fftorch.build_graph(disk(6), "primal").to(dtype=torch.float32)
    objective, _ = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(2))[:, g.free_index]
    res = torch_lbfgs(objective, x0, LBFGSOptions(max_iter=5, max_eval=100))
    assert res.x.dtype == torch.float32
    assert res.nit.tolist() == [5, 5] and res.status_names() == ["max_iter", "max_iter"]
    assert not res.converged.any()
    res = torch_lbfgs(objective, x0, LBFGSOptions(max_iter=100, max_eval=4))
    # torch checks the evaluation limit after each iteration, so the last line search may pass it
    assert (res.nfev >= 4).all() and res.status_names() == ["max_eval", "max_eval"]


def test_options_validation():
    with pytest.raises(ValueError, match="history_size must be >= 0"):
        LBFGSOptions(history_size=-1)
    assert LBFGSOptions(history_size=0).history_size == 0  # gradient descent in fftorch.lbfgs (tests/test_optimizers.py)
    with pytest.raises(ValueError, match='Invalid line_search "armijo"'):
        LBFGSOptions(line_search="armijo")


def test_solve_records():
    g = fftorch.build_graph(annulus(5), "primal")
    r = fftorch.solve(g, "lbfgs", "random", [2, 3], LBFGSOptions(max_iter=300))
    assert r.theta.shape == (2, g.n_nodes) and r.seeds.tolist() == [2, 3]
    assert torch.allclose(r.energy, fftorch.energy(r.theta, g))
    assert torch.equal(r.singularities.count, fftorch.singularities(r.theta, g).count)
    assert r.twist.shape == (2, 1)
    d = fftorch.solve(g, "dedicated", seeds=[0, 1])
    assert d.init is None and d.status == ["solved", "solved"] and d.iterations.tolist() == [0, 0]
    with pytest.raises(ValueError, match=r"unknown method 'sgd'; valid: dedicated, lbfgs, gd, torch-lbfgs, "):
        fftorch.solve(g, "sgd")


@pytest.mark.parametrize("backend", ["torch", "auto"])
def test_lbfgs_from_a_given_start_is_solve_from_that_init(backend):
    """lbfgs_from(graph, initial_field(...)) gives the rows solve() gives from that init."""
    from fftorch.solvers import lbfgs_from

    g = fftorch.build_graph(fftorch.load_mesh("duck_coarse"), "dual")
    ref = fftorch.solve(g, "lbfgs", "random", seeds=range(3), options=fftorch.LBFGSOptions(max_iter=40), backend=backend)
    start = fftorch.initial_field(g, "random", range(3))
    start[:, g.boundary] = 7.0  # replaced by the graph's boundary angles
    theta, res = lbfgs_from(g, start, fftorch.LBFGSOptions(max_iter=40), backend=backend)
    assert torch.equal(theta, ref.theta) and torch.equal(res.nit, ref.iterations)
    with pytest.raises(ValueError, match="backend"):
        lbfgs_from(g, start, backend="gpu")
