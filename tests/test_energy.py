"""The energy: naive loop reference, both vectorised forms, autograd, gradcheck, dtypes, devices,
and the loss module (buffers, reductions, the free-angle mode)."""

import math

import pytest
import torch

import fftorch
from fftorch.energy import FrameFieldEnergy, energy_and_grad, with_boundary
from _meshes import annulus, disk


def naive_energy(theta, graph, edges=None):
    """Plain loop over edges (``graph``'s, or the list ``edges``), in Python floats:
    sum 2 (1 - cos(4 ti - 4 tj))."""
    edges = graph.edge_index.T.tolist() if edges is None else edges
    out = []
    for row in theta.tolist():
        out.append(sum(2 * (1 - math.cos(4 * row[i] - 4 * row[j])) for i, j in edges))
    return torch.tensor(out, dtype=torch.float64)


def naive_full(x, graph, boundary_angle=None):
    """The full field of free angles, entry by entry: fixed nodes at their angle, free ones from x."""
    angle = (graph.boundary_angle if boundary_angle is None else boundary_angle).tolist()
    fixed = graph.boundary.tolist()
    out = []
    for row in x.tolist():
        it = iter(row)
        out.append([angle[k] if fixed[k] else next(it) for k in range(graph.n_nodes)])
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
    loss = fftorch.FrameFieldEnergy(g, free_only=True)
    with pytest.raises(ValueError, match=rf"x must be \[n_free\] or \[B, n_free\] with n_free={g.n_free}, got \[{g.n_nodes}\]"):
        loss(torch.zeros(g.n_nodes, dtype=torch.float64))
    with pytest.raises(TypeError, match="theta must be a floating point tensor"):
        fftorch.FrameFieldEnergy(g)(torch.zeros(g.n_nodes, dtype=torch.int64))


# -- the loss module --------------------------------------------------------------------------------
def test_module_state_dict_holds_the_buffers_and_loads():
    g = fftorch.build_graph(annulus(3), "primal")
    loss = FrameFieldEnergy(g)
    assert set(loss.state_dict()) == {"edge_index", "boundary", "boundary_angle"}
    theta = random_theta(g, 3)
    # another edge list of the same size: the first edge replaced by a copy of the last one
    edges = g.edge_index.T.tolist()
    edges[0] = edges[-1]
    state = loss.state_dict()
    state["edge_index"] = torch.tensor(edges).T.contiguous()
    for form in ("gather", "sparse"):
        other = FrameFieldEnergy(g, form)
        before = other(theta)
        other.load_state_dict(state)
        assert torch.allclose(other(theta), naive_energy(theta, g, edges), rtol=1e-12, atol=1e-10)
        assert not torch.allclose(other(theta), before)


@pytest.mark.parametrize("form", ["gather", "sparse"])
def test_module_sees_in_place_edits_of_its_buffers(form):
    g = fftorch.build_graph(disk(4), "dual")
    theta = random_theta(g, 2)
    loss = FrameFieldEnergy(g, form)
    assert torch.allclose(loss(theta), naive_energy(theta, g), rtol=1e-12, atol=1e-10)
    edges = g.edge_index.T.tolist()
    edges[1] = edges[2]
    with torch.no_grad():
        loss.edge_index[:, 1] = loss.edge_index[:, 2]
    assert torch.allclose(loss(theta), naive_energy(theta, g, edges), rtol=1e-12, atol=1e-10)
    # the free-angle mode reads the boundary angles and the boundary mask
    free = FrameFieldEnergy(g, form, free_only=True)
    x = random_theta(g, 2)[:, g.free_index]
    angle = g.boundary_angle.clone()
    angle[g.boundary] += 0.3
    free.boundary_angle[free.boundary] += 0.3  # in place
    assert torch.allclose(free(x), naive_energy(naive_full(x, g, angle), g), rtol=1e-12, atol=1e-10)
    newly_fixed = int(g.free_index[0])
    free.boundary[newly_fixed] = True
    with pytest.raises(ValueError, match=rf"x must be \[n_free\] or \[B, n_free\] with n_free={g.n_free - 1}"):
        free(x)
    assert free.free_index().tolist() == g.free_index[1:].tolist()
    full = free.full_field(x[:, 1:])
    assert (full[:, newly_fixed] == free.boundary_angle[newly_fixed]).all()


