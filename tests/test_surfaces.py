"""Curved surfaces: validation, transport, Poincare-Hopf, the dedicated solver, the planar limit.

Reference values come from computations independent of the package's: angle sums and Euler
characteristics from plain NumPy and trimesh, the energy from a Python loop over edges, the
planar limit from the planar code on the same mesh.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

import fftorch
from _meshes import annulus, disk, grid
from fftorch.data import surface_models
from fftorch.solvers import native
from fftorch.mesh import MeshError, mesh_from_arrays
from fftorch.mesh.surface_models import EULER, SURFACE_SHAPES, surface_mesh
from fftorch.solvers.dedicated import solve_dedicated
from fftorch.solvers.objective import field_objective
from fftorch.solvers.scipy_lbfgsb import numpy_objective
from fftorch.topology import cycle_rotation

Q = math.pi / 2
KINDS = ("primal", "dual")


def surface(name: str, resolution: str = "coarse") -> fftorch.Mesh:
    return fftorch.load_mesh(f"{name}_{resolution}")


def euler(mesh: fftorch.Mesh) -> int:
    """V - E + F, counted here from the faces."""
    f = mesh.faces
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    return mesh.n_vertices - len(e) + mesh.n_faces


def angle_sums(mesh: fftorch.Mesh) -> np.ndarray:
    """Theta_v by arccos of normalised dot products (the package uses atan2 of cross and dot)."""
    v, f = mesh.vertices, mesh.faces
    out = np.zeros(mesh.n_vertices)
    for k in range(3):
        a, b, c = v[f[:, k]], v[f[:, (k + 1) % 3]], v[f[:, (k + 2) % 3]]
        u, w = b - a, c - a
        cos = (u * w).sum(1) / np.linalg.norm(u, axis=1) / np.linalg.norm(w, axis=1)
        np.add.at(out, f[:, k], np.arccos(np.clip(cos, -1, 1)))
    return out


def random_field(graph, seeds=range(4)) -> torch.Tensor:
    return fftorch.initial_field(graph, "random", seeds)


def rotation(axis, angle):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


# -- meshes ------------------------------------------------------------------------------------


def test_shipped_surfaces_are_listed_apart_and_have_their_topology():
    assert surface_models() == sorted(f"{s}_{r}" for s in SURFACE_SHAPES for r in ("coarse", "fine"))
    assert not set(surface_models()) & set(fftorch.data.shipped_models())
    import trimesh

    for name in surface_models():
        m = fftorch.load_mesh(name)
        shape = name.rsplit("_", 1)[0]
        tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
        assert m.is_surface and euler(m) == EULER[shape] == tm.euler_number, name
        assert tm.is_winding_consistent
        assert (m.vertices[:, 2].max() - m.vertices[:, 2].min()) > 0.1


def test_generated_surfaces_match_the_shipped_files():
    for shape in SURFACE_SHAPES:
        v, f = surface_mesh(shape, "coarse")
        m = fftorch.load_mesh(f"{shape}_coarse")
        assert np.array_equal(m.faces, f) and np.array_equal(m.vertices, v), shape


def tetrahedron():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    return v, f


def test_closed_surfaces_are_accepted():
    v, f = tetrahedron()
    m = mesh_from_arrays(v, f, "tet")
    assert m.is_surface and np.array_equal(m.faces, f) and not m.flipped.any()
    g = fftorch.build_graph(m, "primal")
    assert g.n_holes == 0 and not g.boundary.any() and g.loops == ()


@pytest.mark.parametrize(
    "case, problem",
    [
        ("orientation", r"inconsistent orientation, 3 edges are walked in the same direction by both their triangles \(first: "),
        ("bowtie", r"1 non-manifold vertices \(first: 0, where 2 fans of triangles meet\)"),
        ("components", r"mesh has 2 connected components, expected one"),
        ("degenerate", r"1 degenerate \(zero-area\) triangles \(first: face 5\)"),
        ("fin", r"1 non-manifold edges \(first: 0-1, in 3 triangles\)"),
    ],
)
def test_surface_refusals_name_the_source_and_the_problem(case, problem):
    v, f = tetrahedron()
    if case == "orientation":
        f = f.copy()
        f[0] = f[0, [0, 2, 1]]
    elif case == "bowtie":  # two tetrahedra sharing vertex 0
        v = np.concatenate([v, -v[1:]])
        f = np.concatenate([f, np.where(f == 0, 0, f + 3)])
    elif case == "components":
        v = np.concatenate([v, v + 5])
        f = np.concatenate([f, f + 4])
    elif case == "degenerate":  # a sliver at a new vertex on edge 0-1
        v = np.concatenate([v, [[0.5, 0.0, 0.0], [0.5, -1, 1]]])
        f = np.concatenate([f, [[0, 4, 5], [4, 1, 0]]])
    elif case == "fin":
        v = np.concatenate([v, [[0.5, -1.0, 0.2]]])
        f = np.concatenate([f, [[0, 1, 4]]])
    with pytest.raises(MeshError, match=r"^shape: " + problem):
        mesh_from_arrays(v, f, source="shape")


def test_a_planar_mesh_stays_planar_unless_asked():
    m = disk()
    tilted = mesh_from_arrays(np.c_[m.vertices, np.zeros(m.n_vertices)] @ rotation((1, 2, 3), 0.8).T, m.faces)
    assert not tilted.is_surface and tilted.vertices.shape[1] == 2
    forced = mesh_from_arrays(m.vertices, m.faces, surface=True)
    assert forced.is_surface and np.array_equal(forced.vertices[:, :2], m.vertices)


def test_cli_solves_surfaces_and_refuses_a_bad_one(tmp_path):
    out = tmp_path / "d.npz"
    run = subprocess.run([sys.executable, "-m", "fftorch", "solve", "sphere_coarse", "--method", "dedicated", "--out", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "singularities: 8 x1" in run.stdout
    with np.load(out) as z:
        assert z["theta"].shape[-1] == 162
    run = subprocess.run(
        [sys.executable, "-m", "fftorch", "solve", "torus_coarse", "--graph", "dual", "--batch", "3", "--out", str(tmp_path / "l.npz")], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr
    with np.load(tmp_path / "l.npz") as z:
        assert z["theta"].shape == (3, 480)
    v, f = tetrahedron()
    f[0] = f[0, [0, 2, 1]]  # one face turned the other way
    bad = tmp_path / "turned.obj"
    fftorch.mesh.write_obj(bad, v, f)
    run = subprocess.run([sys.executable, "-m", "fftorch", "solve", str(bad), "--out", str(tmp_path / "n.npz")], capture_output=True, text=True)
    assert run.returncode != 0 and "Traceback" not in run.stderr and len(run.stderr.strip().splitlines()) == 1
    assert str(bad) in run.stderr and "inconsistent orientation" in run.stderr
    assert not (tmp_path / "n.npz").exists()


# -- transport and curvature ---------------------------------------------------------------------


@pytest.mark.parametrize("name", SURFACE_SHAPES)
def test_cycle_transport_equals_the_curvature_from_angle_sums(name):
    """Around every cycle the transport turns a vector by the cycle's curvature (mod pi/2): the dual
    rings by the angle defect, the primal triangles by sum (2 pi / Theta_v - 1) alpha over the
    corners, with Theta_v computed here independently. Their total is Gauss-Bonnet's."""
    m = surface(name)
    theta_v = angle_sums(m)
    src = m.faces.reshape(-1)
    boundary = np.zeros(m.n_vertices, dtype=bool)
    for g_kind in KINDS:
        g = fftorch.build_graph(m, g_kind)
        rho = g.transport.numpy()
        e = g.edge_ids(g.cycle_src, g.cycle_dst).numpy()
        oriented = np.where(g.cycle_src.numpy() < g.cycle_dst.numpy(), rho[e], -rho[e])
        turn = np.bincount(g.cycle_of.numpy(), weights=oriented, minlength=g.n_cycles)
        k = g.cycle_curvature.numpy()
        gap = (turn + k) / Q
        assert np.abs(gap - np.round(gap)).max() < 1e-9, g_kind
        if g_kind == "dual":
            centre = g.cycle_site.numpy()
            assert np.allclose(k, 2 * np.pi - theta_v[centre], atol=1e-9)
        else:
            boundary[:] = False
            for loop in g.loops:
                boundary[loop.numpy()] = True
            scale = np.where(boundary, 1.0, 2 * np.pi / theta_v)
            alpha = fftorch.mesh.corner_angles(m.vertices, m.faces).reshape(-1)
            want = ((scale[src] - 1) * alpha).reshape(-1, 3).sum(1)
            assert np.allclose(k, want, atol=1e-9)
        interior = np.ones(m.n_vertices, dtype=bool)
        for loop in fftorch.build_graph(m, "primal").loops:
            interior[loop.numpy()] = False
        assert k.sum() == pytest.approx((2 * np.pi - theta_v[interior]).sum(), abs=1e-8)


