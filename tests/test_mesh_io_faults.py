"""Mesh file input under bad and unusual files (issue 12, items 9, 10, 12): OFF, PLY and STL.

Truncated or miscounted OFF files, non-numeric tokens, quads and polygons (refused: the dual
graph's nodes are the file's faces) and non-UTF-8 comments (read without any encoding guess).
Every refusal is one ``MeshError`` line starting with the file's path; every valid file reads as
the same arrays as before (the OBJ copy, and trimesh's own reading of the file).
"""

from __future__ import annotations

import re
import struct
import sys

import numpy as np
import pytest

from _meshes import SHIPPED_FILES, annulus, disk, fan, grid, shared_files
from fftorch.mesh import MeshError, load_mesh, read_obj
from fftorch.mesh.io import read_off

SQUARE_V = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]]
SQUARE_F = [[0, 1, 2], [0, 2, 3]]
SQUARE_VERTS = "0 0 0\n1 0 0\n1 1 0\n0 1 0\n"
POLYGON = "quads/polygons are not supported: dual nodes are the file's faces; triangulate first"


def refused(path, problem):
    """``match`` pattern: the message starts with the path and names ``problem`` (a regex)."""
    return "^" + re.escape(str(path)) + ": .*(" + problem + ")"


def load_refused(path, problem) -> str:
    with pytest.raises(MeshError, match=refused(path, problem)) as info:
        load_mesh(path)
    message = str(info.value)
    assert "\n" not in message and "Traceback" not in message
    return message


@pytest.fixture
def no_charset_detection(monkeypatch):
    """Make ``charset_normalizer`` unimportable, as on a machine without it (trimesh's fallback)."""
    monkeypatch.setitem(sys.modules, "charset_normalizer", None)


def assert_square(mesh):
    np.testing.assert_array_equal(mesh.vertices, np.array(SQUARE_V)[:, :2])
    np.testing.assert_array_equal(mesh.faces, SQUARE_F)
    assert not mesh.flipped.any()


# --------------------------------------------------------------------------------------------
# item 9: OFF counts, truncation, tokens


def off_text(vertices, faces, n_vertices=None, n_faces=None) -> str:
    v = np.asarray(vertices, dtype=np.float64)
    lines = ["OFF", f"{len(v) if n_vertices is None else n_vertices} {len(faces) if n_faces is None else n_faces} 0"]
    lines += [f"{x!r} {y!r} {z!r}" for x, y, z in v.tolist()]
    lines += [f"3 {a} {b} {c}" for a, b, c in np.asarray(faces).tolist()]
    return "\n".join(lines) + "\n"


def test_truncated_off_60_faces_50_present(tmp_mesh):
    mesh = grid(5, 6)
    assert mesh.n_faces == 60
    v3 = np.concatenate([mesh.vertices, np.zeros((mesh.n_vertices, 1))], axis=1)
    path = tmp_mesh("cut.off", off_text(v3, mesh.faces[:50], n_faces=60))
    message = load_refused(path, "truncated")
    assert "60 faces" in message and "50 faces are present" in message
    assert f"{mesh.n_vertices} vertices" in message and "line 2" in message
    whole = tmp_mesh("whole.off", off_text(v3, mesh.faces))
    assert load_mesh(whole).n_faces == 60  # the same file, complete, reads


def test_truncated_off_in_the_vertices(tmp_mesh):
    path = tmp_mesh("cut.off", "OFF\n6 2 0\n" + SQUARE_VERTS)
    message = load_refused(path, "truncated")
    assert "6 vertices and 2 faces" in message and "4 vertices and 0 faces are present" in message


@pytest.mark.parametrize(
    "counts, extra",
    [("3 2 0", 1), ("4 1 0", 1), ("2 1 0", 3)],  # fewer vertices, fewer faces, both
)
def test_off_header_announcing_fewer_than_present(tmp_mesh, counts, extra):
    path = tmp_mesh("more.off", f"OFF\n{counts}\n" + SQUARE_VERTS + "3 0 1 2\n3 0 2 3\n")
    message = load_refused(path, "wrong counts")
    nv, nf, _ = counts.split()
    assert f"announces {nv} vertices and {nf} faces" in message and f"{extra} more data lines" in message


