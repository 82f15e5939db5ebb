"""Singularities and twists: hand-checked cases, the exact index-sum identity, reference counts."""

import math

import numpy as np
import pytest
import torch

import fftorch
from fftorch.mesh import mesh_from_arrays
from fftorch.solvers.dedicated import solve_dedicated
from fftorch.solvers.objective import field_objective
from fftorch.solvers.torch_lbfgs import torch_lbfgs
from fftorch.topology import TIE, wrap
from _meshes import annulus, disk, fan, grid, mesh_files

Q = math.pi / 2


def py_wrap(x):
    return x - Q * math.floor((x + math.pi / 4) / Q)


def py_step(theta_row, a, b, pos=None):
    """wrap(theta[b] - theta[a]), taken on the lower-index direction and negated for the other.

    A tie (within TIE of pi/4 mod pi/2) is -pi/4 on that direction, or, given the node positions,
    the turn whose halfway cross is nearer the edge's direction (docs/topology.md section 1)."""
    lo, hi = min(a, b), max(a, b)
    x = theta_row[hi] - theta_row[lo]
    step = py_wrap(x + TIE) - TIE
    if pos is not None and abs(py_wrap(x - math.pi / 4)) <= TIE:
        psi = math.atan2(pos[hi][1] - pos[lo][1], pos[hi][0] - pos[lo][0])
        up = abs(py_wrap(theta_row[lo] - psi + math.pi / 8))
        down = abs(py_wrap(theta_row[lo] - psi - math.pi / 8))
        if up + TIE < down:
            step = math.pi / 4
        elif down + TIE < up:
            step = -math.pi / 4
    return step if a < b else -step


def naive_indices(theta_row, cycles, pos=None):
    """Index (quarter turns) of each cycle, plain Python."""
    out = []
    for cyc in cycles:
        tot = sum(py_step(theta_row, cyc[t], cyc[(t + 1) % len(cyc)], pos) for t in range(len(cyc)))
        out.append(round(tot / Q))
    return out


def cycle_lists(g):
    return [g.cycles[c, : g.cycle_len[c]].tolist() for c in range(g.n_cycles)]


def test_wrap_range_and_oddness():
    x = torch.linspace(-10, 10, 10001, dtype=torch.float64)
    w = wrap(x)
    assert (w >= -math.pi / 4).all() and (w < math.pi / 4).all()
    k = (x - w) / Q
    assert torch.allclose(k, k.round(), atol=1e-9)
    inner = x[(wrap(x) + math.pi / 4).abs() > 1e-9]
    assert torch.allclose(wrap(-inner), -wrap(inner), atol=1e-12)


def test_hand_checked_triangle():
    """One triangle, angles (0, pi/6, pi/3): steps pi/6, pi/6, wrap(-pi/3) = pi/6: index +1/4."""
    mesh = mesh_from_arrays(np.array([[0, 0], [1, 0], [0, 1.0]]), np.array([[0, 1, 2]]))
    g = fftorch.build_graph(mesh, "primal")
    s = fftorch.singularities(torch.tensor([0, math.pi / 6, math.pi / 3], dtype=torch.float64), g)
    assert s.index.tolist() == [[1]] and s.count.tolist() == [1] and s.n_positive.tolist() == [1]
    s = fftorch.singularities(torch.tensor([0, -math.pi / 6, -math.pi / 3], dtype=torch.float64), g)
    assert s.index.tolist() == [[-1]] and s.n_negative.tolist() == [1]
    s = fftorch.singularities(torch.tensor([0.1, 0.1 + Q, 0.1 - Q], dtype=torch.float64), g)
    assert s.count.tolist() == [0]  # quarter turns are the same cross


