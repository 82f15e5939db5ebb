"""fftorch.mesh: every validation error, what a loaded mesh keeps, the OBJ reader, and the
validator's primitives (components, boundary loops, boundary crossings) against naive references.

Errors are checked with ``pytest.raises(MeshError, match=...)`` where the pattern requires the
message to start with the file path (or the ``source`` label) and to name the problem.
Real meshes: the shipped models always, ``../shared/meshes`` as an extra layer where present.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

import fftorch
from _meshes import SHIPPED_FILES, grid, mesh_files, random_graph
from fftorch.mesh import MeshError, boundary_loops, load_mesh, mesh_from_arrays, read_obj
from fftorch.mesh.validate import boundary_crossings, count_components

# name: (V, F, boundary loops, winding), transcribed from ../shared/meshes/SOURCES.md
SHARED_TABLE = {
    "duck.obj": (1082, 1991, 2, "CW"),
    "rocker_arm_profile.obj": (2810, 5184, 2, "CCW"),
    "ring_annulus.obj": (1041, 1890, 2, "CCW"),
    "gmds_link2holes.obj": (8289, 16062, 3, "CCW"),
    "gmds_link3holes.obj": (1146, 2074, 4, "CCW"),
    "gmds_bracket_notched.obj": (832, 1508, 2, "CW"),
    "gmds_ellipse_hole.obj": (1953, 3684, 2, "CW"),
    "gmds_disk3holes.obj": (5334, 10240, 4, "CW"),
    "gmds_plate1hole.obj": (3759, 7219, 2, "CW"),
    "gmds_plate8holes.obj": (5435, 10352, 9, "CW"),
    "woody.obj": (694, 1267, 1, "CCW"),
    "alligator.obj": (3208, 5981, 1, "CCW"),
    "kangaroo.obj": (1508, 2700, 1, "CCW"),
    "clover.obj": (8603, 16733, 1, "CW"),
    "fanpart2D.off": (404, 710, 1, "CCW"),
}

# shipped model: boundary loops (the outlines: the ring's hole, the rocker's two holes, the duck's eye)
SHIPPED_LOOPS = {"ring": 2, "rocker": 3, "duck": 2}


# --------------------------------------------------------------------------------------------
# independent helpers (no fftorch code)


def naive_obj(path):
    """``v`` and ``f`` lines of an OBJ, in file order; faces 0-based (negative = relative)."""
    verts, faces = [], []
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            verts.append([float(x) for x in parts[1:4]])
        elif parts[0] == "f":
            idx = [int(p.split("/")[0]) for p in parts[1:]]
            assert len(idx) == 3, f"naive parser: only triangles, got {line!r}"
            faces.append([i - 1 if i > 0 else len(verts) + i for i in idx])
    return np.array(verts, dtype=np.float64), np.array(faces, dtype=np.int64)


def naive_off(path):
    """Vertices and faces of an ASCII OFF file, in file order."""
    rows = []
    for line in Path(path).read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            rows.append(line.split())
    assert rows[0][0] == "OFF"
    nv, nf = int(rows[1][0]), int(rows[1][1])
    verts = np.array([[float(x) for x in r[:3]] for r in rows[2 : 2 + nv]])
    faces = []
    for r in rows[2 + nv : 2 + nv + nf]:
        assert int(r[0]) == 3
        faces.append([int(x) for x in r[1:4]])
    return verts, np.array(faces, dtype=np.int64)


def naive_read(path):
    return naive_off(path) if str(path).lower().endswith(".off") else naive_obj(path)


def areas(v, f):
    v = np.asarray(v, dtype=np.float64)[:, :2]
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def count_boundary_loops(faces, n_vertices):
    """Boundary edges = undirected edges used by one face; loops = components of that edge graph."""
    faces = np.asarray(faces)
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, cnt = np.unique(e, axis=0, return_counts=True)
    b = uniq[cnt == 1]
    if len(b) == 0:
        return 0
    adj = coo_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(n_vertices, n_vertices))
    _, labels = connected_components(adj, directed=False)
    return len(np.unique(labels[np.unique(b)]))


def is_rotation(face, ref):
    face, ref = list(face), list(ref)
    return any(face == ref[k:] + ref[:k] for k in range(3))


def check_face_correspondence(loaded, raw_faces, raw_areas):
    """Each loaded face is a cyclic rotation of the input face, or of its reversal where flipped."""
    assert loaded.flipped is not None and loaded.flipped.dtype == bool
    np.testing.assert_array_equal(loaded.flipped, raw_areas < 0)
    for out, inp, flip in zip(loaded.faces.tolist(), raw_faces.tolist(), loaded.flipped.tolist()):
        ref = inp[::-1] if flip else inp
        assert is_rotation(out, ref), (out, inp, flip)


def mesh_error(source, problem):
    """``match`` pattern: the message starts with ``source`` and names ``problem`` (a regex)."""
    return "^" + re.escape(str(source)) + ": .*(" + problem + ")"


# --------------------------------------------------------------------------------------------
# small synthetic inputs (vertices, faces), each failing one check

SQUARE_V = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]]
SQUARE_F = [[0, 1, 2], [0, 2, 3]]


def _fan_points(degrees, radius=1.0):
    ang = np.radians(degrees)
    return [[0.0, 0.0]] + [[radius * math.cos(a), radius * math.sin(a)] for a in ang]


def _double_cover():
    """Interior vertex 0 surrounded by 7 CCW triangles whose ring winds twice (angle sum 4*pi)."""
    a = 4 * np.pi * np.arange(7) / 7
    v = [[0.0, 0.0]] + [[math.cos(x), math.sin(x)] for x in a]
    f = [[0, 1 + i, 1 + (i + 1) % 7] for i in range(7)]
    return v, f


TOPOLOGY_CASES = {
    # 3 triangles on the edge 0-1
    "nonmanifold_edge": (
        [[0, 0], [1, 0], [0.5, 1], [0.5, -1], [0.2, 2]],
        [[0, 1, 2], [0, 1, 3], [0, 1, 4]],
        r"non-manifold edges .*0-1.*in 3 triangles",
    ),
    # fan 0-45-90-135 degrees, then a 4th triangle folds back over to 60 degrees: edge 0-4 has
    # both of its triangles on the same side
    "folded_fan": (
        _fan_points([0, 45, 90, 135, 60]),
        [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]],
        r"folded mesh, 1 edges have both triangles on the same side",
    ),
    # same fold, input triangles given with mixed windings (CW ones are re-oriented first)
    "folded_fan_mixed_winding": (
        _fan_points([0, 45, 90, 135, 60]),
        [[0, 2, 1], [0, 2, 3], [0, 4, 3], [0, 5, 4]],
        r"folded mesh, 1 edges have both triangles on the same side",
    ),
    "double_cover": (*_double_cover(), r"folded mesh, angles around 1 interior vertices do not sum to 2\*pi"),
    # bowtie: two triangles touching only at vertex 0
    "bowtie": (
        [[0, 0], [1, 0], [1, 1], [-1, 0], [-1, -1]],
        [[0, 1, 2], [0, 3, 4]],
        r"non-manifold vertices \(first: 0",
    ),
    "two_components": (
        [[0, 0], [1, 0], [0, 1], [5, 5], [6, 5], [5, 6]],
        [[0, 1, 2], [3, 4, 5]],
        r"2 connected components",
    ),
    # closed planar surfaces: the 'no boundary' branch is unreachable for them (the signed areas
    # of a closed oriented surface sum to 0, so once all are positive some edge is folded);
    # the fold check fires first, with a clear message
    "closed_double_sided_triangle": (
        [[0, 0], [1, 0], [0, 1]],
        [[0, 1, 2], [0, 2, 1]],
        r"folded mesh, 3 edges have both triangles on the same side",
    ),
    "closed_flattened_octahedron": (
        [[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0.1, 0, 0], [-0.1, 0, 0]],
        [[4, 0, 1], [4, 1, 2], [4, 2, 3], [4, 3, 0], [5, 1, 0], [5, 2, 1], [5, 3, 2], [5, 0, 3]],
        r"folded mesh, 4 edges have both triangles on the same side",
    ),
}


# --------------------------------------------------------------------------------------------
# errors of load_mesh


def test_mesh_error_is_value_error():
    assert issubclass(MeshError, ValueError)
    assert fftorch.MeshError is fftorch.mesh.MeshError


def test_missing_file(tmp_path):
    path = tmp_path / "nope.obj"
    with pytest.raises(MeshError, match=mesh_error(path, "no such file")) as info:
        load_mesh(path)
    assert isinstance(info.value, ValueError)


def test_directory(tmp_path):
    path = tmp_path / "folder.obj"
    path.mkdir()
    with pytest.raises(MeshError, match=mesh_error(path, "is a directory")):
        load_mesh(path)


@pytest.mark.parametrize("name, shown", [("mesh.txt", "'.txt'"), ("mesh.vtk", "'.vtk'"), ("mesh", "'(none)'")])
def test_unsupported_suffix(tmp_mesh, name, shown):
    path = tmp_mesh(name, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(MeshError, match=mesh_error(path, "unsupported format " + re.escape(shown))) as info:
        load_mesh(path)
    for suffix in (".obj", ".off", ".ply", ".stl"):
        assert suffix in str(info.value)


@pytest.mark.parametrize("suffix", ["obj", "off", "ply", "stl", "OBJ"])
def test_empty_file(tmp_mesh, suffix):
    path = tmp_mesh(f"empty.{suffix}", b"")
    assert path.stat().st_size == 0
    with pytest.raises(MeshError, match=mesh_error(path, "file is empty")):
        load_mesh(path)


@pytest.mark.parametrize(
    "name, text, problem",
    [
        ("garbage.obj", "hello world\nthis is not a mesh\n", "line 1: unknown OBJ statement 'hello'"),
        ("points_only.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no triangles"),
        ("garbage.stl", "hello world\n", "no triangles"),
        ("garbage.off", "hello world\n", "cannot read mesh"),
        ("garbage.ply", "hello world\n", "cannot read mesh"),
    ],
)
def test_no_triangles(tmp_mesh, name, text, problem):
    path = tmp_mesh(name, text)
    with pytest.raises(MeshError, match=mesh_error(path, problem)):
        load_mesh(path)


@pytest.mark.parametrize(
    "name, text",
    [
        ("nan.obj", "v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"),
        ("inf.obj", "v 0 0 0\nv inf 0 0\nv 0 1 0\nf 1 2 3\n"),
        ("nan.off", "OFF\n3 1 0\n0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n"),
    ],
)
def test_non_finite_coordinates(tmp_mesh, name, text):
    path = tmp_mesh(name, text)
    with pytest.raises(MeshError, match=mesh_error(path, "1 vertices have non-finite coordinates")):
        load_mesh(path)


SQUARE_OBJ = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
SQUARE_OFF_HEAD = "OFF\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n"


@pytest.mark.parametrize(
    "name, text",
    [
        ("high.obj", SQUARE_OBJ + "f 1 2 3\nf 1 3 9\n"),
        ("one_past.obj", SQUARE_OBJ + "f 1 2 3\nf 1 3 5\n"),
        ("negative.obj", SQUARE_OBJ + "f 1 2 3\nf 1 3 -9\n"),
        ("high.off", SQUARE_OFF_HEAD + "3 0 1 2\n3 0 2 7\n"),
        ("one_past.off", SQUARE_OFF_HEAD + "3 0 1 2\n3 0 2 4\n"),
    ],
)
def test_face_index_out_of_range(tmp_mesh, name, text):
    path = tmp_mesh(name, text)
    with pytest.raises(MeshError, match=mesh_error(path, "out of range|outside the range")):
        load_mesh(path)


@pytest.mark.parametrize(
    "name, text, first",
    [
        ("unref_last.obj", SQUARE_OBJ + "v 5 5 0\nf 1 2 3\nf 1 3 4\n", 4),
        ("unref_middle.obj", "v 0 0 0\nv 5 5 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 3 4\nf 1 4 5\n", 1),
        ("unref.off", "OFF\n5 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n5 5 0\n3 0 1 2\n3 0 2 3\n", 4),
    ],
)
def test_unreferenced_vertex(tmp_mesh, name, text, first):
    path = tmp_mesh(name, text)
    with pytest.raises(MeshError, match=mesh_error(path, rf"1 unreferenced vertices \(first: {first}\)")):
        load_mesh(path)


def test_non_planar_is_a_surface(tmp_mesh):
    """A bent file is a curved surface now (3D coordinates kept); planar-only validation refuses it
    with its distance from the best-fit plane."""
    path = tmp_mesh("bent.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0.5\nv 0 1 0\nf 1 2 3\nf 1 3 4\n")
    mesh = load_mesh(path)
    assert mesh.is_surface and mesh.vertices.shape == (4, 3) and mesh.vertices[2, 2] == 0.5
    v, f = read_obj(path)
    with pytest.raises(MeshError, match=mesh_error(path, r"not planar \(a vertex lies 0\.131 from the best-fit plane")):
        mesh_from_arrays(v, f, source=str(path), surface=False)


def test_planar_within_tolerance_and_constant_z(tmp_mesh):
    """z = 2 everywhere, with noise far below the relative tolerance: accepted, z dropped."""
    path = tmp_mesh("flat.obj", "v 0 0 2\nv 1 0 2.000000000001\nv 1 1 2\nv 0 1 1.999999999999\nf 1 2 3\nf 1 3 4\n")
    mesh = load_mesh(path)
    assert mesh.vertices.shape == (4, 2)
    np.testing.assert_array_equal(mesh.vertices, np.array(SQUARE_V)[:, :2])


def test_degenerate_triangle(tmp_mesh):
    path = tmp_mesh("collinear.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n")
    with pytest.raises(MeshError, match=mesh_error(path, r"1 degenerate \(zero-area\) triangles \(first: face 0\)")):
        load_mesh(path)


@pytest.mark.parametrize("case", list(TOPOLOGY_CASES))
def test_topology_errors_from_file(tmp_mesh, case):
    v, f, problem = TOPOLOGY_CASES[case]
    path = tmp_mesh(f"{case}.obj", v, f)
    with pytest.raises(MeshError, match=mesh_error(path, problem)):
        load_mesh(path)


@pytest.mark.parametrize("case", list(TOPOLOGY_CASES))
def test_topology_errors_from_arrays(case):
    v, f, problem = TOPOLOGY_CASES[case]
    with pytest.raises(MeshError, match=mesh_error(f"label {case}", problem)):
        mesh_from_arrays(np.array(v, dtype=float), np.array(f), source=f"label {case}")


def test_folded_fan_around_boundary_vertex():
    v = _fan_points([0, 100, 200, 300, 400])
    f = [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]]
    assert (areas(np.array(v), np.array(f)) > 0).all()  # all CCW, every edge manifold
    with pytest.raises(MeshError, match=mesh_error("bfan", "folded")):
        mesh_from_arrays(np.array(v), np.array(f), source="bfan")


def test_globally_overlapping_strip():
    """Every local check passes; the boundary crossing itself gives the overlap away."""
    n = 20
    ang = 2.5 * np.pi * np.arange(n + 1) / n
    radius = 1 + 0.05 * np.arange(n + 1) / n  # a slight spiral: no two vertices coincide
    inner = radius[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    outer = 2 * inner
    v = np.concatenate([inner, outer])  # inner k, outer n + 1 + k
    f = []
    for k in range(n):
        a, b, c, d = k, k + 1, n + 1 + k, n + 2 + k
        f += [[a, c, d], [a, d, b]]
    f = np.array(f)
    assert (areas(v, f) > 0).all()
    with pytest.raises(MeshError, match=mesh_error("strip", "folded|embedding|overlap")):
        mesh_from_arrays(v, f, source="strip")


@pytest.mark.parametrize(
    "vertices, faces, problem",
    [
        (np.zeros((3, 4)), [[0, 1, 2]], r"vertices must be \[V, 2\] or \[V, 3\].*got \[3, 4\]"),
        (np.zeros((0, 2)), [[0, 1, 2]], r"vertices must be .* with V > 0"),
        (np.zeros(6), [[0, 1, 2]], r"vertices must be"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1]], r"faces must be triangles \[F, 3\].*got \[1, 2\]"),
        ([[0, 0], [1, 0], [0, 1]], np.zeros((0, 3), dtype=int), r"faces must be triangles .* with F > 0"),
        ([[0, 0], [1, 0], [0, 1]], np.array([[0.0, 1.0, 2.0]]), r"face indices must be integers"),
        ([[0, 0], [np.inf, 0], [0, 1]], [[0, 1, 2]], r"1 vertices have non-finite coordinates"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1, -1]], r"face indices out of range \(found -1\.\.1, 3 vertices\)"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1, 3]], r"face indices out of range \(found 0\.\.3, 3 vertices\)"),
        ([[0, 0], [1, 0], [0, 1], [2, 2]], [[0, 1, 2]], r"1 unreferenced vertices \(first: 3\)"),
        ([[0, 0], [0, 0], [0, 0]], [[0, 1, 2]], r"all vertices coincide"),
        ([[0, 0], [1, 0], [2, 0]], [[0, 1, 2]], r"degenerate"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1, 2], [0, 1, 1]], r"degenerate \(zero-area\) triangles \(first: face 1\)"),
    ],
)
def test_array_errors(vertices, faces, problem):
    with pytest.raises(MeshError, match=mesh_error("my label", problem)):
        mesh_from_arrays(vertices, faces, source="my label")


# --------------------------------------------------------------------------------------------
# what a loaded mesh keeps


MIXED_V = [[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1], [0, 2], [1, 2], [2, 2]]
# a 2x2 grid, windings and starting corners mixed on purpose
MIXED_F = [[0, 1, 4], [4, 0, 3], [5, 4, 1], [1, 5, 2], [3, 4, 7], [7, 3, 6], [8, 7, 4], [5, 4, 8]]


def test_reorients_clockwise_triangles(tmp_mesh):
    path = tmp_mesh("mixed.obj", MIXED_V, MIXED_F)
    raw_v, raw_f = naive_obj(path)
    raw_a = areas(raw_v, raw_f)
    assert (raw_a < 0).any() and (raw_a > 0).any()
    mesh = load_mesh(path)
    assert mesh.source == str(path)
    assert mesh.vertices.dtype == np.float64 and mesh.vertices.shape == (9, 2)
    assert mesh.faces.dtype == np.int64 and mesh.faces.shape == (8, 3)
    assert (areas(mesh.vertices, mesh.faces) > 0).all()
    check_face_correspondence(mesh, raw_f, raw_a)
    np.testing.assert_array_equal(mesh.vertices, raw_v[:, :2])
    assert mesh.flipped.sum() == (raw_a < 0).sum()


def test_mesh_from_arrays_reorients_and_does_not_modify_input():
    f = np.array(MIXED_F)
    f0 = f.copy()
    mesh = mesh_from_arrays(np.array(MIXED_V, dtype=float), f)
    np.testing.assert_array_equal(f, f0)
    assert mesh.source == "<arrays>"
    assert (areas(mesh.vertices, mesh.faces) > 0).all()
    check_face_correspondence(mesh, f0, areas(np.array(MIXED_V, float), f0))
    assert (mesh.n_vertices, mesh.n_faces) == (9, 8)
    assert mesh.size == pytest.approx(math.sqrt(8))


def test_all_clockwise_input_flipped_everywhere():
    f = np.array(MIXED_F)
    a = areas(np.array(MIXED_V, float), f)
    cw = np.where((a > 0)[:, None], f[:, ::-1], f)  # every triangle clockwise
    mesh = mesh_from_arrays(MIXED_V, cw)
    assert mesh.flipped.all()
    assert (areas(mesh.vertices, mesh.faces) > 0).all()


def test_path_object_and_string_agree(tmp_mesh):
    path = tmp_mesh("square.obj", SQUARE_V, SQUARE_F)
    a, b = load_mesh(path), load_mesh(str(path))
    assert a.source == b.source == str(path)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.vertices, b.vertices)


# coordinates exactly representable in float32, so binary PLY/STL keep them bit for bit
ROUND_V = np.array(
    [[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1.25, 1, 0], [2, 1, 0], [0, 2, 0], [1, 2.5, 0], [2, 2, 0]],
    dtype=np.float64,
) * 0.5 + np.array([3.0, -1.0, 0.75])


def _triangle_set(mesh):
    """Triangles as coordinate tuples, each rotated to start at its smallest corner (winding kept)."""
    out = set()
    for face in mesh.faces.tolist():
        pts = [tuple(mesh.vertices[i].tolist()) for i in face]
        k = pts.index(min(pts))
        out.add(tuple(pts[k:] + pts[:k]))
    return out


@pytest.fixture
def round_trip_reference(tmp_mesh):
    path = tmp_mesh("ref.obj", ROUND_V, MIXED_F)
    return load_mesh(path)


@pytest.mark.parametrize("suffix", ["off", "ply"])
def test_round_trip_keeps_mesh(tmp_mesh, round_trip_reference, suffix):
    path = tmp_mesh(f"copy.{suffix}", ROUND_V, MIXED_F)  # OFF by hand, PLY by trimesh export
    mesh = load_mesh(path)
    ref = round_trip_reference
    np.testing.assert_array_equal(mesh.vertices, ref.vertices)
    np.testing.assert_array_equal(mesh.faces, ref.faces)
    np.testing.assert_array_equal(mesh.flipped, ref.flipped)


def test_round_trip_off_via_trimesh_export(tmp_path, round_trip_reference):
    import trimesh

    path = tmp_path / "export.off"
    trimesh.Trimesh(vertices=ROUND_V, faces=np.array(MIXED_F), process=False).export(str(path))
    mesh = load_mesh(path)
    np.testing.assert_allclose(mesh.vertices, round_trip_reference.vertices, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(mesh.faces, round_trip_reference.faces)


def test_round_trip_stl(tmp_mesh, round_trip_reference):
    path = tmp_mesh("copy.stl", ROUND_V, MIXED_F)  # trimesh export: a triangle soup
    mesh = load_mesh(path)
    ref = round_trip_reference
    assert (mesh.n_vertices, mesh.n_faces) == (ref.n_vertices, ref.n_faces)  # coincident corners merged
    assert _triangle_set(mesh) == _triangle_set(ref)
    assert (areas(mesh.vertices, mesh.faces) > 0).all()
    assert count_boundary_loops(mesh.faces, mesh.n_vertices) == 1


# --------------------------------------------------------------------------------------------
# the real meshes: shipped models (core), ../shared/meshes (extra layer, where present)


@pytest.mark.parametrize("path", mesh_files())
def test_real_mesh(path):
    """File order and windings of every real mesh against a naive parser of the file; for the
    ../shared meshes also the counts of SOURCES.md, for the shipped ones their outlines' loops."""
    mesh = load_mesh(path)
    raw_v, raw_f = naive_read(path)
    assert mesh.source == str(path)
    np.testing.assert_array_equal(mesh.vertices, raw_v[:, :2])
    check_face_correspondence(mesh, raw_f, areas(raw_v, raw_f))
    assert (areas(mesh.vertices, mesh.faces) > 0).all()
    loops = count_boundary_loops(mesh.faces, mesh.n_vertices)
    assert loops == count_boundary_loops(raw_f, len(raw_v))
    if path in SHIPPED_FILES:
        assert 800 <= mesh.n_vertices <= 6000
        assert loops == SHIPPED_LOOPS[path.stem.split("_")[0]]
        assert not mesh.flipped.any()  # written counter-clockwise
    else:
        nv, nf, n_loops, winding = SHARED_TABLE[path.name]
        assert (mesh.n_vertices, mesh.n_faces, loops) == (nv, nf, n_loops)
        assert mesh.flipped.all() if winding == "CW" else not mesh.flipped.any()


