"""The per-hole turning (``fftorch.hole_turning``): the field's turning along the canonical loop
around each hole, on constructed fields, the identity with the hole's own turning and the indices
of the cycles assigned to the hole, the rings' values, and its ``runs.csv`` column."""

from __future__ import annotations

import csv
import math
import types

import numpy as np
import pytest
import torch

import fftorch
from fftorch.data import shipped_models
from fftorch.experiments import rows as R
from fftorch.topology import edge_step
from _meshes import annulus, disk

Q = math.pi / 2
HOLED = [name for name in shipped_models() if name.split("_")[0] in ("ring", "duck", "rocker")]


def polar_field(g, quarters):
    """Free nodes at ``quarters * phi / 4`` (``phi`` the polar angle; boundary nodes fixed): the
    cross turns by ``quarters`` quarter turns once around the origin."""
    phi = torch.atan2(g.pos[:, 1], g.pos[:, 0])
    return torch.where(g.boundary, g.boundary_angle, quarters * phi / 4)


def turning(theta_row, edges, pos):
    """Quarter turns of the field along directed edges ``[(a, b), ...]`` (a closed chain)."""
    if not edges:
        return 0
    a = torch.tensor([e[0] for e in edges])
    b = torch.tensor([e[1] for e in edges])
    return int(torch.round(edge_step(theta_row[None], a, b, pos).sum() / Q))


def split_boundary(g, h):
    """For hole ``h`` (loop ``h + 1``), computed naively from the cycles: ``(gamma, u)``, the
    directed edges of the cycles assigned to it whose reverse a cycle assigned elsewhere walks
    (the canonical loop) and those whose reverse no cycle walks (along the mesh boundary)."""
    owner = {}
    for c, (a, b) in zip(g.cycle_of.tolist(), zip(g.cycle_src.tolist(), g.cycle_dst.tolist())):
        owner[(a, b)] = c
    loop = g.cycle_loop.tolist()
    gamma, u = [], []
    for (a, b), c in owner.items():
        if loop[c] != h + 1:
            continue
        rev = owner.get((b, a))
        if rev is None:
            u.append((a, b))
        elif loop[rev] != h + 1:
            gamma.append((a, b))
    return gamma, u


def balanced(edges):
    """Whether the directed edges close up: every node is entered as often as it is left."""
    out_deg, in_deg = {}, {}
    for a, b in edges:
        out_deg[a] = out_deg.get(a, 0) + 1
        in_deg[b] = in_deg.get(b, 0) + 1
    return out_deg == in_deg


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_constructed_fields_on_an_annulus(kind):
    g = fftorch.build_graph(annulus(10), kind)
    quarters = (-4, -1, 0, 1, 4, 8)
    fields = torch.stack([polar_field(g, m) for m in quarters])
    assert fftorch.hole_turning(fields, g)[:, 0].tolist() == list(quarters)
    const = torch.where(g.boundary, g.boundary_angle, torch.zeros_like(g.boundary_angle))
    assert fftorch.hole_turning(const, g).tolist() == [[0]]
    dedicated = fftorch.solve(g, "dedicated")
    assert dedicated.hole_turning.tolist() == [[4]] and dedicated.twist.tolist() == [[0]]


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_twist_and_hole_turning_see_different_things(kind):
    """Fields twisted across the annulus (no singularity) differ in twist, not in turning around
    the hole; the zero start and the dedicated field differ in turning, not in twist."""
    g = fftorch.build_graph(annulus(10), kind)
    x, y = g.pos[:, 0], g.pos[:, 1]
    r, phi = torch.hypot(x, y), torch.atan2(y, x)
    t = (r - r.min()) / (r.max() - r.min())
    fields = torch.stack([torch.where(g.boundary, g.boundary_angle, phi + k * Q * t) for k in (-1, 0, 1, 2)])
    assert fftorch.singularities(fields, g).count.tolist() == [0, 0, 0, 0]
    assert fftorch.twist(fields, g)[:, 0].tolist() == [-1, 0, 1, 2]
    assert fftorch.hole_turning(fields, g)[:, 0].tolist() == [4, 4, 4, 4]
    zero = fftorch.initial_field(g, "zero")
    ded = fftorch.solve(g, "dedicated").theta
    both = torch.cat([zero, ded])
    assert fftorch.twist(both, g)[:, 0].tolist() == [0, 0]
    assert fftorch.hole_turning(both, g)[:, 0].tolist() == [0, 4]


