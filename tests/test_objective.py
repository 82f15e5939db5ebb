"""The objective of the free angles in both forms: against the naive loop, against each other on
the shipped models (near minima too, where the per-node form's rounding matters), rows
independent, dtypes and devices, and graphs without free or without fixed nodes."""

import dataclasses

import numpy as np
import pytest
import torch

import fftorch
from fftorch.mesh import mesh_from_arrays
from fftorch.solvers import objective as objective_module
from fftorch.solvers.objective import OBJECTIVE_FORMS, field_objective
from _meshes import annulus, disk, grid
from test_energy import naive_energy, naive_full, naive_grad

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("kind", ["primal", "dual"])
@pytest.mark.parametrize("form", OBJECTIVE_FORMS)
def test_both_forms_match_the_naive_loop(kind, form):
    g = fftorch.build_graph(annulus(3), kind)
    x = torch.rand(3, g.n_free, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 4 - 2
    theta = naive_full(x, g)
    e, grad = field_objective(g, form)[0](x)
    assert torch.allclose(e, naive_energy(theta, g), rtol=1e-12, atol=1e-10)
    assert torch.allclose(grad, naive_grad(theta, g)[:, g.free_index], rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("kind", ["primal", "dual"])
@pytest.mark.parametrize("name", fftorch.data.shipped_models())
def test_the_forms_agree_on_the_shipped_models_near_minima_too(name, kind):
    """Random starts and L-BFGS minima: energies within 4e-16 per edge (the per-node terms are
    formed before the sum), gradients within 1e-13."""
    g = fftorch.build_graph(fftorch.load_mesh(name), kind)
    start = fftorch.initial_field(g, "random", range(3))[:, g.free_index]
    end = fftorch.solve(g, "lbfgs", "random", seeds=range(3), options=fftorch.LBFGSOptions(max_iter=300)).theta[:, g.free_index]
    gather, free = field_objective(g, "gather")[0], field_objective(g, "free")[0]
    for x in (start, end):
        (e1, g1), (e2, g2) = gather(x), free(x)
        assert (e1 - e2).abs().max() <= 4e-16 * g.n_edges
        assert (g1 - g2).abs().max() <= 1e-13


@pytest.mark.parametrize("kind", ["primal", "dual"])  # the CSR product's sums and the column gathers'
def test_free_form_rows_are_independent_bitwise(kind):
    g = fftorch.build_graph(fftorch.load_mesh("duck_coarse"), kind)
    objective = field_objective(g, "free")[0]
    x = fftorch.initial_field(g, "random", range(9))[:, g.free_index]
    e, grad = objective(x)
    for k in (0, 4, 8):
        ek, gk = objective(x[k : k + 1])
        assert torch.equal(ek, e[k : k + 1]) and torch.equal(gk, grad[k : k + 1])
    perm = torch.tensor([5, 2, 8, 0, 1, 3, 7, 4, 6])
    ep, gp = objective(x[perm])
    assert torch.equal(ep, e[perm]) and torch.equal(gp, grad[perm])
    assert torch.equal(objective.gradient(x), grad)  # the gradient alone is the same bits


@pytest.mark.parametrize("name", ["duck_coarse", "annulus030_coarse", "gear_coarse"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_column_gathers_give_the_csr_products_bits(name, dtype):
    """On a dual graph (at most 3 free neighbours per node) the neighbour sums are column gathers
    from a padded table, in the CSR's order: the energy and gradient are the product's, bit for bit."""
    g = fftorch.build_graph(fftorch.load_mesh(name), "dual").to(dtype=dtype)
    gathers = field_objective(g, "free")[0]
    csr = objective_module._FreeObjective(g, gather_degree=0)  # the CSR product, whatever the degree
    assert gathers._constants(dtype)[5] is not None and csr._constants(dtype)[5] is None
    x = fftorch.initial_field(g, "random", range(5))[:, g.free_index].to(dtype)
    for point in (x, x[2:3], torch.zeros_like(x)):
        (e1, g1), (e2, g2) = gathers(point), csr(point)
        assert torch.equal(e1, e2) and torch.equal(g1, g2)


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_the_neighbour_table_lists_each_nodes_free_neighbours(kind):
    g = fftorch.build_graph(fftorch.load_mesh("duck_coarse"), kind)
    table = field_objective(g, "free")[0]._constants(torch.float64)[5]
    local = {int(v): k for k, v in enumerate(g.free_index)}
    naive = [set() for _ in local]
    for a, b in g.edge_index.T.tolist():
        if a in local and b in local:
            naive[local[a]].add(local[b])
            naive[local[b]].add(local[a])
    most = max(map(len, naive))
    if most > objective_module.GATHER_DEGREE:  # a primal graph: the CSR product
        assert kind == "primal" and table is None
        return
    assert kind == "dual" and table.shape == (most, len(naive))
    for node, expected in enumerate(naive):
        listed = [int(v) for v in table[:, node]]
        real = [v for v in listed if v != len(naive)]
        assert real == sorted(expected) and listed == real + [len(naive)] * (most - len(real))


@pytest.mark.parametrize("name,kind", [("duck_coarse", "primal"), ("duck_coarse", "dual"), ("torus_coarse", "primal"), ("bumps_coarse", "dual")])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_node_major_gradient_is_the_gradient_transposed_bitwise(name, kind, dtype):
    """Adam's node-major gradient ``[n, W]``: the same bits as the row-major one, on planar graphs
    and surfaces, and a column's values never depend on the other columns."""
    g = fftorch.build_graph(fftorch.load_mesh(name), kind).to(dtype=dtype)
    objective = field_objective(g, "free")[0]
    x = fftorch.initial_field(g, "random", range(7))[:, g.free_index].to(dtype)
    grad = objective(x)[1]
    xt = x.T.contiguous()
    assert torch.equal(objective.gradient_t(xt), grad.T)
    assert torch.equal(objective.gradient_t(xt[:, 3:4].contiguous()), grad.T[:, 3:4])
    perm = torch.tensor([6, 2, 0, 5, 1, 3, 4])
    assert torch.equal(objective.gradient_t(xt[:, perm].contiguous()), grad.T[:, perm])


def test_free_form_dtypes_and_devices(device, dtype):
    g = fftorch.build_graph(disk(4), "dual").to(device=device)
    x = fftorch.initial_field(g, "random", range(2))[:, g.free_index].to(device=device, dtype=dtype)
    e, grad = field_objective(g, "free")[0](x)
    assert e.dtype == grad.dtype == dtype and e.device.type == grad.device.type == torch.device(device).type
    e64, g64 = field_objective(g, "gather")[0](x.double())
    tol = 1e-9 if dtype == torch.float64 else 2e-3
    assert torch.allclose(e.double().cpu(), e64.cpu(), rtol=tol, atol=tol) and torch.allclose(grad.double().cpu(), g64.cpu(), rtol=tol, atol=tol * 10)


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_graphs_without_free_or_fixed_nodes(kind):
    tri = mesh_from_arrays(np.array([[0, 0], [1, 0], [0, 1.0]]), np.array([[0, 1, 2]]))
    g = fftorch.build_graph(tri, kind)  # every node fixed
    x = torch.zeros(2, 0, dtype=torch.float64)
    assert torch.equal(field_objective(g, "free")[0](x)[0], field_objective(g, "gather")[0](x)[0])
    g = fftorch.build_graph(grid(3, 3), kind)
    g_free = dataclasses.replace(g, boundary=torch.zeros_like(g.boundary))  # no fixed node: no boundary sums
    assert g_free.n_free == g.n_nodes
    x = torch.rand(2, g_free.n_free, dtype=torch.float64)
    (e1, g1), (e2, g2) = field_objective(g_free, "gather")[0](x), field_objective(g_free, "free")[0](x)
    assert torch.allclose(e1, e2, rtol=1e-13) and torch.allclose(g1, g2, atol=1e-13)


def test_unknown_form():
    with pytest.raises(ValueError, match='Invalid objective form "edges"'):
        field_objective(fftorch.build_graph(disk(3), "primal"), "edges")


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_torch_path_lbfgs_on_the_free_form_is_per_seed(kind):
    """The torch path's L-BFGS (which evaluates the per-node form): a seed alone, in a batch, in
    any working set and in any order gives bitwise the same run."""
    g = fftorch.build_graph(fftorch.load_mesh("duck_coarse"), kind)
    options = fftorch.LBFGSOptions(max_iter=40)
    batch = fftorch.solve(g, "lbfgs", "random", seeds=range(6), options=options, backend="torch", chunk_size=None)
    for k in (0, 3, 5):
        alone = fftorch.solve(g, "lbfgs", "random", seeds=[k], options=options, backend="torch")
        assert torch.equal(alone.theta[0], batch.theta[k]) and alone.iterations[0] == batch.iterations[k]
    chunked = fftorch.solve(g, "lbfgs", "random", seeds=[5, 2, 0, 4, 1, 3], options=options, backend="torch", chunk_size=2)
    assert torch.equal(chunked.theta, batch.theta[[5, 2, 0, 4, 1, 3]])
