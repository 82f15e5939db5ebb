"""The two advancing-front starts: ``front`` (layer-synchronous) and ``front-seq`` (sequential)."""

import cmath
import math
from collections import deque

import numpy as np
import pytest
import torch

import fftorch
from fftorch.data import shipped_models
from fftorch.init import INITS, front_field, front_order, front_seq_field
from fftorch.mesh import mesh_from_arrays
from _meshes import annulus, disk, grid


def _avg4(angles) -> float:
    z = sum(cmath.exp(4j * a) for a in angles)
    return math.atan2(z.imag, z.real) / 4


def _neighbours(g) -> dict:
    nb = {i: set() for i in range(g.n_nodes)}
    for i, j in g.edge_index.T.tolist():
        nb[i].add(j)
        nb[j].add(i)
    return nb


def _slanted_grid():
    """4 x 3 vertices (row-major), cells split along (x, y)-(x+1, y+1); a bent top row so that the
    boundary angles differ. Free vertices: 5 and 6, adjacent, both one edge from the boundary."""
    top = [2.0, 2.2, 3.4, 2.0]
    v = np.array([[x, y if y < 2 else top[x]] for y in range(3) for x in range(4)], dtype=float)
    f = []
    for y in range(2):
        for x in range(3):
            a, b, c, d = 4 * y + x, 4 * y + x + 1, 4 * y + x + 5, 4 * y + x + 4
            f += [[a, b, c], [a, c, d]]
    return mesh_from_arrays(v, np.array(f))


def test_hand_checked_graph_fronts_differ():
    g = fftorch.build_graph(_slanted_grid(), "primal")
    nb = _neighbours(g)
    assert nb[5] == {0, 1, 4, 6, 9, 10} and nb[6] == {1, 2, 5, 7, 10, 11}  # the hand derivation
    assert g.free_index.tolist() == [5, 6]
    b = g.boundary_angle.tolist()
    layer, seq = front_field(g), front_seq_field(g)
    # layer front: 5 and 6 are one layer, each averages its boundary neighbours only
    assert layer[5].item() == pytest.approx(_avg4([b[k] for k in (0, 1, 4, 9, 10)]), abs=1e-12)
    assert layer[6].item() == pytest.approx(_avg4([b[k] for k in (1, 2, 7, 10, 11)]), abs=1e-12)
    # sequential: 5 (lower index, colour 0) is set first as above; 6 (colour 1) averages 5 too
    assert seq[5].item() == pytest.approx(layer[5].item(), abs=1e-12)
    assert seq[6].item() == pytest.approx(_avg4([b[k] for k in (1, 2, 7, 10, 11)] + [seq[5].item()]), abs=1e-12)
    assert abs(seq[6].item() - layer[6].item()) > 1e-2
    L, C = front_order(g)
    assert (L[5].item(), C[5].item(), L[6].item(), C[6].item()) == (1, 0, 1, 1)


def _independent_front_seq(g) -> list:
    """Plain Python: BFS layers with a queue, greedy colours per layer in index order, then the
    nodes one at a time in (layer, colour, index) order, each the 4-fold average of the neighbours
    already set."""
    nb = _neighbours(g)
    bnd = g.boundary.tolist()
    layer = {i: 0 for i in range(g.n_nodes) if bnd[i]}
    queue = deque(sorted(layer))
    while queue:
        u = queue.popleft()
        for w in sorted(nb[u]):
            if w not in layer:
                layer[w] = layer[u] + 1
                queue.append(w)
    colour = {}
    for v in sorted(i for i in range(g.n_nodes) if not bnd[i]):
        taken = {colour[u] for u in nb[v] if u < v and layer[u] == layer[v]}
        colour[v] = min(c for c in range(len(taken) + 1) if c not in taken)
    theta = {i: g.boundary_angle[i].item() for i in range(g.n_nodes) if bnd[i]}
    for v in sorted(colour, key=lambda v: (layer[v], colour[v], v)):
        theta[v] = _avg4([theta[u] for u in nb[v] if u in theta])
    return [theta[i] for i in range(g.n_nodes)]