@pytest.mark.parametrize("name", SURFACE_SHAPES)
@pytest.mark.parametrize("kind", KINDS)
def test_poincare_hopf_on_random_fields(name, kind):
    """Every cycle's rotation is a whole number of quarter turns; on a closed surface the indices
    of every field sum to 4 chi; with a boundary, to the unpaired cycle edges' steps plus the
    total curvature, whatever the free angles."""
    m = surface(name)
    g = fftorch.build_graph(m, kind)
    theta = random_field(g, range(6))
    rot = cycle_rotation(theta, g) / Q
    assert (rot - rot.round()).abs().max() < 1e-9
    s = fftorch.singularities(theta, g)
    if not g.boundary.any():
        assert (s.index_sum == 4 * EULER[name]).all()
    else:
        from fftorch.topology import graph_step

        src, dst = g.cycle_src, g.cycle_dst
        key = set(zip(src.tolist(), dst.tolist()))
        unpaired = torch.tensor([(b, a) not in key for a, b in zip(src.tolist(), dst.tolist())])
        flux = graph_step(theta, g, src[unpaired], dst[unpaired]).sum(1) + g.cycle_curvature.sum()
        assert torch.equal(s.index_sum, torch.round(flux / Q).to(torch.int64))
        if kind == "primal":  # the unpaired edges are the boundary's: fixed by the boundary alone
            assert (s.index_sum == s.index_sum[0]).all()