def test_shared_folder_matches_sources_md(shared_meshes):
    """The ../shared layer: the folder holds the meshes of the table above, and the table is a
    right transcription of its SOURCES.md."""
    found = sorted(p.name for p in shared_meshes.iterdir() if p.suffix.lower() in (".obj", ".off"))
    assert found == sorted(SHARED_TABLE)
    text = (shared_meshes / "SOURCES.md").read_text()
    seen = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 8 and cells[0] in SHARED_TABLE:
            seen[cells[0]] = (int(cells[3]), int(cells[4]), int(cells[5].split()[0]), cells[6])
    assert seen == SHARED_TABLE


# --------------------------------------------------------------------------------------------
# the OBJ reader: the one path for every OBJ file


def trimesh_obj(path):
    import trimesh

    tm = trimesh.load(str(path), process=False, force="mesh", maintain_order=True)
    return np.asarray(tm.vertices, dtype=np.float64), np.asarray(tm.faces, dtype=np.int64)


@pytest.mark.parametrize("path", mesh_files((".obj",)))
def test_read_obj_equals_trimesh_on_real_files(path):
    """Every real OBJ file (trimesh reads these correctly): exactly trimesh's arrays."""
    v, f = read_obj(path)
    tv, tf = trimesh_obj(path)
    assert v.dtype == np.float64 and f.dtype == np.int64
    assert np.array_equal(v, tv) and np.array_equal(f, tf)