def test_module_reductions():
    g = fftorch.build_graph(disk(4), "primal")
    theta = random_theta(g, 4)
    ref = naive_energy(theta, g)
    assert FrameFieldEnergy(g)(theta).shape == (4,)
    total = FrameFieldEnergy(g, reduction="sum")(theta)
    mean = FrameFieldEnergy(g, "sparse", reduction="mean")(theta)
    assert total.shape == () and mean.shape == ()
    assert math.isclose(total.item(), ref.sum().item(), rel_tol=1e-12)
    assert math.isclose(mean.item(), ref.mean().item(), rel_tol=1e-12)
    with pytest.raises(ValueError, match='Invalid reduction "max"'):
        FrameFieldEnergy(g, reduction="max")


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_free_only_gradients_are_the_full_gradient_on_free_nodes(kind):
    g = fftorch.build_graph(annulus(3), kind)
    x = random_theta(g, 3)[:, g.free_index].requires_grad_(True)
    loss = FrameFieldEnergy(g, free_only=True, reduction="sum")
    loss(x).backward()
    full = naive_full(x.detach(), g)
    assert torch.allclose(naive_energy(full, g).sum(), loss(x.detach()), rtol=1e-12)
    ref = naive_grad(full, g)[:, g.free_index]
    assert torch.allclose(x.grad, ref, rtol=1e-12, atol=1e-10)
    _, grad = energy_and_grad(full, g)
    assert torch.allclose(x.grad, grad[:, g.free_index], rtol=1e-12, atol=1e-12)
    # the boundary is where the graph puts it, and only free angles are parameters
    assert torch.equal(loss.full_field(x.detach()), full)
    assert torch.equal(loss.free_angles(full), x.detach())


def test_with_boundary_builds_the_full_field():
    g = fftorch.build_graph(annulus(3), "dual")
    x = random_theta(g, 2)[:, g.free_index].requires_grad_(True)
    theta = with_boundary(x, g)
    assert torch.equal(theta.detach(), naive_full(x.detach(), g))
    assert with_boundary(x[0], g).shape == (g.n_nodes,)
    fftorch.energy(theta, g).sum().backward()
    _, grad = energy_and_grad(theta.detach(), g)
    assert torch.allclose(x.grad, grad[:, g.free_index], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match=rf"x must be \[n_free\] or \[B, n_free\] with n_free={g.n_free}"):
        with_boundary(torch.zeros(2, g.n_nodes, dtype=torch.float64), g)


def test_module_follows_to(device):
    g = fftorch.build_graph(disk(4), "dual")
    theta64 = random_theta(g, 3)
    for form in ("gather", "sparse"):
        for free_only in (False, True):
            loss = FrameFieldEnergy(g, form, free_only=free_only)
            inputs = theta64[:, g.free_index] if free_only else theta64
            ref = naive_energy(naive_full(inputs, g) if free_only else theta64, g)
            loss(inputs)  # memoise what it derives on the old device/dtype first
            loss = loss.to(device=device, dtype=torch.float32)
            assert loss.boundary_angle.dtype == torch.float32 and loss.boundary.dtype == torch.bool
            assert loss.edge_index.dtype == torch.int64
            assert all(b.device.type == torch.device(device).type for b in loss.buffers())
            x = inputs.to(device=device, dtype=torch.float32)
            out = loss(x)
            assert out.dtype == torch.float32 and out.device.type == torch.device(device).type
            assert torch.allclose(out.double().cpu(), ref, rtol=1e-5)
            if free_only:
                assert loss.full_field(x).dtype == torch.float32
            with pytest.raises(ValueError, match="use module.to"):
                loss(inputs.to(dtype=torch.float32, device="meta"))


def test_free_only_module_optimises_only_free_angles():
    """The README's pattern: a standard torch optimiser on the free angles leaves the boundary as it is."""
    g = fftorch.build_graph(disk(4), "primal")
    loss = FrameFieldEnergy(g, free_only=True, reduction="sum")
    x = loss.free_angles(fftorch.initial_field(g, "random", range(3))).requires_grad_(True)
    opt = torch.optim.Adam([x], lr=0.05)
    before = loss(x).item()
    for _ in range(30):
        opt.zero_grad()
        loss(x).backward()
        opt.step()
    assert loss(x).item() < before
    theta = loss.full_field(x.detach())
    assert torch.equal(theta[:, g.boundary], g.boundary_angle[g.boundary].expand(3, -1))


def test_column_gathers_and_writes_are_advanced_indexing(device, dtype):
    """``take_columns`` / ``put_columns`` (gather / scatter_ on the CPU) give advanced indexing's
    values bit for bit, and ``take_columns``' backward its gradient (repeated columns added in the
    same order), on every device and dtype."""
    from fftorch._rows import put_columns, take_columns

    gen = torch.Generator().manual_seed(3)
    x = torch.randn(5, 40, generator=gen, dtype=torch.float64).to(device=device, dtype=dtype)
    index = torch.randint(0, 40, (90,), generator=gen).to(device)  # repeats
    assert torch.equal(take_columns(x, index), x[:, index])
    w = torch.randn(5, 90, generator=gen, dtype=torch.float64).to(device=device, dtype=dtype)
    a, b = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    (take_columns(a, index) * w).sum().backward()
    (b[:, index] * w).sum().backward()
    assert torch.equal(a.grad, b.grad)
    cols = torch.randperm(40, generator=gen)[:17].to(device)
    v = torch.randn(5, 17, generator=gen, dtype=torch.float64).to(device=device, dtype=dtype)
    want = x.clone()
    want[:, cols] = v
    got = x.clone()
    assert put_columns(got, cols, v) is got and torch.equal(got, want)
    assert take_columns(x[:0], index).shape == (0, 90)