@pytest.mark.parametrize("turn", [0.0, 0.3, math.pi / 2, -2.1])
@pytest.mark.parametrize("mirror", [False, True])
def test_ties_on_a_regular_octagon_turn_with_the_boundary(turn, mirror):
    """A regular octagon fanned around its centre: the corners' boundary angles (their bisectors)
    differ by exactly 45 degrees along every boundary edge, a tie that rounding puts on either
    side. The tie rule turns the cross with the boundary, so the total index is 4 quarter turns
    (4 x Euler characteristic) for any centre value, rotated or mirrored; the lower-index rule
    alone (no positions) gives 7 steps of -pi/4 and one of +pi/4."""
    k = np.arange(8) * (math.pi / 4) + turn
    xy = np.concatenate([[[0.0, 0.0]], np.stack([np.cos(k), np.sin(k)], axis=1)])
    if mirror:
        xy[:, 0] *= -1
    faces = np.array([[0, 1 + i, 1 + (i + 1) % 8] for i in range(8)])
    g = fftorch.build_graph(mesh_from_arrays(xy, faces), "primal")
    assert g.boundary[1:].all() and not g.boundary[0]
    theta = fftorch.initial_field(g, "random", range(16))
    s = fftorch.singularities(theta, g)
    assert (s.index_sum == 4).all()
    cycles = cycle_lists(g)
    for b in range(16):
        assert s.index[b].tolist() == naive_indices(theta[b].tolist(), cycles, g.pos.tolist())
    assert sum(naive_indices(theta[0].tolist(), cycles)) != 4  # without the geometric rule


def test_hand_checked_dual_ring():
    """Six triangles around one vertex, angles k*pi/12: five steps of pi/12 and wrap(-5pi/12) = pi/12."""
    g = fftorch.build_graph(fan(6), "dual")
    assert g.n_cycles == 1
    ring = g.cycles[0, : g.cycle_len[0]].tolist()
    theta = torch.zeros(6, dtype=torch.float64)
    theta[ring] = torch.arange(6, dtype=torch.float64) * math.pi / 12
    s = fftorch.singularities(theta, g)
    assert s.index.tolist() == [[1]]
    assert torch.allclose(s.of_seed(0)[0], torch.zeros(1, 2, dtype=torch.float64))
    theta[ring] = -torch.arange(6, dtype=torch.float64) * math.pi / 12
    assert fftorch.singularities(theta, g).index.tolist() == [[-1]]


@pytest.mark.parametrize("make", [grid, disk, annulus])
@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_vectorised_matches_naive_and_batch(make, kind):
    g = fftorch.build_graph(make(), kind)
    theta = fftorch.initial_field(g, "random", range(4))
    s = fftorch.singularities(theta, g)
    cycles = cycle_lists(g)
    for b in range(4):
        assert s.index[b].tolist() == naive_indices(theta[b].tolist(), cycles, g.pos.tolist())
        alone = fftorch.singularities(theta[b], g)
        assert torch.equal(alone.index[0], s.index[b])
    assert torch.equal(s.count, (s.index != 0).sum(1))
    assert torch.equal(s.n_positive - s.n_negative, torch.sign(s.index).sum(1))


def unpaired_flux(theta_row, cycles, pos=None):
    """Sum of wrap(d) over directed cycle edges whose reverse no cycle walks, in quarter turns."""
    directed = [(c[t], c[(t + 1) % len(c)]) for c in cycles for t in range(len(c))]
    present = set(directed)
    tot = sum(py_step(theta_row, a, b, pos) for a, b in directed if (b, a) not in present)
    return tot / Q


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_index_sum_identity_synthetic(kind):
    for make in (grid, disk, annulus):
        g = fftorch.build_graph(make(), kind)
        theta = fftorch.initial_field(g, "random", range(8))
        s = fftorch.singularities(theta, g)
        cycles = cycle_lists(g)
        for b in range(8):
            flux = unpaired_flux(theta[b].tolist(), cycles, g.pos.tolist())
            assert abs(flux - round(flux)) < 1e-9
            assert s.index_sum[b].item() == round(flux)


@pytest.mark.parametrize("path", mesh_files())
@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_index_sum_identity_real_meshes(path, kind):
    """Every real mesh (shipped models; ../shared's where present): the identity holds per seed."""
    g = fftorch.build_graph(fftorch.load_mesh(path), kind)
    theta = fftorch.initial_field(g, "random", range(4))
    s = fftorch.singularities(theta, g)
    cycles = cycle_lists(g)
    for b in range(4):
        assert s.index_sum[b].item() == round(unpaired_flux(theta[b].tolist(), cycles, g.pos.tolist())), path.name