SQUARE_OBJ_V = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
SQUARE_XYZ = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
SQUARE_FACES = [[0, 1, 2], [0, 2, 3]]
OBJ_FEATURES = {  # each reads as the unit square, two triangles (0 1 2) (0 2 3), in file order
    "comments_and_blank": "# a square\n\n" + SQUARE_OBJ_V + "# faces\nf 1 2 3\n\nf 1 3 4\n",
    "crlf_spaces": (SQUARE_OBJ_V.replace(" ", "  ") + "f 1  2 3 \nf 1 3   4\n").replace("\n", "\r\n"),
    "exponents": "v 0e0 0 0\nv 1.0E+0 0 0\nv 10e-1 1 0\nv -0.0 1.0 +0\nf 1 2 3\nf 1 3 4\n",
    "interleaved": "v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 3\nv 0 1 0\nf 1 3 4\n",
    "tabs": SQUARE_OBJ_V.replace(" ", "\t") + "f\t1\t2\t3\nf 1\t3\t4\n",
    "indented": SQUARE_OBJ_V.replace("v ", "  v ") + "f 1 2 3\n f 1 3 4\n",
    "cr_line_ends": (SQUARE_OBJ_V + "f 1 2 3\nf 1 3 4\n").replace("\n", "\r"),
    "trailing_comments": SQUARE_OBJ_V.replace("\n", " # corner\n") + "f 1 2 3 # lower\nf 1 3 4#upper\n",
    "texture_refs": SQUARE_OBJ_V + "vt 0 0\nvt 1 0\nf 1/1 2/2 3/1\nf 1/2 3/1 4/2\n",
    "normal_refs": SQUARE_OBJ_V + "vn 0 0 1\nf 1//1 2//1 3//1\nf 1//1 3//1 4//1\n",
    "texture_and_normal_refs": SQUARE_OBJ_V + "vt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1\nf 1/1/1 3/1/1 4/1/1\n",
    "relative": SQUARE_OBJ_V + "f -4 -3 -2\nf -4 -2 -1\n",
    "relative_interleaved": "v 0 0 0\nv 1 0 0\nv 1 1 0\nf -3 -2 -1\nv 0 1 0\nf 1 -2 -1\n",
    "relative_with_slashes": SQUARE_OBJ_V + "vt 0 0\nf -4/-1 -3/-1 -2/-1\nf 1/1 -2/-1 4/1\n",
    "plus_sign": SQUARE_OBJ_V + "f +1 2 3\nf 1 3 4\n",
    "colours_and_weights": "v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 1 1 0 1.0\nv 0 1 0\nf 1 2 3\nf 1 3 4\n",
    "header": "mtllib a.mtl\no square\ng part\nusemtl red\n" + SQUARE_OBJ_V + "s off\nf 1 2 3\nf 1 3 4\n",
    "groups_between_faces": SQUARE_OBJ_V + "g a\nf 1 2 3\ng b\nf 1 3 4\n",
    "usemtl_between_faces": "mtllib a.mtl\n" + SQUARE_OBJ_V + "usemtl red\nf 1 2 3\nusemtl blue\nf 1 3 4\n",
    "ignored_anywhere": (
        "vp 0.5\n" + SQUARE_OBJ_V + "vt 0 0\nvn 0 0 1\ns 1\no a\nf 1 2 3\nl 1 2\np 3\nmtllib b.mtl\n"
        "usemtl x\ng b c\ns off\nvt 1 1\nf 1 3 4\nlod 1\nmg 1\n"
    ),
    "continuation": SQUARE_OBJ_V + "f 1 2 \\\n3\nf 1 \\\n 3 \\\n 4\n",
    "continuation_crlf": (SQUARE_OBJ_V + "f 1 2 \\\n3\nf 1 3 4\n").replace("\n", "\r\n"),
    "no_final_newline": SQUARE_OBJ_V + "f 1 2 3\nf 1 3 4",
}