@pytest.mark.parametrize("resolution", ["coarse", "fine"])
@pytest.mark.parametrize("kind", KINDS)
def test_dedicated_on_closed_surfaces(resolution, kind):
    """Sphere: eight +1/4 singularities (index sum 2 turns); torus: 0; genus 2: -2 turns."""
    for name, total in (("sphere", 8), ("torus", 0), ("genus2", -8)):
        g = fftorch.build_graph(surface(name, resolution), kind)
        r = solve_dedicated(g)
        s = fftorch.singularities(r.theta, g)
        assert s.index_sum.item() == total, name
        assert r.residual < 1e-10
        if name == "sphere":
            assert s.count.item() == 8 and s.n_positive.item() == 8 and (s.index[s.index != 0] == 1).all()
        # the eigenvector minimises the relaxed energy: no random unit field does better
        assert fftorch.energy(r.theta, g).item() <= fftorch.energy(random_field(g, range(8)), g).min().item()
        assert torch.isfinite(r.theta).all() and (r.norm > 0).all()


def test_dedicated_on_open_surfaces_solves_the_connection_laplacian():
    for name in ("bumps", "tube"):
        for kind in KINDS:
            g = fftorch.build_graph(surface(name), kind)
            r = solve_dedicated(g)
            z = torch.complex(r.vector[:, 0], r.vector[:, 1])
            rho = g.transport
            i, j = g.edge_index
            w = torch.polar(torch.ones_like(rho), 4 * rho)
            # L z at the free nodes: deg z_i - sum_j W_ij z_j, with W_ji = conj(W_ij)
            lz = torch.zeros_like(z)
            lz.index_add_(0, i, z[i] - w * z[j])
            lz.index_add_(0, j, z[j] - w.conj() * z[i])
            assert lz[~g.boundary].abs().max() < 1e-10
            assert torch.equal(r.theta[g.boundary], g.boundary_angle[g.boundary])