@pytest.mark.parametrize(
    "text, problem",
    [
        ("OFF\n4 2 0\n0 0 0\n1 abc 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n", "line 4: cannot read the number 'abc'"),
        ("OFF\n4 2 0\n" + SQUARE_VERTS + "3 0 1 2\n3 0 x 3\n", "line 8: cannot read the number 'x'"),
        ("OFF\n4 2 0\n" + SQUARE_VERTS + "3 0 1 2\n3 0 2.5 3\n", "line 8: cannot read the vertex index '2.5'"),
        ("OFF\n4 2 0\n" + SQUARE_VERTS + "3 0 1 2\n3.0 0 2 3\n", "line 8: a face line starts with its vertex count"),
        ("OFF\nfour 2 0\n" + SQUARE_VERTS + "3 0 1 2\n3 0 2 3\n", "line 2: cannot read the counts 'four 2 0'"),
        ("OFF\n4\n" + SQUARE_VERTS + "3 0 1 2\n3 0 2 3\n", "line 2: cannot read the counts '4'"),
        ("OFF\n4 2 0\n0 0\n1 0 0\n1 1 0\n0 1 0\n0 0 0\n3 0 1 2\n", "line 3: a vertex needs x y z, got 2"),
        ("OFF\n4 2 0\n" + SQUARE_VERTS + "3 0 1 2\n3 0 2\n", "line 8: a face of 3 vertices lists 2 indices"),
        ("OFF\n4 2 0\n" + SQUARE_VERTS + "3 0 1 2\n3 0 2 -1\n", "out of range .line 8 uses index -1"),
        ("OFF BINARY\n", "binary OFF is not supported"),
        ("hello world\n", "cannot read mesh: not an OFF file"),
        ("OFF\n0 0 0\n", "no triangles found"),
    ],
)
def test_off_format_errors_name_file_and_line(tmp_mesh, text, problem):
    path = tmp_mesh("bad.off", text)
    load_refused(path, problem)


# --------------------------------------------------------------------------------------------
# item 10: quads and polygons refused, with the OBJ reader's message


def obj_polygon_message(tmp_path, size: int) -> str:
    """The OBJ reader's refusal of a face with ``size`` vertices, without its path and line."""
    path = tmp_path / "poly.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 2 0\n" + "f " + " ".join(map(str, range(1, size + 1))) + "\n")
    with pytest.raises(MeshError) as info:
        read_obj(path)
    return str(info.value).split(": ", 2)[2]


def pentagon_verts() -> str:
    return SQUARE_VERTS + "0 2 0\n"


@pytest.mark.parametrize(
    "faces, line, size",
    [("4 0 1 2 3\n", 8, 4), ("3 0 1 2\n4 0 1 2 3\n", 9, 4), ("5 0 1 2 3 4\n", 8, 5)],
)
def test_off_polygons_refused_like_obj(tmp_mesh, tmp_path, faces, line, size):
    n_faces = faces.count("\n")
    path = tmp_mesh("poly.off", f"OFF\n5 {n_faces} 0\n" + pentagon_verts() + faces)
    message = load_refused(path, f"line {line}: a face with {size} vertices")
    assert message == f"{path}: line {line}: " + obj_polygon_message(tmp_path, size)
    assert POLYGON in message


def test_off_face_with_two_vertices(tmp_mesh):
    path = tmp_mesh("edge.off", "OFF\n4 2 0\n" + SQUARE_VERTS + "3 0 1 2\n2 0 2\n")
    load_refused(path, "line 8: a face needs 3 vertices, got 2")


PLY_HEAD = (
    "ply\nformat ascii 1.0\n{comment}element vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n"
    "element face {nf}\nproperty list uchar int vertex_indices\nend_header\n"
)


def ascii_ply(vertices: str, faces: str, comment: str = "", nv=None, nf=None) -> str:
    nv = vertices.count("\n") if nv is None else nv
    nf = faces.count("\n") if nf is None else nf
    return PLY_HEAD.format(comment=comment, nv=nv, nf=nf) + vertices + faces


def binary_ply(vertices, faces, comment: bytes = b"", endian: str = "<") -> bytes:
    """Binary PLY, float32 x y z, faces as uchar-counted int lists of any lengths."""
    fmt = "binary_little_endian" if endian == "<" else "binary_big_endian"
    head = (
        f"ply\nformat {fmt} 1.0\n".encode()
        + comment
        + f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n".encode()
    )
    body = b"".join(struct.pack(endian + "3f", *v) for v in vertices)
    body += b"".join(struct.pack(f"{endian}B{len(f)}i", len(f), *f) for f in faces)
    return head + body


