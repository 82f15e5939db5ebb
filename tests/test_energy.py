"""The energy: naive loop reference, both vectorised forms, autograd, gradcheck, dtypes, devices."""

import math

import pytest
import torch

import fftorch
from fftorch.energy import energy_and_grad
from _meshes import annulus, disk


def naive_energy(theta, graph):
    """Plain loop over edges, in Python floats: sum 2 (1 - cos(4 ti - 4 tj))."""
    out = []
    for row in theta.tolist():
        out.append(sum(2 * (1 - math.cos(4 * row[i] - 4 * row[j])) for i, j in graph.edge_index.T.tolist()))
    return torch.tensor(out, dtype=torch.float64)


def naive_grad(theta, graph):
    g = torch.zeros_like(theta, dtype=torch.float64)
    for b, row in enumerate(theta.tolist()):
        for i, j in graph.edge_index.T.tolist():
            s = 8 * math.sin(4 * row[i] - 4 * row[j])
            g[b, i] += s
            g[b, j] -= s
    return g


def random_theta(graph, b, seed=0, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(b, graph.n_nodes, generator=gen, dtype=torch.float64) * 4 - 2).to(dtype)


@pytest.mark.parametrize("kind", ["primal", "dual"])
@pytest.mark.parametrize("form", ["gather", "sparse"])
def test_energy_and_grad_match_naive_loop(kind, form):
    g = fftorch.build_graph(annulus(3), kind)
    theta = random_theta(g, 3)
    ref_e, ref_g = naive_energy(theta, g), naive_grad(theta, g)
    assert torch.allclose(fftorch.energy(theta, g, form), ref_e, rtol=1e-12, atol=1e-10)
    e, grad = energy_and_grad(theta, g, form)
    assert torch.allclose(e, ref_e, rtol=1e-12, atol=1e-10)
    assert torch.allclose(grad, ref_g, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_analytic_gradient_equals_autograd(kind):
    g = fftorch.build_graph(disk(5), kind)
    theta = random_theta(g, 4).requires_grad_(True)
    fftorch.energy(theta, g).sum().backward()
    _, grad = energy_and_grad(theta, g)
    assert torch.allclose(theta.grad, grad, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("form", ["gather", "sparse"])
def test_gradcheck_float64(form):
    g = fftorch.build_graph(disk(2), "primal")
    theta = random_theta(g, 2).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: fftorch.energy(t, g, form), (theta,))
    assert torch.autograd.gradgradcheck(lambda t: fftorch.energy(t, g, "gather"), (theta,))


def test_batch_rows_independent_and_shapes():
    g = fftorch.build_graph(disk(4), "dual")
    theta = random_theta(g, 5)
    e = fftorch.energy(theta, g)
    assert e.shape == (5,)
    for b in range(5):
        assert fftorch.energy(theta[b], g).shape == (1,)
        assert torch.equal(fftorch.energy(theta[b : b + 1], g), e[b : b + 1])


def test_energy_is_invariant_under_quarter_turns():
    g = fftorch.build_graph(disk(4), "primal")
    theta = random_theta(g, 2)
    k = torch.randint(-3, 4, theta.shape, generator=torch.Generator().manual_seed(1)).double()
    assert torch.allclose(fftorch.energy(theta + k * math.pi / 2, g), fftorch.energy(theta, g), rtol=1e-10)


def test_dtypes_and_devices(device, dtype):
    g64 = fftorch.build_graph(disk(5), "primal")
    g = g64.to(device=device, dtype=dtype)
    theta64 = random_theta(g64, 3)
    theta = theta64.to(device=device, dtype=dtype)
    for form in ("gather", "sparse"):
        e, grad = energy_and_grad(theta, g, form)
        assert e.dtype == dtype and grad.dtype == dtype and e.device.type == torch.device(device).type
        eps = torch.finfo(dtype).eps
        ref = fftorch.energy(theta64, g64)
        assert torch.allclose(e.double().cpu(), ref, rtol=0, atol=100 * eps * g.n_edges)


def test_module_is_a_loss(device):
    g = fftorch.build_graph(disk(4), "primal")
    loss = fftorch.FrameFieldEnergy(g)
    names = {n for n, _ in loss.named_buffers()}
    assert {"edge_index", "boundary", "boundary_angle"} <= names
    loss = loss.to(device=device, dtype=torch.float32)
    assert loss.edge_index.device.type == torch.device(device).type
    assert loss.boundary_angle.dtype == torch.float32
    theta = random_theta(g, 2, dtype=torch.float32).to(device).requires_grad_(True)
    out = loss(theta)
    assert out.shape == (2,) and out.dtype == torch.float32
    out.sum().backward()
    assert theta.grad is not None and torch.isfinite(theta.grad).all()
    # a tiny optimisation with a standard torch optimiser lowers the energy
    opt = torch.optim.Adam([theta], lr=0.05)
    before = loss(theta).detach()
    for _ in range(30):
        opt.zero_grad()
        loss(theta).sum().backward()
        opt.step()
    assert (loss(theta).detach() < before).all()


def test_input_validation():
    g = fftorch.build_graph(disk(3), "primal")
    with pytest.raises(ValueError, match=rf"theta must be \[N\] or \[B, N\] with N={g.n_nodes}, got \[2, {g.n_nodes - 1}\]"):
        fftorch.energy(torch.zeros(2, g.n_nodes - 1, dtype=torch.float64), g)
    with pytest.raises(TypeError, match="floating point"):
        fftorch.energy(torch.zeros(g.n_nodes, dtype=torch.int64), g)
    with pytest.raises(TypeError, match="torch.Tensor"):
        fftorch.energy([0.0] * g.n_nodes, g)
    with pytest.raises(ValueError, match='Invalid energy form "dense"'):
        fftorch.energy(torch.zeros(g.n_nodes, dtype=torch.float64), g, "dense")
    with pytest.raises(ValueError, match='Invalid energy form "dense"'):
        fftorch.FrameFieldEnergy(g, form="dense")