# -- the energy ------------------------------------------------------------------------------------


def naive_energy(theta_row, graph):
    i, j = graph.edge_index.tolist()
    rho = graph.transport.tolist()
    return sum(2 * (1 - math.cos(4 * (theta_row[a] - theta_row[b] - r))) for a, b, r in zip(i, j, rho))


@pytest.mark.parametrize("name", ["bumps", "genus2"])
@pytest.mark.parametrize("kind", KINDS)
def test_energy_forms_agree_with_a_naive_sum_and_autograd(name, kind):
    g = fftorch.build_graph(surface(name), kind)
    theta = random_field(g, range(3))
    want = torch.tensor([naive_energy(row, g) for row in theta.tolist()], dtype=torch.float64)
    for form in ("gather", "sparse"):
        assert torch.allclose(fftorch.energy(theta, g, form), want, rtol=1e-12, atol=1e-9), form
    x = theta[:, g.free_index]
    xa = x.clone().requires_grad_(True)
    from fftorch.energy import FrameFieldEnergy, energy_and_grad, hessian_vector_product, with_boundary

    fftorch.energy(with_boundary(xa, g), g).sum().backward()
    for form in ("gather", "free"):
        f, grad = field_objective(g, form)[0](x)
        assert torch.allclose(f, want, rtol=1e-12, atol=1e-9) and torch.allclose(grad, xa.grad, atol=1e-9), form
    fg = numpy_objective(g)
    for b in range(3):
        f, grad = fg(x[b].numpy())
        assert f == pytest.approx(want[b].item(), rel=1e-12) and np.allclose(grad, xa.grad[b].numpy(), atol=1e-9)
    for form in ("gather", "sparse"):
        _, full = energy_and_grad(theta, g, form)
        assert torch.allclose(full[:, g.free_index], xa.grad, atol=1e-9)
    # the Hessian product against autograd's
    t = theta.clone().requires_grad_(True)
    v = torch.randn_like(theta)
    (gr,) = torch.autograd.grad(fftorch.energy(t, g).sum(), t, create_graph=True)
    (hv,) = torch.autograd.grad((gr * v).sum(), t)
    assert torch.allclose(hessian_vector_product(theta, v, g), hv, atol=1e-8)
    loss = FrameFieldEnergy(g, free_only=True, reduction="none")
    assert torch.allclose(loss(x), want, rtol=1e-12, atol=1e-9) and "transport" in loss.state_dict()
    sparse = FrameFieldEnergy(g, "sparse")
    assert torch.allclose(sparse(theta), want, rtol=1e-12, atol=1e-9)


def test_a_seed_alone_equals_the_seed_in_a_batch_on_a_surface():
    g = fftorch.build_graph(surface("bumps"), "dual")
    batch = fftorch.solve(g, "lbfgs", "random", seeds=range(5), backend="torch")
    alone = fftorch.solve(g, "lbfgs", "random", seeds=[3], backend="torch")
    assert torch.equal(batch.theta[3], alone.theta[0]) and batch.iterations[3] == alone.iterations[0]
    assert batch.backend == "torch"


@pytest.mark.parametrize("backend", ["torch", "auto"])  # auto: the native backend where it is built
@pytest.mark.parametrize("method", ["lbfgs", "gd", "adam", "smooth", "newton", "scipy-lbfgsb"])
def test_every_solver_lowers_the_energy_on_a_surface(method, backend):
    g = fftorch.build_graph(surface("tube"), "primal")
    params = dict(iters=300) if method in ("adam", "smooth") else {}
    start = fftorch.energy(random_field(g, range(3)), g)
    r = fftorch.solve(g, method, "random", seeds=range(3), backend=backend, **params)
    if method != "scipy-lbfgsb":  # the others have a native version, which auto takes where it is built
        assert r.backend == ("torch" if backend == "torch" else native.auto_backend(g, g.dtype)), r.backend
    assert (r.energy < start).all()
    if method in ("lbfgs", "newton", "smooth", "scipy-lbfgsb"):
        _, grad = field_objective(g)[0](r.theta[:, g.free_index])
        assert grad.abs().max() < 1e-3, method
    assert r.hole_turning is None and r.twist.shape == (3, 1)