@pytest.mark.parametrize(
    "faces, line, size",
    [("4 0 1 2 3\n", 15, 4), ("3 0 1 2\n4 0 1 2 3\n", 16, 4), ("5 0 1 2 3 4\n", 15, 5)],
)
def test_ascii_ply_polygons_refused_like_obj(tmp_mesh, tmp_path, faces, line, size):
    path = tmp_mesh("poly.ply", ascii_ply(pentagon_verts(), faces))
    message = load_refused(path, f"line {line}: a face with {size} vertices")
    assert message == f"{path}: line {line}: " + obj_polygon_message(tmp_path, size)


@pytest.mark.parametrize("endian", ["<", ">"])
@pytest.mark.parametrize(
    "faces, index, size",
    [([[0, 1, 2, 3]], 0, 4), ([[0, 1, 2], [0, 2, 3, 4]], 1, 4), ([[0, 1, 2], [0, 2, 3], [0, 1, 2, 3, 4]], 2, 5)],
)
def test_binary_ply_polygons_refused(tmp_mesh, tmp_path, endian, faces, index, size):
    vertices = SQUARE_V + [[0.0, 2.0, 0.0]]
    path = tmp_mesh("poly.ply", binary_ply(vertices, faces, endian=endian))
    message = load_refused(path, f"face {index}: a face with {size} vertices")
    assert message == f"{path}: face {index}: " + obj_polygon_message(tmp_path, size)


def test_ply_face_with_two_vertices(tmp_mesh):
    path = tmp_mesh("edge.ply", ascii_ply(SQUARE_VERTS, "3 0 1 2\n2 0 2\n"))
    load_refused(path, "line 15: a face needs 3 vertices, got 2")
    path = tmp_mesh("edge_bin.ply", binary_ply(SQUARE_V, [[0, 1, 2], [0, 2]]))
    load_refused(path, "face 1: a face needs 3 vertices, got 2")


@pytest.mark.parametrize(
    "text, problem",
    [
        (ascii_ply(SQUARE_VERTS, "3 0 1 2\n", nf=2), "truncated: the header announces 2 face elements, 1 present"),
        (ascii_ply(SQUARE_VERTS, "3 0 1 2\n3 0 2 3\n3 0 1 3\n", nf=2), "line 16: more data than the header announces"),
        (ascii_ply("0 0 0\n1 x 0\n1 1 0\n0 1 0\n", "3 0 1 2\n3 0 2 3\n"), "line 11: cannot read the number 'x'"),
        (ascii_ply(SQUARE_VERTS, "3 0 1 2\n3 0 2 3 7\n"), "line 15: 5 numbers, the header's properties give 4"),
    ],
)
def test_ascii_ply_counts_and_tokens(tmp_mesh, text, problem):
    path = tmp_mesh("bad.ply", text)
    load_refused(path, problem)


def test_binary_ply_truncated(tmp_mesh):
    data = binary_ply(SQUARE_V, SQUARE_F)
    path = tmp_mesh("cut.ply", data[:-6])
    load_refused(path, "truncated")


def test_binary_ply_triangles_read(tmp_mesh):
    for endian in "<>":
        assert_square(load_mesh(tmp_mesh(f"square{endian == '<'}.ply", binary_ply(SQUARE_V, SQUARE_F, endian=endian))))


def ascii_stl(facets) -> str:
    out = ["solid s"]
    for facet in facets:
        out += ["facet normal 0 0 1", "outer loop"] + [f"vertex {x} {y} {z}" for x, y, z in facet] + ["endloop", "endfacet"]
    return "\n".join(out + ["endsolid s"]) + "\n"


def test_ascii_stl_quads_refused(tmp_mesh):
    """Three quads hold 12 vertices: trimesh would regroup them as 4 wrong triangles."""
    quad = SQUARE_V
    path = tmp_mesh("quads.stl", ascii_stl([quad, quad, quad]))
    message = load_refused(path, "line 3: facet 0: a face with 4 vertices")
    assert POLYGON in message


def test_ascii_stl_triangles_read(tmp_mesh):
    mesh = load_mesh(tmp_mesh("square.stl", ascii_stl([[SQUARE_V[i] for i in f] for f in SQUARE_F])))
    assert_square(mesh)


# --------------------------------------------------------------------------------------------
# item 12: non-UTF-8 comments read without guessing an encoding


LATIN1 = "caf\xe9 \xe0 la cr\xe8me, \xa9 M\xfcller".encode("latin-1")