@pytest.mark.parametrize("path", mesh_files())
def test_primal_index_sum_fixed_by_boundary(path):
    """Primal graph: the unpaired edges are boundary edges, so the total index never changes."""
    g = fftorch.build_graph(fftorch.load_mesh(path), "primal")
    fields = torch.cat([fftorch.initial_field(g, "random", range(16)), fftorch.initial_field(g, "zero"),
                        fftorch.initial_field(g, "front"), solve_dedicated(g).theta[None]])
    s = fftorch.singularities(fields, g)
    assert (s.index_sum == s.index_sum[0]).all(), path.name


def test_smooth_domains_euler_characteristic():
    """Smooth boundaries: total index (quarter turns) = 4 * Euler characteristic."""
    for make, chi in ((disk, 1), (annulus, 0)):
        g = fftorch.build_graph(make(), "primal")
        s = fftorch.singularities(fftorch.initial_field(g, "random", range(3)), g)
        assert (s.index_sum == 4 * chi).all()


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_dedicated_disk_and_annulus(kind):
    s = fftorch.singularities(solve_dedicated(fftorch.build_graph(disk(10), kind)).theta, fftorch.build_graph(disk(10), kind))
    assert s.count.item() == 4 and s.n_positive.item() == 4  # four +1/4
    g = fftorch.build_graph(annulus(8), kind)
    assert fftorch.singularities(solve_dedicated(g).theta, g).count.item() == 0


#: singularity counts (primal, dual) of the dedicated solution on ../shared's meshes, from an
#: independent implementation: docs/dedicated.md, section 4 (singularities as in docs/topology.md)
REFERENCE = {"duck.obj": (13, 12), "rocker_arm_profile.obj": (15, 17), "ring_annulus.obj": (0, 0)}


def test_dedicated_reference_counts(shared_meshes):
    """Dedicated-solver singularity counts on primal and dual graphs equal those of an independent
    implementation (duck 13/12, rocker profile 15/17, ring 0/0; docs/dedicated.md, section 4).
    The references exist only for ../shared's meshes, so this test needs that folder."""
    got = {}
    for name in sorted(REFERENCE):
        mesh = fftorch.load_mesh(shared_meshes / name)
        got[name] = tuple(fftorch.singularities(solve_dedicated(g).theta, g).count.item()
                          for g in (fftorch.build_graph(mesh, "primal"), fftorch.build_graph(mesh, "dual")))
    assert got == REFERENCE


def twisted_annulus_field(g, turns):
    """Free nodes: radial cross rotated by turns*pi/2 * (r - r_in)/(r_out - r_in); boundary fixed."""
    x, y = g.pos[:, 0], g.pos[:, 1]
    r, phi = torch.hypot(x, y), torch.atan2(y, x)
    t = (r - r.min()) / (r.max() - r.min())
    theta = phi + turns * Q * t
    return torch.where(g.boundary, g.boundary_angle, theta)


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_twist_detects_global_turn(kind):
    g = fftorch.build_graph(annulus(10), kind)
    assert fftorch.twist(solve_dedicated(g).theta, g).tolist() == [[0]]
    fields = torch.stack([twisted_annulus_field(g, k) for k in (-1, 0, 1, 2)])
    s = fftorch.singularities(fields, g)
    assert s.count.tolist() == [0, 0, 0, 0]  # no singularity, yet different topologies
    assert fftorch.twist(fields, g)[:, 0].tolist() == [-1, 0, 1, 2]


def test_twist_shape_without_holes():
    g = fftorch.build_graph(disk(3), "primal")
    assert fftorch.twist(fftorch.initial_field(g, "random", range(3)), g).shape == (3, 0)


def test_lbfgs_keeps_twist():
    """The study's fourth observation: L-BFGS does not undo a global turn around a hole.

    (On a very coarse annulus, 6 rings of triangles, the primal run does escape: the observation
    is about meshes of realistic resolution, so the test uses 10 rings.)
    """
    g = fftorch.build_graph(annulus(10), "primal")
    objective, to_full = field_objective(g)
    start = twisted_annulus_field(g, 1)[None]
    res = torch_lbfgs(objective, start[:, g.free_index])
    end = to_full(res.x)
    assert fftorch.energy(end, g).item() < fftorch.energy(start, g).item()
    assert fftorch.twist(end, g).tolist() == [[1]]
    assert fftorch.singularities(end, g).count.item() == 0