@pytest.mark.parametrize("name", sorted(OBJ_FEATURES))
def test_obj_features(tmp_path, name):
    path = tmp_path / f"{name}.obj"
    path.write_bytes(OBJ_FEATURES[name].encode())
    v, f = read_obj(path)
    np.testing.assert_array_equal(v, SQUARE_XYZ)
    np.testing.assert_array_equal(f, SQUARE_FACES)
    mesh = load_mesh(path)
    np.testing.assert_array_equal(mesh.vertices, np.array(SQUARE_XYZ)[:, :2])
    np.testing.assert_array_equal(mesh.faces, SQUARE_FACES)


def test_usemtl_between_faces_keeps_every_face(tmp_path):
    """A material change between faces (where trimesh splits the mesh, duplicating vertices): one
    mesh, vertices and faces in file order, on a mesh large enough to notice."""
    m = grid(6, 5)
    lines = [f"v {x!r} {y!r} 0" for x, y in m.vertices.tolist()]
    for k, (a, b, c) in enumerate(m.faces.tolist()):
        lines += [f"usemtl m{k % 3}", f"f {a + 1} {b + 1} {c + 1}"]
    path = tmp_path / "materials.obj"
    path.write_text("\n".join(lines) + "\n")
    mesh = load_mesh(path)
    np.testing.assert_array_equal(mesh.vertices, m.vertices)
    np.testing.assert_array_equal(mesh.faces, m.faces)