@pytest.mark.parametrize("kind", ["primal", "dual"])
@pytest.mark.parametrize("make", [grid, disk, annulus])
def test_each_node_averages_exactly_its_earlier_neighbours(kind, make):
    g = fftorch.build_graph(make(), kind)
    theta = front_seq_field(g)
    expect = torch.tensor(_independent_front_seq(g), dtype=torch.float64)
    assert torch.allclose(theta, expect, atol=1e-12)
    # the same, read off the order: a node's value is the average of its neighbours ordered before it
    L, C = front_order(g)
    key = (L * (int(C.max()) + 1) + C).tolist()
    nb = _neighbours(g)
    t = theta.tolist()
    for v in g.free_index.tolist():
        before = [u for u in nb[v] if g.boundary[u] or key[u] < key[v]]
        assert all(key[u] != key[v] for u in nb[v] if not g.boundary[u])  # a class is independent
        assert before
        assert t[v] == pytest.approx(_avg4([t[u] for u in before]), abs=1e-12)


def test_deterministic_boundary_fixed_and_in_dtype():
    g = fftorch.build_graph(disk(), "dual")
    a = fftorch.initial_field(g, "front-seq", [0, 7])
    b = fftorch.initial_field(g, "front-seq", [3])
    assert torch.equal(a[0], a[1]) and torch.equal(a[0], b[0])
    assert torch.equal(a[0][g.boundary], g.boundary_angle[g.boundary])
    g32 = g.to(dtype=torch.float32)
    t = fftorch.initial_field(g32, "front-seq")
    assert t.dtype == torch.float32
    assert torch.allclose(t[0].double(), a[0], atol=1e-4)
    assert "front-seq" in INITS


@pytest.mark.parametrize("name", shipped_models())
def test_shipped_models_both_graphs(name):
    mesh = fftorch.load_mesh(name)
    for kind in ("primal", "dual"):
        g = fftorch.build_graph(mesh, kind)
        for init in ("front", "front-seq"):
            t = fftorch.initial_field(g, init)
            assert t.shape == (1, g.n_nodes) and bool(torch.isfinite(t).all())
            assert torch.equal(t[0][g.boundary], g.boundary_angle[g.boundary])
        # front-seq, vectorised over edges: each free node is the average of its earlier neighbours
        L, C = front_order(g)
        key = torch.where(g.boundary, -1, L * (int(C.max()) + 1) + C)
        t = front_seq_field(g)
        i, j = g.edge_index
        src, dst = torch.cat([i, j]), torch.cat([j, i])
        e = key[src] < key[dst]
        z = torch.zeros(g.n_nodes, dtype=torch.complex128).index_add_(0, dst[e], torch.exp(4j * t[src[e]].to(torch.complex128)))
        free = g.free_index
        gap = torch.angle(z[free] * torch.exp(-4j * t[free].to(torch.complex128))).abs()
        assert float(gap.max()) < 1e-9


def test_sweep_run_text_accepts_front_seq():
    from fftorch.experiments.runs import parse_run

    spec = parse_run("lbfgs[m=5]:front-seq")
    assert (spec.method, spec.init, spec.text) == ("lbfgs", "front-seq", "lbfgs[m=5]:front-seq")
    assert not spec.seeded
    with pytest.raises(Exception, match="unknown start"):
        parse_run("lbfgs:front-")


def test_cli_solve_front_seq(tmp_path):
    from fftorch.cli import main

    out = tmp_path / "f.npz"
    assert main(["solve", "ring_coarse", "--graph", "dual", "--init", "front-seq", "--max-iter", "5", "--out", str(out), "--quiet"]) == 0
    assert str(np.load(out)["init"]) == "front-seq"