def test_fronts_carry_the_cross_along_the_transport():
    """A front start on a surface is smooth where it grows: its energy is far below a random
    field's, on both graphs; on a closed surface there is no front (a one-line ValueError)."""
    for kind in KINDS:
        g = fftorch.build_graph(surface("bumps"), kind)
        for init in ("front", "front-seq"):
            e = fftorch.energy(fftorch.initial_field(g, init), g).item()
            assert e < 0.5 * fftorch.energy(random_field(g, range(4)), g).min().item(), (kind, init)
    g = fftorch.build_graph(surface("sphere"), "primal")
    with pytest.raises(ValueError, match="closed surface has no boundary to grow a front from"):
        fftorch.initial_field(g, "front")


def test_hole_turning_is_refused_and_twist_is_kept_by_lbfgs():
    g = fftorch.build_graph(surface("tube"), "dual")
    ded = fftorch.solve(g, "dedicated")
    with pytest.raises(ValueError, match="hole_turning is defined on planar meshes only"):
        fftorch.hole_turning(ded.theta, g)
    polished = fftorch.solve(g, "lbfgs", "dedicated")
    assert torch.equal(polished.twist, ded.twist)
    assert polished.singularities.count.item() == ded.singularities.count.item()


# -- the planar limit -------------------------------------------------------------------------------