def test_latin1_comment_in_off(tmp_mesh, no_charset_detection):
    data = b"# " + LATIN1 + b"\nOFF # " + LATIN1 + b"\n4 2 0\n" + SQUARE_VERTS.encode() + b"3 0 1 2 # " + LATIN1 + b"\n3 0 2 3\n"
    with pytest.raises(UnicodeDecodeError):
        data.decode("utf-8")
    assert_square(load_mesh(tmp_mesh("latin1.off", data)))


def test_latin1_comment_in_ascii_ply(tmp_mesh, no_charset_detection):
    text = ascii_ply(SQUARE_VERTS, "3 0 1 2\n3 0 2 3\n", comment="comment @@\nobj_info @@\n")
    data = text.encode().replace(b"@@", LATIN1)
    assert_square(load_mesh(tmp_mesh("latin1.ply", data)))


def test_latin1_comment_in_binary_ply(tmp_mesh, no_charset_detection):
    data = binary_ply(SQUARE_V, SQUARE_F, comment=b"comment " + LATIN1 + b"\n")
    assert_square(load_mesh(tmp_mesh("latin1_bin.ply", data)))


def test_latin1_solid_name_in_ascii_stl(tmp_mesh, no_charset_detection):
    text = ascii_stl([[SQUARE_V[i] for i in f] for f in SQUARE_F]).encode()
    assert_square(load_mesh(tmp_mesh("latin1.stl", text.replace(b"solid s", b"solid " + LATIN1))))


# --------------------------------------------------------------------------------------------
# valid files read as before


@pytest.mark.parametrize(
    "text",
    [
        "OFF 4 2 0\n" + SQUARE_VERTS + "3 0 1 2\n3 0 2 3\n",  # counts on the keyword's line
        "# head\n\nOFF\n# counts\n4 2\n" + SQUARE_VERTS + "\n3 0 1 2 # first\n3 0 2 3\n",
        ("OFF\n4 2 0\n" + SQUARE_VERTS + "3 0 1 2\n3 0 2 3").replace("\n", "\r\n"),  # CRLF, no final newline
        "OFF\n4 2 0\n" + SQUARE_VERTS.replace(" ", "\t") + "3\t0 1 2  \n3 0 2 3\n",
        "COFF\n4 2 0\n" + SQUARE_VERTS.replace("\n", " 255 0 0 255\n") + "3 0 1 2 1 0 0\n3 0 2 3 0.5 0.5 0.5\n",
        "NOFF\n4 2 0\n" + SQUARE_VERTS.replace("\n", " 0 0 1\n") + "3 0 1 2\n3 0 2 3\n",
    ],
)
def test_off_variants_read(tmp_mesh, text):
    path = tmp_mesh("variant.off", text)
    assert_square(load_mesh(path))


def trimesh_arrays(path):
    import trimesh

    tm = trimesh.load(str(path), process=False, force="mesh")
    return np.asarray(tm.vertices, dtype=np.float64), np.asarray(tm.faces, dtype=np.int64)


def _models():
    yield from ((p.stem, load_mesh(p)) for p in SHIPPED_FILES)
    yield from (("grid", grid()), ("fan", fan()), ("disk", disk()), ("annulus", annulus()))


@pytest.mark.parametrize("suffix", ["off", "ply"])
def test_valid_files_read_as_before(tmp_mesh, suffix):
    """The shipped models and the test meshes written as OFF and PLY (tests/conftest.py's
    writers; PLY by trimesh's export): exactly the arrays of the mesh written, and of trimesh's own
    reading of the file (the reader before this one)."""
    for stem, mesh in _models():
        path = tmp_mesh(f"{stem}.{suffix}", mesh.vertices, mesh.faces)
        again = load_mesh(path)
        assert again.source == str(path)
        expected = mesh.vertices.astype(np.float32).astype(np.float64) if suffix == "ply" else mesh.vertices
        np.testing.assert_array_equal(again.vertices, expected)  # trimesh's PLY export writes float32
        np.testing.assert_array_equal(again.faces, mesh.faces)
        assert not again.flipped.any()
        tv, tf = trimesh_arrays(path)
        np.testing.assert_array_equal(again.vertices, tv[:, :2])
        np.testing.assert_array_equal(again.faces, tf)
        if suffix == "off":
            v, f = read_off(path)
            assert v.dtype == np.float64 and f.dtype == np.int64
            assert np.array_equal(v, tv) and np.array_equal(f, tf)


@pytest.mark.parametrize("path", shared_files((".off",)), ids=lambda p: p.name)
def test_read_off_equals_trimesh_on_real_files(path):
    v, f = read_off(path)
    tv, tf = trimesh_arrays(path)
    assert np.array_equal(v, tv) and np.array_equal(f, tf)
