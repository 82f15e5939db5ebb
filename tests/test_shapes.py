"""Tests of fftorch.mesh's outlines, generation, refinement, OBJ output and the shipped meshes/ files.

The structural checks here are written independently of ``fftorch.mesh.generate._check`` and of
the validator it calls.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from fftorch import mesh as shapes
from fftorch.mesh import generate
from fftorch.mesh.outlines import DOMAIN_EDGE_LENGTHS, DOMAIN_SHAPES

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MESH_DIR = os.path.join(REPO, "meshes")  # the checkout's folder: the one source of the shipped models
TEST_EDGE_LENGTH = 0.07  # coarse enough to keep the tests fast (~600 vertices)
N_CORNERS = {"ring": 0, "rocker": 11, "duck": 1, "gear": 56, "plate": 0, "annulus030": 0, "annulus070": 0}
N_LOOPS = {"ring": 2, "rocker": 3, "duck": 2, "gear": 2, "plate": 5, "annulus030": 2, "annulus070": 2}


# ---------------------------------------------------------------------------------------------
# Independent structural checks
# ---------------------------------------------------------------------------------------------


def _point_segment_distance(p, a, b):
    """Distance from points p [P, 2] to the closed polyline a[S] -> b[S] (nearest segment)."""
    ab = b - a
    t = np.clip(((p[:, None] - a[None]) * ab[None]).sum(-1) / (ab * ab).sum(-1)[None], 0.0, 1.0)
    d = p[:, None] - (a[None] + t[..., None] * ab[None])
    return np.sqrt((d * d).sum(-1))  # [P, S]


def assert_valid_mesh(v, f, loops):
    """Assert that (v [V, 2], f [F, 3]) is a valid planar mesh of the outline `loops`."""
    assert v.ndim == 2 and v.shape[1] == 2 and f.ndim == 2 and f.shape[1] == 3
    nv = len(v)
    assert f.min() >= 0 and f.max() < nv
    # all vertices referenced
    assert np.all(np.bincount(f.ravel(), minlength=nv) > 0)
    # counter-clockwise, non-degenerate
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * ((p1[:, 0] - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (p2[:, 0] - p0[:, 0]))
    assert area.min() > 0, f"{int((area <= 0).sum())} triangles with signed area <= 0"
    # angles: minimum, and interior angle sums of 2 pi (no overlap / double cover)
    ang = np.empty((len(f), 3))
    for k in range(3):
        e1 = v[f[:, (k + 1) % 3]] - v[f[:, k]]
        e2 = v[f[:, (k + 2) % 3]] - v[f[:, k]]
        cos = (e1 * e2).sum(1) / np.linalg.norm(e1, axis=1) / np.linalg.norm(e2, axis=1)
        ang[:, k] = np.arccos(np.clip(cos, -1, 1))
    assert np.degrees(ang.min()) > generate.MIN_ANGLE_DEG
    # each undirected edge in 1 or 2 faces; directed edges unique (consistent orientation)
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    und, cnt = np.unique(np.sort(he, axis=1), axis=0, return_counts=True)
    assert set(np.unique(cnt)) <= {1, 2}
    assert len(np.unique(he, axis=0)) == len(he)
    # one connected component
    g = coo_matrix((np.ones(len(he)), (he[:, 0], he[:, 1])), shape=(nv, nv))
    assert connected_components(g, directed=False)[0] == 1
    # boundary: each boundary vertex on exactly 2 boundary edges; loop count = outline loops
    bnd = und[cnt == 1]
    bdeg = np.bincount(bnd.ravel(), minlength=nv)
    assert set(np.unique(bdeg)) <= {0, 2}
    bg = coo_matrix((np.ones(len(bnd)), (bnd[:, 0], bnd[:, 1])), shape=(nv, nv))
    n_comp, label = connected_components(bg, directed=False)
    bverts = np.flatnonzero(bdeg)
    loop_of = label[bverts]
    assert len(np.unique(loop_of)) == len(loops)
    # Euler characteristic of a disk with holes (catches non-manifold vertices)
    assert nv - len(und) + len(f) == 2 - len(loops)
    angle_sum = np.bincount(f.ravel(), weights=ang.ravel(), minlength=nv)
    interior = bdeg == 0
    np.testing.assert_allclose(angle_sum[interior], 2 * np.pi, atol=1e-8)
    # boundary vertices lie on the outline; each mesh boundary loop follows one outline loop
    dist = np.stack([_point_segment_distance(v[bverts], lp, np.roll(lp, -1, axis=0)).min(1) for lp in loops], 1)
    assert dist.min(1).max() < 1e-9
    nearest_loop = dist.argmin(1)
    pairs = {(int(a), int(b)) for a, b in zip(loop_of, nearest_loop)}
    assert len(pairs) == len(loops) and {b for _, b in pairs} == set(range(len(loops)))
    # every sharp corner of the outline is a vertex, bit-exact
    corners = np.concatenate([lp[shapes.sharp_corners(lp)] for lp in loops])
    if len(corners):
        hits = (v[None, :, :] == corners[:, None, :]).all(-1).any(1)
        assert hits.all(), f"missing corners: {corners[~hits]}"
    return {"min_angle_deg": float(np.degrees(ang.min())), "n_loops": len(loops)}


# ---------------------------------------------------------------------------------------------
# Outlines
# ---------------------------------------------------------------------------------------------


def test_shapes_tuple():
    assert shapes.SHAPES == ("ring", "rocker", "duck")
    assert DOMAIN_SHAPES == ("gear", "plate", "annulus030", "annulus070")
    assert not set(DOMAIN_SHAPES) & set(shapes.SHAPES + shapes.EXTRA_SHAPES)


def _default_mesh(name, res):
    """The mesh shipped as meshes/{name}_{res}.obj (default_mesh; the domains' edge lengths are
    DOMAIN_EDGE_LENGTHS, part of DEFAULT_EDGE_LENGTHS)."""
    assert shapes.DEFAULT_EDGE_LENGTHS[name] == (DOMAIN_EDGE_LENGTHS[name] if name in DOMAIN_SHAPES else shapes.DEFAULT_EDGE_LENGTHS[name])
    return shapes.default_mesh(name, res)


@pytest.mark.parametrize("name", shapes.SHAPES + DOMAIN_SHAPES)
def test_outline_loops(name):
    loops = shapes.outline(name)
    assert len(loops) == N_LOOPS[name]
    for k, lp in enumerate(loops):
        assert lp.dtype == np.float64 and lp.ndim == 2 and lp.shape[1] == 2 and len(lp) >= 3
        area = 0.5 * np.sum(lp[:, 0] * np.roll(lp[:, 1], -1) - np.roll(lp[:, 0], -1) * lp[:, 1])
        assert (area > 0) == (k == 0), "outer loop CCW, holes CW"
    assert sum(len(shapes.sharp_corners(lp)) for lp in loops) == N_CORNERS[name]
    loops[0][:] = 0  # a fresh copy each call
    assert np.abs(shapes.outline(name)[0]).max() > 0


def test_ring_geometry():
    outer, inner = shapes.outline("ring")
    np.testing.assert_allclose(np.linalg.norm(outer, axis=1), 1.0)
    np.testing.assert_allclose(np.linalg.norm(inner, axis=1), 0.5)


def test_domain_geometry():
    for name, r_in in (("annulus030", 0.3), ("annulus070", 0.7)):
        outer, inner = shapes.outline(name)
        np.testing.assert_allclose(np.linalg.norm(outer, axis=1), 1.0)
        np.testing.assert_allclose(np.linalg.norm(inner, axis=1), r_in)
    outer, hole = shapes.outline("gear")
    r = np.linalg.norm(outer, axis=1)
    corners = shapes.sharp_corners(outer)
    assert np.isclose(r.max(), 1.0) and np.isclose(r.min(), 0.8)
    assert np.isclose(r[corners], 1.0).sum() == 28 and np.isclose(r[corners], 0.8).sum() == 28  # 14 teeth
    np.testing.assert_allclose(np.linalg.norm(hole, axis=1), 0.3)
    loops = shapes.outline("plate")
    radii = [float(np.ptp(lp[:, 0]) / 2) for lp in loops[1:]]
    assert len(set(np.round(radii, 6))) == 4  # four holes, all different
    for i in range(len(loops)):  # no two loops within 0.25 of each other (nor touching)
        for j in range(i + 1, len(loops)):
            d = np.linalg.norm(loops[i][:, None] - loops[j][None], axis=-1).min()
            assert d > 0.25, (i, j, d)


def test_rocker_size():
    extent = np.ptp(shapes.outline("rocker")[0], axis=0)
    assert 2.0 <= extent.max() <= 4.0


def test_unknown_name():
    with pytest.raises(ValueError, match=r"unknown shape 'teapot'; valid names: ring, rocker, duck"):
        shapes.outline("teapot")
    with pytest.raises(ValueError, match="valid names"):
        shapes.generate_mesh("teapot", 0.1)
    with pytest.raises(ValueError, match="valid resolutions"):
        shapes.default_mesh("ring", "medium")


def test_bad_edge_length():
    for h in (0.0, -0.1, float("nan"), 5.0):
        with pytest.raises(ValueError, match="edge_length"):
            shapes.generate_mesh("ring", h)


# ---------------------------------------------------------------------------------------------
# Generation
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", shapes.SHAPES)
def test_generate_mesh_valid_and_deterministic(name):
    v, f = shapes.generate_mesh(name, TEST_EDGE_LENGTH)
    assert v.dtype == np.float64 and f.dtype == np.int64
    assert_valid_mesh(v, f, shapes.outline(name))
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    mean_len = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1).mean()
    assert abs(mean_len / TEST_EDGE_LENGTH - 1) < 0.15
    v2, f2 = shapes.generate_mesh(name, TEST_EDGE_LENGTH)
    assert v.tobytes() == v2.tobytes() and f.tobytes() == f2.tobytes()
    stats = shapes.mesh_stats(v, f)
    assert stats["n_vertices"] == len(v) and stats["n_faces"] == len(f)
    assert stats["n_boundary_loops"] == len(shapes.outline(name))


def test_mesh_from_arrays_accepts_generated():
    v, f = shapes.generate_mesh("rocker", TEST_EDGE_LENGTH)
    m = shapes.mesh_from_arrays(v, f, "rocker")
    assert np.array_equal(m.vertices, v) and np.array_equal(m.faces, f) and not m.flipped.any()


def _interior_mask(f, nv):
    he = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    und, cnt = np.unique(he, axis=0, return_counts=True)
    interior = np.ones(nv, dtype=bool)
    interior[und[cnt == 1].ravel()] = False
    return interior


def test_check_detects_and_smooth_repairs_folds():
    v, f = shapes.generate_mesh("ring", 0.1)
    interior = _interior_mask(f, len(v))
    rng = np.random.default_rng(0)
    for u in rng.choice(np.flatnonzero(interior), size=3, replace=False):
        w = f[(f == u).any(1)][0]
        w = w[w != u][0]
        bad = v.copy()
        bad[u] = v[u] + 1.6 * (v[w] - v[u])  # push the vertex past a neighbour: folds triangles
        with pytest.raises(shapes.MeshGenerationError, match="folded"):
            generate._check(bad, f)
        fixed = generate._smooth(bad, f, interior)
        generate._check(fixed, f, n_loops=2, min_angle_deg=generate.MIN_ANGLE_DEG)
        assert np.array_equal(fixed[~interior], v[~interior])  # boundary untouched


def test_check_rejects_structural_errors():
    v, f = shapes.generate_mesh("ring", 0.1)
    with pytest.raises(shapes.MeshGenerationError, match="unreferenced"):
        generate._check(np.concatenate([v, [[5.0, 5.0]]]), f)
    with pytest.raises(shapes.MeshGenerationError, match="boundary loops"):
        generate._check(v, f, n_loops=1)
    with pytest.raises(shapes.MeshGenerationError, match="folded"):
        generate._check(v, f[:, [0, 2, 1]])
    with pytest.raises(shapes.MeshGenerationError, match="minimum angle"):
        generate._check(v, f, min_angle_deg=60.0)
    two = np.concatenate([f, f + len(v)])  # two copies side by side: two components
    with pytest.raises(shapes.MeshGenerationError, match="components"):
        generate._check(np.concatenate([v, v + [3.0, 0.0]]), two)


# ---------------------------------------------------------------------------------------------
# OBJ output and the shipped files
# ---------------------------------------------------------------------------------------------


def _load_obj(path):
    import trimesh

    m = trimesh.load(path, process=False, force="mesh", maintain_order=True)
    v = np.asarray(m.vertices, dtype=np.float64)
    assert v.shape[1] == 3 and np.all(v[:, 2] == 0)
    return np.ascontiguousarray(v[:, :2]), np.asarray(m.faces, dtype=np.int64)


def test_write_obj_roundtrip(tmp_path):
    v = np.array([[0.0, 0.0], [1.0 / 3.0, -0.0], [np.pi, 1e-17]])
    f = np.array([[0, 1, 2]])
    path = tmp_path / "tri.obj"
    shapes.write_obj(path, v, f)
    text = path.read_text()
    assert text.splitlines() == [
        "v 0 0 0", f"v {1 / 3:.17g} 0 0", f"v {np.pi:.17g} 1.0000000000000001e-17 0", "f 1 2 3"]
    assert os.listdir(tmp_path) == ["tri.obj"]  # no temporary file left behind
    v2, f2 = _load_obj(str(path))
    assert np.array_equal(v2, v + 0.0) and np.array_equal(f2, f)


@pytest.mark.parametrize("name", shapes.SHAPES + DOMAIN_SHAPES)
def test_shipped_files(name):
    counts = {}
    for res in shapes.RESOLUTIONS:
        path = os.path.join(MESH_DIR, f"{name}_{res}.obj")
        assert os.path.getsize(path) < 400 * 1024
        v, f = _load_obj(path)
        assert_valid_mesh(v, f, shapes.outline(name))
        counts[res] = len(v)
    assert 800 <= counts["coarse"] <= 1300
    assert 3.8 <= counts["fine"] / counts["coarse"] <= 5.2


@pytest.mark.parametrize("name", shapes.SHAPES + DOMAIN_SHAPES)
def test_shipped_files_match_regeneration(name, tmp_path):
    for res in shapes.RESOLUTIONS:
        path = os.path.join(MESH_DIR, f"{name}_{res}.obj")
        v, f = _default_mesh(name, res)
        shapes.write_obj(tmp_path / "x.obj", v, f)
        with open(path, "rb") as fh:
            assert fh.read() == (tmp_path / "x.obj").read_bytes(), f"{path} differs from a regeneration"
        v2, f2 = _load_obj(path)
        assert np.array_equal(v, v2) and np.array_equal(f, f2)  # 17 digits: exact round trip


def test_check_rejects_non_manifold_vertex():
    v = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    f = np.array([[0, 1, 2], [0, 3, 4]])  # two triangles sharing only vertex 0 (a bow tie)
    with pytest.raises(shapes.MeshGenerationError, match="non-manifold vertices"):
        generate._check(v, f)


def test_seed_changes_mesh():
    v0, f0 = shapes.generate_mesh("duck", TEST_EDGE_LENGTH, seed=0)
    v1, f1 = shapes.generate_mesh("duck", TEST_EDGE_LENGTH, seed=1)
    assert v0.shape != v1.shape or not np.array_equal(v0, v1)
    assert_valid_mesh(v1, f1, shapes.outline("duck"))


def test_mesh_outline_custom_loops():
    """Any loop orientation, a repeated closing point, and a thin slanted slot hole (whose
    boundary edges the initial Delaunay triangulation misses and must recover)."""
    outer = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])  # clockwise, closed
    slot = np.array([[0.2, 0.5], [0.8, 0.5], [0.85, 0.52], [0.25, 0.52]])  # counter-clockwise
    v, f = shapes.mesh_outline([outer, slot], 0.1)
    loops = [outer[:-1][::-1], slot[::-1]]
    assert_valid_mesh(v, f, loops)
    assert np.array_equal(shapes.mesh_outline([outer, slot], 0.1)[0], v)


def test_independent_of_pymeshlab_state():
    """pymeshlab remembers the last filter parameters used; generation must not depend on them."""
    import pymeshlab

    v0, f0 = shapes.generate_mesh("ring", 0.1)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.c_[v0, np.zeros(len(v0))], face_matrix=f0.astype(np.int32)))
    ms.meshing_isotropic_explicit_remeshing(iterations=1, selectedonly=True, smoothflag=False, swapflag=False,
                                            featuredeg=5.0, targetlen=pymeshlab.PercentageValue(5.0))
    v1, f1 = shapes.generate_mesh("ring", 0.1)
    assert np.array_equal(v0, v1) and np.array_equal(f0, f1)


# ---------------------------------------------------------------------------------------------
# Refinement
# ---------------------------------------------------------------------------------------------


def test_subdivide_against_naive_midpoints():
    from _meshes import annulus

    m = annulus(3)
    edges = {tuple(sorted((a, b))) for f in m.faces.tolist() for a, b in zip(f, f[1:] + f[:1])}
    s = shapes.subdivide(m)
    assert (s.n_vertices, s.n_faces) == (m.n_vertices + len(edges), 4 * m.n_faces)
    np.testing.assert_array_equal(s.vertices[: m.n_vertices], m.vertices)  # originals first
    midpoints = sorted(tuple((0.5 * (m.vertices[a] + m.vertices[b])).tolist()) for a, b in edges)
    assert sorted(map(tuple, s.vertices[m.n_vertices:].tolist())) == midpoints
    area = lambda v, f: 0.5 * ((v[f[:, 1], 0] - v[f[:, 0], 0]) * (v[f[:, 2], 1] - v[f[:, 0], 1])
                               - (v[f[:, 1], 1] - v[f[:, 0], 1]) * (v[f[:, 2], 0] - v[f[:, 0], 0]))
    children = area(s.vertices, s.faces).reshape(-1, 4)  # the 4 children of each face, in face order
    np.testing.assert_allclose(children, np.repeat(area(m.vertices, m.faces)[:, None] / 4, 4, axis=1), rtol=1e-9)
    two = shapes.subdivide(m, levels=2)
    assert two.n_faces == 16 * m.n_faces and np.array_equal(two.vertices, shapes.subdivide(s).vertices)
    zero = shapes.subdivide(m, levels=0)
    assert np.array_equal(zero.vertices, m.vertices) and np.array_equal(zero.faces, m.faces)
    with pytest.raises(ValueError, match="levels must be >= 0"):
        shapes.subdivide(m, levels=-1)