POLYGON_MESSAGE = "quads/polygons are not supported: dual nodes are the file's faces; triangulate first"


@pytest.mark.parametrize(
    "text, problem",
    [
        (SQUARE_OBJ_V + "f 1 2 3 4\n", r"line 5: a face with 4 vertices; " + re.escape(POLYGON_MESSAGE)),
        (SQUARE_OBJ_V + "v 2 2 0\nf 1 2 3\nf 1 3 5 4 2\n", r"line 7: a face with 5 vertices; " + re.escape(POLYGON_MESSAGE)),
        (SQUARE_OBJ_V + "f 1 2 3\nf 1/1/1 3/1/1 4/1/1 2/1/1\n", r"line 6: a face with 4 vertices"),
        (SQUARE_OBJ_V + "f 1 2 \\\n3 4\n", r"line 5: a face with 4 vertices"),  # continued line
        (SQUARE_OBJ_V + "f 1 2\n", r"line 5: a face needs 3 vertices, got 2"),
        (SQUARE_OBJ_V + "f 1 2 3\nf 1 3 9\n", r"face indices out of range \(line 6 uses index 9, 4 vertices in the file\)"),
        (SQUARE_OBJ_V + "f 1 2 3\nf 1 3 -9\n", r"face indices out of range \(line 6 uses index -9, 4 vertices before it\)"),
        ("v 0 0 0\nv 1 0 0\nf -1 -2 -3\nv 1 1 0\n", r"face indices out of range \(line 3 uses index -3, 2 vertices before it\)"),
        (SQUARE_OBJ_V + "f 1 2 3\nf 1 3 9223372036854775808\n", r"face indices out of range \(line 6 uses index 9223372036854775808"),
        (SQUARE_OBJ_V + "f 1 2 3\nf 1 3 1.5\n", r"line 6: cannot read the vertex index '1\.5'"),
        (SQUARE_OBJ_V + "f 1 2 3\nf 1 3 /4\n", r"line 6: cannot read the vertex index ''"),
        (SQUARE_OBJ_V.replace("v 1 0 0", "v 1_0 0 0") + "f 1 2 3\nf 1 3 4\n", r"line 2: cannot read the number '1_0'"),
        (SQUARE_OBJ_V.replace("v 1 1 0", "v 1,5 1 0") + "f 1 2 3\nf 1 3 4\n", r"line 3: cannot read the number '1,5'"),
        (SQUARE_OBJ_V + "v 2 2\nf 1 2 3\n", r"line 5: a vertex needs x y z, got 2 numbers"),
        (SQUARE_OBJ_V + "f 1 2 3\ncurv 0 1 1 2\n", r"line 6: free-form geometry \('curv'\) is not supported"),
        ("hello world\n", r"line 1: unknown OBJ statement 'hello'"),
        (SQUARE_OBJ_V, r"no triangles found \(4 vertices, 0 faces\)"),
        ("# nothing\n\n", r"no triangles found \(0 vertices, 0 faces\)"),
    ],
)
def test_obj_errors_name_file_and_line(tmp_path, text, problem):
    path = tmp_path / "bad.obj"
    path.write_bytes(text.encode())
    with pytest.raises(MeshError, match=mesh_error(path, problem)) as info:
        load_mesh(path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    "text,line",
    [
        (SQUARE_OBJ_V + "f 1 2 3\nf 0 3 4\n", 6),
        (SQUARE_OBJ_V + "f 1 2 3\n  f 1 3 00\n", 6),  # indented, 00
        ((SQUARE_OBJ_V + "f 1 2 3\nf 0 3 4\n").replace("\n", "\r"), 6),  # CR line ends
        (SQUARE_OBJ_V + "f 1 2 3\nf 1/1 3/1 0/1\n", 6),  # with slashes
    ],
)
def test_obj_index_zero_names_its_line(tmp_path, text, line):
    path = tmp_path / "zero.obj"
    path.write_bytes(text.encode())
    with pytest.raises(MeshError, match=re.escape(f"{path}: face indices out of range (line {line} uses index 0")):
        load_mesh(path)


