"""Meshes that are planar but not at z = const, and meshes that are locally valid but do not embed
(a double cover, a T-junction, overlapping boundary edges), and coordinates at the ends of the
float64 range: each accepted with the same answer, or refused with a true message."""

from __future__ import annotations

import math

import numpy as np
import pytest

import fftorch
from fftorch.mesh import MeshError, mesh_from_arrays
from _meshes import annulus, grid


def _rotation_3d(axis, angle: float) -> np.ndarray:
    """Rodrigues' rotation matrix about a unit ``axis``."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * (kx @ kx)


@pytest.mark.parametrize("axis, angle", [((1, 0, 0), 0.4), ((1, 2, 3), 1.1), ((0, 1, 0), math.pi / 2), ((1, 1, 0), math.pi)])
@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_a_tilted_plane_gives_the_planar_answer(axis, angle, kind):
    """A shipped model rotated out of the xy-plane (and shifted) is accepted, mapped to its own
    plane, and gives the same dedicated topology and energy as its xy copy. A tilted plane is seen
    from the side its triangles face, so the mesh keeps its winding; a mesh at constant z is seen
    from +z whatever its winding (as a [V, 2] mesh), so the copy turned over by pi about a
    horizontal axis is the mirror image: every triangle reversed, the same topology."""
    mesh = fftorch.load_mesh("rocker_coarse")
    xyz = np.c_[mesh.vertices, np.zeros(mesh.n_vertices)] @ _rotation_3d(axis, angle).T + np.array([3.0, -2.0, 7.0])
    tilted = mesh_from_arrays(xyz, mesh.faces, source="tilted")
    a = fftorch.solve(fftorch.build_graph(mesh, kind), "dedicated")
    b = fftorch.solve(fftorch.build_graph(tilted, kind), "dedicated")
    assert a.singularities.count.tolist() == b.singularities.count.tolist()
    assert a.singularities.index_sum.tolist() == b.singularities.index_sum.tolist()
    assert abs(a.energy.item() - b.energy.item()) <= 1e-12 * a.energy.item()
    # the in-plane coordinates are the xy copy up to a rigid motion: the same edge lengths
    e = mesh.faces[:, [0, 1]]
    la = np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1)
    lb = np.linalg.norm(tilted.vertices[e[:, 0]] - tilted.vertices[e[:, 1]], axis=1)
    assert np.allclose(la, lb, rtol=1e-12)
    turned_over = np.isclose(_rotation_3d(axis, angle)[2, 2], -1.0)
    assert tilted.flipped.all() if turned_over else not tilted.flipped.any()


def test_z_constant_keeps_x_and_y_bitwise():
    mesh = grid(3, 3)
    flat = mesh_from_arrays(np.c_[mesh.vertices, np.full(mesh.n_vertices, 5.0)], mesh.faces)
    assert np.array_equal(flat.vertices, mesh.vertices) and np.array_equal(flat.faces, mesh.faces)


def test_a_bent_mesh_is_refused_with_its_distance_when_planar_only():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.01]], dtype=float) @ _rotation_3d((1, 1, 1), 0.7).T
    with pytest.raises(MeshError, match=r"^bent: mesh is not planar \(a vertex lies 0\.0025 from the best-fit plane"):
        mesh_from_arrays(v, [[0, 1, 2], [0, 2, 3]], source="bent", surface=False)
    assert mesh_from_arrays(v, [[0, 1, 2], [0, 2, 3]], source="bent").is_surface  # by default: a surface


def _double_annulus(n: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """An annulus covered twice: 2n sectors going round twice, the points of the second turn on
    top of the first (distinct vertices). Every interior angle sum is 2 pi, every edge has two
    triangles or is a boundary edge, no boundary edges cross at an interior point."""
    k = np.arange(2 * n)
    a = 2 * math.pi * k / n
    inner = np.stack([0.5 * np.cos(a), 0.5 * np.sin(a)], axis=1)
    outer = np.stack([np.cos(a), np.sin(a)], axis=1)
    v = np.concatenate([inner, outer])
    i0, i1 = k, (k + 1) % (2 * n)
    o0, o1 = i0 + 2 * n, i1 + 2 * n
    faces = np.concatenate([np.stack([i0, o0, o1], 1), np.stack([i0, o1, i1], 1)])
    return v, faces


@pytest.mark.parametrize("wobble", [0.0, 1e-3])
def test_a_double_cover_is_refused(wobble):
    """Exactly on top of itself, or with the second turn moved outward by up to 0.1%: a boundary
    that winds twice around the hole cannot be simple, so it touches or crosses itself."""
    v, f = _double_annulus()
    n = len(v) // 4
    second = np.r_[np.arange(n, 2 * n), np.arange(3 * n, 4 * n)]
    v = v.copy()
    v[second] *= 1.0 + wobble * (1.0 + np.sin(np.arange(second.size))[:, None] ** 2)
    with pytest.raises(MeshError, match=r"^double: (folded mesh, boundary edges cross|\d+ pairs of boundary edges touch)"):
        mesh_from_arrays(v, f, source="double")


def test_turning_numbers_of_closed_walks():
    """The check that refuses a hole walked the wrong way (a second outer boundary inside the
    first, which covers the inside twice) and any loop that winds more than once: a circle, the
    same circle walked backwards, a limacon with an inner loop (+2), a figure eight (0)."""
    from fftorch.mesh.validate import _turning_numbers

    t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    curves = {
        1: np.stack([np.cos(t), np.sin(t)], 1),
        -1: np.stack([np.cos(-t), np.sin(-t)], 1),
        2: np.stack([(0.5 + np.cos(t)) * np.cos(t), (0.5 + np.cos(t)) * np.sin(t)], 1),
        0: np.stack([np.sin(t), np.sin(t) * np.cos(t)], 1),
    }
    walk = np.arange(len(t))
    for expected, xy in curves.items():
        assert _turning_numbers(xy, [walk])[0] == pytest.approx(expected, abs=1e-9)


def test_a_nested_loop_walked_counter_clockwise_turns_plus_one():
    """What the validator's hole check sees when a hole is walked the wrong way (a second outer
    boundary inside the first, as a strip that covers the inside twice makes): two nested
    squares, both counter-clockwise, both turn +1, where a hole must turn -1."""
    from fftorch.mesh import validate

    inner = np.array([[1, 1], [2, 1], [2, 2], [1, 2]], dtype=float)
    outer = np.array([[0, 0], [3, 0], [3, 3], [0, 3]], dtype=float)
    walks = [np.arange(4), np.arange(4, 8)]
    turning = validate._turning_numbers(np.concatenate([outer, inner]), walks)
    assert turning.tolist() == pytest.approx([1.0, 1.0])
    assert validate._turning_numbers(np.concatenate([outer, inner[::-1]]), walks).tolist() == pytest.approx([1.0, -1.0])


def _c_shape(extra_vertices, extra_faces, angle: float = 0.0):
    """A C of unit grid cells (3 x 3 without the middle and right cells of the middle row),
    opening to the right, plus triangles that close the opening from the top arm."""
    cells = [(0, 0), (1, 0), (2, 0), (0, 1), (0, 2), (1, 2), (2, 2)]
    vid = lambda i, j: 4 * j + i  # noqa: E731 (grid vertex (i, j), 0 <= i, j <= 3)
    faces = []
    for i, j in cells:
        a, b, c, d = vid(i, j), vid(i + 1, j), vid(i + 1, j + 1), vid(i, j + 1)
        faces += [[a, b, c], [a, c, d]]
    xy = np.array([[i, j] for j in range(4) for i in range(4)], dtype=float)
    xy = np.concatenate([xy, np.asarray(extra_vertices, dtype=float).reshape(-1, 2)])
    faces = np.concatenate([faces, extra_faces])
    used = np.unique(faces)
    remap = np.full(len(xy), -1)
    remap[used] = np.arange(used.size)
    xy = xy[used]
    c, s = math.cos(angle), math.sin(angle)
    return xy @ np.array([[c, s], [-s, c]]), remap[faces]


@pytest.mark.parametrize("angle", [0.0, 0.37])
def test_a_t_junction_is_refused(angle):
    """A triangle hanging from the top arm whose apex lies on the bottom arm's top edge (a
    boundary vertex inside another boundary edge, the triangles sharing no edge there): the
    region it closes off is not counted as a hole, it is refused. Rotated by 0.37 rad the apex
    is on the edge only up to rounding, and still refused."""
    v, f = _c_shape([[2.5, 1.0]], [[11, 10, 16]], angle)  # (3,2), (2,2), apex (2.5, 1)
    with pytest.raises(MeshError, match=r"^tee: \d+ pairs of boundary edges touch without sharing a vertex \(a boundary vertex on another boundary edge, a T-junction"):
        mesh_from_arrays(v, f, source="tee")


def test_collinear_overlapping_boundary_edges_are_refused():
    """Two triangles hanging from the top arm whose bottom edge lies along the bottom arm's top
    edge, overlapping it (both ends inside it)."""
    v, f = _c_shape([[2.2, 1.0], [2.8, 1.0]], [[10, 16, 17], [10, 17, 11]])
    with pytest.raises(MeshError, match=r"^overlap: \d+ pairs of boundary edges touch without sharing a vertex"):
        mesh_from_arrays(v, f, source="overlap")


def test_the_c_shape_itself_is_valid():
    v, f = _c_shape([], np.zeros((0, 3), dtype=int))
    mesh = mesh_from_arrays(v, f, source="c")
    assert fftorch.build_graph(mesh, "primal").n_holes == 0


@pytest.mark.parametrize("scale", [1e-300, 1e-200, 1e200, 1e300])
def test_extreme_coordinates_are_accepted(scale):
    """No false "degenerate" or "coincide" verdicts at 1e-300 or 1e300, holes found the same."""
    mesh = annulus()
    big = mesh_from_arrays(mesh.vertices * scale, mesh.faces, source="scaled")
    assert np.array_equal(big.faces, mesh.faces)
    for kind in ("primal", "dual"):
        a, b = fftorch.build_graph(mesh, kind), fftorch.build_graph(big, kind)
        assert a.n_holes == b.n_holes == 1
        assert np.allclose(a.boundary_angle.numpy(), b.boundary_angle.numpy(), atol=1e-14)


def test_coordinates_beyond_the_float64_range_are_refused_truthfully():
    mesh = grid(2, 2)
    v = mesh.vertices * 1.7e308 - 0.8e308  # finite coordinates whose extent overflows
    with pytest.raises(MeshError, match=r"^huge: coordinates span more than the float64 range"):
        mesh_from_arrays(v, mesh.faces, source="huge")