def gauge(graph) -> torch.Tensor:
    """Per node, an angle gamma with gamma_j = gamma_i + rho_ij (mod pi/2) along a spanning tree
    (the connection of a planar mesh is flat: the tree's choice does not matter)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order

    i, j = graph.edge_index.numpy()
    n = graph.n_nodes
    rho = graph.transport.numpy()
    adj = coo_matrix((np.r_[rho, -rho] + 10.0, (np.r_[i, j], np.r_[j, i])), shape=(n, n)).tocsr()
    order, pred = breadth_first_order(adj, 0, directed=False)
    gamma = np.zeros(n)
    for v in order[1:]:  # the tree, root first
        u = pred[v]
        gamma[v] = gamma[u] + (adj[u, v] - 10.0)
    return torch.from_numpy(gamma)


def rocker():
    return fftorch.load_mesh("rocker_coarse")  # sharp corners: the 4-fold rule and its bisectors


@pytest.mark.parametrize("make", [disk, annulus, grid, rocker])
@pytest.mark.parametrize("kind", KINDS)
def test_a_rotated_planar_mesh_on_the_surface_path_gives_the_planar_rows(make, kind):
    """The surface code on a planar mesh turned out of the xy-plane: a flat connection (every
    cycle's curvature 0), and, through the gauge that relates the frames, the energies (within
    1e-12 relative), indices and twists of today's planar code on the xy copy. L-BFGS from the
    front follows the same path up to rounding: the same topology, energies within 1e-8."""
    m = make()
    r = rotation((1.0, -2.0, 0.5), 0.9)
    m3 = mesh_from_arrays(np.c_[m.vertices, np.zeros(m.n_vertices)] @ r.T, m.faces, surface=True)
    flat, curved = fftorch.build_graph(m, kind), fftorch.build_graph(m3, kind)
    assert curved.is_surface and torch.equal(flat.edge_index, curved.edge_index) and torch.equal(flat.boundary, curved.boundary)
    assert curved.cycle_curvature.abs().max() < 1e-12
    gamma = gauge(curved)  # up to one constant: the root's frame in the plane
    first = int(torch.nonzero(flat.boundary)[0])
    gamma = gamma + (flat.boundary_angle - curved.boundary_angle - gamma)[first]
    # the boundary angles are the planar ones in the nodes' frames
    diff = (flat.boundary_angle - curved.boundary_angle - gamma)[flat.boundary]
    assert (diff / Q - torch.round(diff / Q)).abs().max() < 1e-9
    theta = random_field(flat, range(4))
    mapped = theta - gamma  # the same crosses in the surface's frames
    mapped[:, curved.boundary] = curved.boundary_angle[curved.boundary]
    assert torch.allclose(fftorch.energy(mapped, curved), fftorch.energy(theta, flat), rtol=1e-12, atol=1e-12)
    assert torch.equal(fftorch.singularities(mapped, curved).index, fftorch.singularities(theta, flat).index)
    # the default path projects the turned mesh back to a plane (another in-plane frame): the
    # frame-free runs give the same rows there too
    projected = fftorch.build_graph(mesh_from_arrays(np.c_[m.vertices, np.zeros(m.n_vertices)] @ r.T, m.faces), kind)
    assert not projected.is_surface
    runs = [("dedicated", None, 1e-12), ("lbfgs", "dedicated", 1e-12), ("lbfgs", "front", 1e-8)]
    for method, init, tol in runs:
        a = fftorch.solve(flat, method, init, backend="torch") if init else fftorch.solve(flat, method)
        for g in (curved, projected) if tol <= 1e-12 else (curved,):
            b = fftorch.solve(g, method, init, backend="torch") if init else fftorch.solve(g, method)
            assert abs(a.energy.item() - b.energy.item()) <= tol * max(1.0, a.energy.item()), (method, init)
            assert torch.equal(a.singularities.index, b.singularities.index)
            assert torch.equal(a.twist, b.twist)


# -- sweeps, figures and the surfaces study ------------------------------------------------------


def test_sweeps_plan_no_front_on_a_closed_surface():
    from fftorch.data import model_path
    from fftorch.experiments.config import SweepConfig
    from fftorch.experiments.plan import plan

    config = SweepConfig(meshes=[model_path("sphere_coarse"), model_path("tube_coarse")], runs=("dedicated", "lbfgs:front", "lbfgs:front-seq", "lbfgs:zero"), seeds=2)
    planned = {(u.mesh, u.run.text) for u in plan(config)}
    assert ("sphere_coarse", "lbfgs:front") not in planned and ("sphere_coarse", "lbfgs:front-seq") not in planned
    assert {("sphere_coarse", "lbfgs:zero"), ("tube_coarse", "lbfgs:front"), ("tube_coarse", "lbfgs:front-seq")} <= planned


def test_visibility_hides_what_the_surface_covers():
    from fftorch.experiments.figures3d import _visible, view_direction

    m = surface("sphere", "fine")
    points = np.array([[1.001, 0.0, 0.0], [-1.001, 0.0, 0.0], [0.0, 0.0, 1.001]])
    seen = _visible(points, view_direction(0.0, 0.0), m.vertices, m.faces, 1e-6)  # looking from +x
    assert seen.tolist() == [True, False, True]


def test_a_surface_sweep_draws_in_3d_and_the_study_judges_the_contrast(tmp_path):
    from fftorch.experiments.errors import SweepError
    from fftorch.experiments.figures import field_panel, fields_figure, new_figure
    from fftorch.experiments.figures3d import VIEWS
    from fftorch.experiments.study import run_study

    report = run_study("surfaces", tmp_path / "st", seeds=4, meshes=["tube_coarse"], log=lambda *a: None)
    text = report.read_text()
    assert "| tube_coarse |" in text and "The contrast holds on" in text
    import json

    summary = json.loads((tmp_path / "st" / "summary.json").read_text())
    (c,) = summary["contrast"]
    assert c["holds"] == (c["primal_held"] and c["dual_held"])
    entries = json.loads((tmp_path / "st" / "observations.json").read_text())
    zero = [e for e in entries if e["observation"] == 4 and e["variant"] == "zero"]
    assert zero and all(e["numbers"]["holes"] == 1 for e in zero)  # the tube's twist stands for its turning
    sweep_dir = tmp_path / "st" / "sweep"
    fig = fields_figure(sweep_dir, "tube_coarse", columns=["dedicated", "lbfgs:random"])
    assert sum(ax.name == "3d" for ax in fig.axes) == 2 * len(VIEWS) * 2
    _, ax = new_figure(figsize=(3, 3))
    with pytest.raises(SweepError, match="tube_coarse is a curved surface: draw it into a 3D axes"):
        field_panel(ax, sweep_dir, "tube_coarse", "dual", "dedicated")
    assert (sweep_dir / "figures" / "fields_tube_coarse.png").stat().st_size > 10000


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_surfaces_on_cuda_match_the_cpu():
    """The torch path on a GPU: the same energy and gradient as on the CPU, and L-BFGS ends with
    the same topology (atomics may change the last bits, so not bit for bit)."""
    for kind in KINDS:
        g = fftorch.build_graph(surface("genus2"), kind)
        gc = g.to("cuda")
        theta = random_field(g, range(4))
        assert torch.allclose(fftorch.energy(theta.cuda(), gc).cpu(), fftorch.energy(theta, g), rtol=1e-12)
        for form in ("gather", "free"):
            x = theta[:, g.free_index]
            _, a = field_objective(g, form)[0](x)
            _, b = field_objective(gc, form)[0](x.cuda())
            assert torch.allclose(b.cpu(), a, atol=1e-10), form
        cpu = fftorch.solve(g, "lbfgs", "dedicated", backend="torch")
        gpu = fftorch.solve(gc, "lbfgs", "dedicated")
        assert torch.equal(gpu.singularities.index.cpu(), cpu.singularities.index)


def test_repeated_smallest_eigenvalues_give_the_lowest_member_in_any_dtype():
    """The sphere's smallest connection-Laplacian eigenvalue is fourfold, the torus's twofold,
    genus 2's simple: the dedicated field is the eigenspace's lowest-energy normalised member, the
    same from a float32 graph, and on the torus the same under a renumbering of the faces."""
    from fftorch.solvers.dedicated import solve_dedicated

    for name, d in (("sphere", 4), ("torus", 2), ("genus2", 1)):
        g = fftorch.build_graph(surface(name), "dual")
        r, r32 = solve_dedicated(g), solve_dedicated(g.to(dtype=torch.float32))
        assert r.multiplicity == r32.multiplicity == d, name
        assert torch.allclose(r32.theta.double(), r.theta, atol=1e-5)
    m = surface("torus")
    perm = np.random.default_rng(1).permutation(m.n_faces)
    shuffled = mesh_from_arrays(m.vertices, m.faces[perm])
    for kind in KINDS:
        a, b = (solve_dedicated(fftorch.build_graph(x, kind)) for x in (m, shuffled))
        ea = fftorch.energy(a.theta, fftorch.build_graph(m, kind)).item()
        eb = fftorch.energy(b.theta, fftorch.build_graph(shuffled, kind)).item()
        assert abs(ea - eb) < 1e-9 * ea
    # the fine sphere: a rotation or a renumbering may land the search in another member, within
    # a few percent of the energy (docs/surfaces.md section 6), always eight +1/4 singularities
    m = surface("sphere", "fine")
    variants = [mesh_from_arrays(m.vertices @ rotation((1, 2, 3), 0.7).T, m.faces), mesh_from_arrays(m.vertices, m.faces[np.random.default_rng(0).permutation(m.n_faces)])]
    for kind in KINDS:
        ref = fftorch.build_graph(m, kind)
        e0 = fftorch.energy(solve_dedicated(ref).theta, ref).item()
        for x in variants:
            g = fftorch.build_graph(x, kind)
            r = solve_dedicated(g)
            s = fftorch.singularities(r.theta, g)
            assert s.count.item() == s.n_positive.item() == 8
            assert abs(fftorch.energy(r.theta, g).item() - e0) < 0.025 * e0


def test_the_sparse_loss_follows_edits_of_either_buffer():
    from fftorch.energy import FrameFieldEnergy

    g = fftorch.build_graph(surface("bumps"), "primal")
    theta = random_field(g, range(2))
    loss = FrameFieldEnergy(g, "sparse")
    before = loss(theta)
    perm = torch.randperm(g.n_edges, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        loss.edge_index.copy_(loss.edge_index[:, perm])  # the edges shuffled, their transport not
    gather = FrameFieldEnergy(g)
    with torch.no_grad():
        gather.edge_index.copy_(gather.edge_index[:, perm])
    assert torch.allclose(loss(theta), gather(theta), rtol=1e-12)
    assert not torch.allclose(loss(theta), before)