def test_obj_load_does_not_import_trimesh():
    code = (
        "import sys\n"
        "from fftorch.mesh import load_mesh\n"
        "from fftorch.data import model_path\n"
        "m = load_mesh(model_path('rocker_coarse'))\n"
        "print(sorted(k for k in sys.modules if k.split('.')[0] == 'trimesh'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# --------------------------------------------------------------------------------------------
# the validator's primitives against naive references


def naive_components(n, i, j):
    """Number of connected components by a plain depth-first search."""
    adj = [[] for _ in range(n)]
    for a, b in zip(i.tolist(), j.tolist()):
        adj[a].append(b)
        adj[b].append(a)
    seen, count = [False] * n, 0
    for s in range(n):
        if seen[s]:
            continue
        count += 1
        stack, seen[s] = [s], True
        while stack:
            for w in adj[stack.pop()]:
                if not seen[w]:
                    seen[w] = True
                    stack.append(w)
    return count


def test_count_components_against_depth_first_search():
    rng = np.random.default_rng(7)
    for _ in range(200):
        n, i, j = random_graph(rng, 1, 120, 2)
        assert count_components(n, i, j) == naive_components(n, i, j)
    n = 5000  # a long path in shuffled order, and the same path cut in three places
    perm = rng.permutation(n)
    assert count_components(n, perm[:-1], perm[1:]) == 1
    keep = np.ones(n - 1, dtype=bool)
    keep[[10, 2000, 4000]] = False
    assert count_components(n, perm[:-1][keep], perm[1:][keep]) == 4


@pytest.mark.parametrize("k", [2, 3, 5])
def test_disjoint_copies_are_k_components(k):
    """k translated copies of a grid, side by side: the validator counts k components."""
    g = grid(3, 2)
    v = np.concatenate([g.vertices + [2.0 * c, 0.0] for c in range(k)])
    f = np.concatenate([g.faces + c * g.n_vertices for c in range(k)])
    with pytest.raises(MeshError, match=mesh_error("copies", f"mesh has {k} connected components, expected one")):
        mesh_from_arrays(v, f, source="copies")
    assert count_components(len(v), *np.concatenate([f[:, [0, 1]], f[:, [1, 2]]]).T) == k


def naive_boundary(faces):
    """Boundary half-edges (a -> b with no b -> a), and the loops as sets of vertices, by walking."""
    directed = {(a, b) for f in faces.tolist() for a, b in zip(f, f[1:] + f[:1])}
    edges = [(a, b) for f in faces.tolist() for a, b in zip(f, f[1:] + f[:1]) if (b, a) not in directed]
    succ = dict(edges)
    loops, seen = [], set()
    for a, _ in edges:
        if a in seen:
            continue
        loop, v = set(), a
        while v not in loop:
            loop.add(v)
            v = succ[v]
        seen |= loop
        loops.append(loop)
    return edges, loops


@pytest.mark.parametrize("path", [p for p in SHIPPED_FILES if "coarse" in p.name], ids=lambda p: p.name)
def test_boundary_loops_against_a_walk(path):
    mesh = load_mesh(path)
    edges, label = boundary_loops(mesh.faces, mesh.n_vertices)
    ref_edges, ref_loops = naive_boundary(mesh.faces)
    assert [tuple(e) for e in edges.tolist()] == ref_edges  # face order
    assert label.dtype == np.int64 and sorted(set(label.tolist())) == list(range(len(ref_loops)))
    for lab in range(len(ref_loops)):  # each label is one walked loop; labelled by lowest vertex
        assert set(edges[label == lab, 0].tolist()) in ref_loops
    lowest = [int(edges[label == lab, 0].min()) for lab in range(len(ref_loops))]
    assert lowest == sorted(lowest)


def naive_walks(vertices, faces):
    """Each boundary loop walked from its lowest vertex along the half-edges, in plain Python:
    the outer loop (positive shoelace area) first, then the holes by lowest vertex."""
    edges, _ = naive_boundary(faces)
    succ = dict(edges)
    walks = []
    for start in sorted(succ):
        if any(start in w for w in walks):
            continue
        walk = [start]
        while succ[walk[-1]] != start:
            walk.append(succ[walk[-1]])
        walks.append(walk)

    def area(w):
        return sum(vertices[a][0] * vertices[b][1] - vertices[b][0] * vertices[a][1] for a, b in zip(w, w[1:] + w[:1]))

    outer = [w for w in walks if area(w) > 0]
    assert len(outer) == 1
    return outer + [w for w in walks if w is not outer[0]]


def renumbered(mesh, seed):
    """The mesh with its vertices and faces shuffled (a mesh of the same shape, other numbers)."""
    rng = np.random.default_rng(seed)
    perm, fperm = rng.permutation(mesh.n_vertices), rng.permutation(mesh.n_faces)
    return mesh_from_arrays(mesh.vertices[perm], np.argsort(perm)[mesh.faces][fperm], source=f"{mesh.source}|{seed}")


WALK_MESHES = [pytest.param(p, id=p.name) for p in SHIPPED_FILES if "coarse" in p.name] + [
    p for p in mesh_files((".obj",)) if p.id.startswith("shared/gmds_")]


@pytest.mark.parametrize("seed", [None, 1, 2])
@pytest.mark.parametrize("path", WALK_MESHES)
def test_boundary_loop_walks_against_a_walk(path, seed):
    """With coordinates: the loops walked from their lowest vertices, outer first, labels to
    match; renumbered copies put a hole's vertex lowest too."""
    mesh = load_mesh(path)
    if seed is not None:
        mesh = renumbered(mesh, seed)
    edges, label, walks = boundary_loops(mesh.faces, mesh.n_vertices, mesh.vertices)
    ref = naive_walks(mesh.vertices.tolist(), mesh.faces)
    assert [w.tolist() for w in walks] == ref
    assert all(w.dtype == np.int64 for w in walks)
    plain_edges, plain_label = boundary_loops(mesh.faces, mesh.n_vertices)
    assert np.array_equal(edges, plain_edges)  # the same half-edges, in face order
    loop_of = {v: k for k, w in enumerate(ref) for v in w}
    assert label.tolist() == [loop_of[a] for a in edges[:, 0].tolist()]  # walks[k] is loop k
    # without coordinates the same partition, numbered by lowest vertex
    by_lowest = sorted(range(len(ref)), key=lambda k: min(ref[k]))
    assert plain_label.tolist() == [by_lowest.index(k) for k in label.tolist()]


def test_boundary_loop_walks_of_a_square_and_degenerate_inputs():
    g = grid(2, 2)  # vertex 0 is the corner (0, 0); the outer loop runs counter-clockwise
    edges, label, walks = boundary_loops(g.faces, g.n_vertices, g.vertices)
    assert [w.tolist() for w in walks] == [[0, 1, 2, 5, 8, 7, 6, 3]]
    assert (label == 0).all() and len(edges) == 8
    # a closed surface (tetrahedron): no boundary, no loops
    tet = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    edges, label, walks = boundary_loops(tet, 4, np.zeros((4, 2)))
    assert edges.shape == (0, 2) and label.size == 0 and walks == []
    # two triangles touching at one vertex: no walk exists
    bow = np.array([[0, 1, 2], [0, 3, 4]])
    v = np.array([[0, 0], [1, 0], [1, 1], [-1, 0], [-1, -1]], dtype=float)
    assert len(boundary_loops(bow, 5)[0]) == 6
    with pytest.raises(ValueError, match="several boundary half-edges"):
        boundary_loops(bow, 5, v)


def naive_crossings(xy, src, dst, touching):
    """Pairs of segments sharing no vertex that cross (or touch), by testing every pair."""
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    def on_segment(a, b, c):  # c collinear with a-b: within its box
        return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])

    count = 0
    for s in range(len(src)):
        for t in range(s + 1, len(src)):
            if {src[s], dst[s]} & {src[t], dst[t]}:
                continue
            p, q, r, u = xy[src[s]], xy[dst[s]], xy[src[t]], xy[dst[t]]
            o1, o2, o3, o4 = orient(p, q, r), orient(p, q, u), orient(r, u, p), orient(r, u, q)
            if o1 * o2 < 0 and o3 * o4 < 0:
                count += 1
            elif touching and (
                (o1 == 0 and on_segment(p, q, r)) or (o2 == 0 and on_segment(p, q, u))
                or (o3 == 0 and on_segment(r, u, p)) or (o4 == 0 and on_segment(r, u, q))
            ):
                count += 1
    return count


@pytest.mark.parametrize("touching", [False, True])
def test_boundary_crossings_against_every_pair(touching):
    """Random segments on a small integer grid (many touching and collinear pairs)."""
    rng = np.random.default_rng(11)
    for _ in range(60):
        n = int(rng.integers(4, 40))
        xy = rng.integers(0, 6, size=(2 * n, 2)).astype(np.float64)
        src, dst = np.arange(0, 2 * n, 2), np.arange(1, 2 * n, 2)
        ok = (xy[src] != xy[dst]).any(axis=1)  # no zero-length segment
        src, dst = src[ok], dst[ok]
        assert boundary_crossings(xy, src, dst, touching=touching) == naive_crossings(xy.tolist(), src.tolist(), dst.tolist(), touching)