@pytest.mark.parametrize("kind", ["primal", "dual"])
@pytest.mark.parametrize("name", HOLED)
def test_identity_with_the_holes_own_turning_and_assigned_indices(name, kind):
    """hole_turning_h == (sum of the indices of the cycles assigned to h) - (turning along the
    rest of their union's boundary, the part along the mesh boundary): an identity between
    integers, for every field, the canonical loop rebuilt naively from the cycles."""
    g = fftorch.build_graph(fftorch.load_mesh(name), kind)
    assert g.n_holes >= 1
    gen = torch.Generator().manual_seed(14)
    noise = torch.rand(6, g.n_nodes, generator=gen, dtype=torch.float64) * 2 * math.pi
    theta = torch.cat([fftorch.initial_field(g, "random", seeds=range(6)), noise, fftorch.initial_field(g, "zero")])
    got = fftorch.hole_turning(theta, g)
    index = fftorch.singularities(theta, g).index
    assert got.shape == (theta.shape[0], g.n_holes)
    for h in range(g.n_holes):
        gamma, u = split_boundary(g, h)
        mine = g.hole_of == h
        assert set(zip(g.hole_src[mine].tolist(), g.hole_dst[mine].tolist())) == set(gamma)
        assert gamma and balanced(gamma) and balanced(u)
        assigned = g.cycle_loop == h + 1
        own = set()
        for b in range(theta.shape[0]):
            along = turning(theta[b], u, g.pos)
            if torch.equal(theta[b][g.boundary], g.boundary_angle[g.boundary]):
                own.add(along)  # the fields with the boundary fixed (all but the noise)
            assert int(got[b, h]) == turning(theta[b], gamma, g.pos) == int(index[b][assigned].sum()) - along
        if kind == "primal":
            # the rest is the hole's own boundary, walked with the domain on its left: fixed
            loop = g.loops[h + 1].tolist()
            assert set(u) == set(zip(loop, loop[1:] + loop[:1]))
            assert len(own) == 1  # the same for every field with the boundary fixed
            assert g.boundary[torch.tensor(loop)].all()


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_batch_equals_alone_and_refusals(kind):
    g = fftorch.build_graph(fftorch.load_mesh("duck_coarse"), kind)
    theta = fftorch.initial_field(g, "random", seeds=range(5))
    batch = fftorch.hole_turning(theta, g)
    for k in range(5):
        assert torch.equal(fftorch.hole_turning(theta[k], g), batch[k : k + 1])
    g32 = g.to(dtype=torch.float32)
    assert fftorch.hole_turning(theta.float(), g32).dtype == torch.int64
    bad = theta.clone()
    bad[2, 7] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        fftorch.hole_turning(bad, g)
    with pytest.raises(ValueError, match="theta must be"):
        fftorch.hole_turning(theta[:, :-1], g)


def test_shape_without_holes():
    g = fftorch.build_graph(disk(3), "dual")
    assert fftorch.hole_turning(fftorch.initial_field(g, "random", range(3)), g).shape == (3, 0)
    assert g.hole_of.numel() == 0 and torch.equal(g.cycle_loop, torch.zeros(g.n_cycles, dtype=torch.int64))


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_rings_dedicated_and_zero_start(kind):
    """The issue's numbers: the dedicated field turns +4 around the ring's hole (coarse and fine);
    the L-BFGS zero start on ring_fine does not follow the hole (0), its twist is 0 as well."""
    for name in ("ring_coarse", "ring_fine"):
        g = fftorch.build_graph(fftorch.load_mesh(name), kind)
        ded = fftorch.solve(g, "dedicated")
        assert ded.hole_turning.tolist() == [[4]] and ded.twist.tolist() == [[0]]
    zero = fftorch.solve(g, "lbfgs", "zero")  # ring_fine
    assert zero.hole_turning.tolist() == [[0]] and zero.twist.tolist() == [[0]]
    assigned = g.cycle_loop == 1
    assert int(zero.singularities.index[0][assigned].sum()) == -4  # singularities near the hole


def test_rows_column_round_trip_and_older_files(tmp_path):
    g = fftorch.build_graph(annulus(6), "primal")
    result = fftorch.solve(g, "lbfgs", "random", seeds=[0, 1])
    run = types.SimpleNamespace(label="lbfgs", init="random")
    rows = R.result_rows(result, "annulus", g, run, [0, 1], 0.5, backend="torch")
    assert [r["hole_turning"] for r in rows] == [str(v) for v in result.hole_turning[:, 0].tolist()]
    path = tmp_path / "runs.csv"
    R.write_rows(path, rows)
    back = R.read_rows(path)
    assert [r["hole_turning"] for r in back] == [tuple(v) for v in result.hole_turning.tolist()]
    # a mesh without holes: "none", read back as ()
    flat = dict(rows[0], hole_turning="", twist="")
    R.write_rows(path, [flat])
    with open(path, newline="") as fh:
        assert next(csv.DictReader(fh))["hole_turning"] == R.NONE
    assert R.read_rows(path)[0]["hole_turning"] == ()
    # a file of the version before the column: read as missing, upgraded to "missing"
    R.write_rows(path, rows)
    with open(path, newline="") as fh:
        raw = list(csv.DictReader(fh))
    cols = [c for c in R.COLUMNS if c != "hole_turning"]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(cols)
        w.writerows([[r[c] for c in cols] for r in raw])
    old = R.read_rows(path)
    assert [r["hole_turning"] for r in old] == [None, None]
    assert [{k: v for k, v in r.items() if k != "hole_turning"} for r in old] == [{k: v for k, v in r.items() if k != "hole_turning"} for r in back]
    assert R.upgrade_rows_file(path)
    assert path.read_text().splitlines()[0] == ",".join(R.COLUMNS)
    with open(path, newline="") as fh:
        assert [r["hole_turning"] for r in csv.DictReader(fh)] == [R.MISSING, R.MISSING]
    assert R.read_rows(path) == old
    assert not R.upgrade_rows_file(path)
    # a cell that is not a list of integers is refused, naming the file and the line
    text = path.read_text().replace(R.MISSING, "x;1", 1)
    path.write_text(text)
    with pytest.raises(R.SweepError, match="line 2"):
        R.read_rows(path)


def test_shipped_models_assign_every_cycle_and_have_balanced_loops():
    for name in HOLED:
        for kind in ("primal", "dual"):
            g = fftorch.build_graph(fftorch.load_mesh(name), kind)
            loops = np.unique(g.cycle_loop.numpy())
            assert set(loops.tolist()) == set(range(g.n_holes + 1))  # every loop gets cycles
            assert set(g.hole_of.tolist()) == set(range(g.n_holes))
