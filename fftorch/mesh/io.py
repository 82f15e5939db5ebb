"""Mesh files: reading (OBJ, OFF, PLY, STL) and writing (OBJ).

OBJ files are read by :func:`read_obj`, this package's own reader, for every OBJ file: trimesh
misreads valid OBJ text that users meet (it drops lines that are indented or separated by tabs,
fails on old Mac CR line ends and on comments after data, and splits a mesh at each ``usemtl``
between faces, duplicating its vertices). OFF, PLY and STL go through trimesh with
``process=False``, which keeps the file's vertex and face order. The conventions (file order, counter-clockwise faces) are in
``docs/conventions.md``.
"""

from __future__ import annotations

import os
import re

import numpy as np

from fftorch._io import atomic_text
from fftorch.mesh.validate import Mesh, MeshError, mesh_from_arrays

__all__ = ["SUPPORTED_SUFFIXES", "load_mesh", "read_obj", "write_obj"]

SUPPORTED_SUFFIXES = (".obj", ".off", ".ply", ".stl")

# OBJ statements that carry nothing a planar triangle mesh uses: skipped wherever they are.
_OBJ_IGNORED = frozenset(
    b"vt vn vp s o g l p usemtl mtllib mg lod usemap maplib bevel c_interp d_interp shadow_obj trace_obj".split()
)
# Free-form geometry: refused, since skipping it would silently drop part of the model.
_OBJ_FREEFORM = frozenset(b"cstype deg bmat step curv curv2 surf parm trim hole scrv sp end con ctech stech".split())
_INDEX = re.compile(rb"[-+]?[0-9]+")  # an OBJ vertex reference
_NUMBER = re.compile(rb"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?|[-+]?(?:nan|inf|infinity)", re.IGNORECASE)


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read a planar triangle mesh (OBJ, OFF, PLY or STL), or a shipped model by name, and validate it.

    ``path`` is a file, or the bare name of a shipped model (``"duck_coarse"``, see
    :func:`fftorch.data.shipped_models`); a bare name that is neither gets an error suggesting the
    close shipped names.

    OBJ files are read by :func:`read_obj`; the other formats by trimesh with ``process=False``
    (imported only for them), so the vertex and face order of the file is kept. STL stores no
    shared vertices: its coincident vertices are merged (first occurrence order). Triangles are
    oriented counter-clockwise by :func:`fftorch.mesh.mesh_from_arrays`.

    Raises:
        MeshError: the file is missing, unreadable, empty, or fails a check of
            :func:`fftorch.mesh.mesh_from_arrays`; the message starts with the path.
    """
    from fftorch.data import resolve_mesh_path

    path = resolve_mesh_path(os.fspath(path))
    name = path
    if not os.path.exists(path):
        raise MeshError(f"{name}: no such file")
    if os.path.isdir(path):
        raise MeshError(f"{name}: is a directory, expected a mesh file")
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshError(f"{name}: unsupported format {suffix or '(none)'!r}, expected one of {', '.join(SUPPORTED_SUFFIXES)}")
    if os.path.getsize(path) == 0:
        raise MeshError(f"{name}: file is empty")
    if suffix == ".obj":
        return mesh_from_arrays(*read_obj(path), source=name)

    import trimesh  # imported here: it is slow to import (about 0.5 s) and only needed for these formats

    try:
        tm = trimesh.load(path, process=False, force="mesh")
    except IndexError as exc:
        raise MeshError(f"{name}: face indices out of range ({exc})") from None
    except Exception as exc:  # trimesh raises many types on malformed files
        raise MeshError(f"{name}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    vertices = np.asarray(getattr(tm, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(tm, "faces", np.zeros((0, 3))), dtype=np.int64)
    if vertices.size == 0 or faces.size == 0:
        raise MeshError(f"{name}: no triangles found (empty or unreadable mesh)")
    if suffix == ".stl":
        vertices, faces = _merge_coincident(vertices, faces)
    return mesh_from_arrays(vertices, faces, source=name)


def read_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of an OBJ file, in file order (no validation beyond the format).

    Read: ``v x y z`` (further numbers, a weight or a colour, are ignored) and triangles
    ``f a b c`` whose references may be ``v``, ``v/vt``, ``v//vn`` or ``v/vt/vn``, positive
    (1-based) or negative (relative to the vertices defined so far). Skipped anywhere: comments
    (``#`` to the end of the line), blank lines, ``vt vn vp s o g l p usemtl mtllib`` and the
    other display statements. Lines may be indented, separated by tabs, end in LF, CRLF or CR,
    and continue on the next line after a trailing ``\\``.

    Returns:
        ``(vertices float64 [V, 3], faces int64 [F, 3])``, faces 0-based as in the file.

    Raises:
        MeshError: naming the file and the line: a face with more than 3 vertices (the dual
            graph's nodes are the file's faces, so polygons are not split here), a face index 0
            or out of range, an unreadable number, free-form geometry or an unknown statement;
            also a file without vertices or triangles.
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise MeshError(f"{path}: cannot read ({exc.strerror})") from None
    vertex_rows, vertex_lines, face_rows, face_lines, face_nv = [], [], [], [], []
    for number, line in _logical_lines(data):  # one mesh file, read once: not a hot path
        tokens = line.split(b"#", 1)[0].split()
        if not tokens:
            continue
        key = tokens[0]
        if key == b"v":
            if len(tokens) < 4:
                raise MeshError(f"{path}: line {number}: a vertex needs x y z, got {len(tokens) - 1} numbers")
            vertex_rows.append(tokens[1:4])
            vertex_lines.append(number)
        elif key == b"f":
            if len(tokens) != 4:
                if len(tokens) > 4:
                    raise MeshError(
                        f"{path}: line {number}: a face with {len(tokens) - 1} vertices; quads/polygons are not "
                        "supported: dual nodes are the file's faces; triangulate first"
                    )
                raise MeshError(f"{path}: line {number}: a face needs 3 vertices, got {len(tokens) - 1}")
            face_rows.append([t.split(b"/", 1)[0] for t in tokens[1:]])
            face_lines.append(number)
            face_nv.append(len(vertex_rows))
        elif key in _OBJ_IGNORED:
            continue
        elif key in _OBJ_FREEFORM:
            raise MeshError(f"{path}: line {number}: free-form geometry ({key.decode(errors='replace')!r}) is not supported")
        else:
            shown = key.decode(errors="replace")[:20]
            raise MeshError(f"{path}: line {number}: unknown OBJ statement {shown!r} (expected v, f, or a statement that is skipped)")
    if not vertex_rows or not face_rows:
        raise MeshError(f"{path}: no triangles found ({len(vertex_rows)} vertices, {len(face_rows)} faces)")
    return _parse_vertices(path, vertex_rows, vertex_lines), _parse_faces(path, face_rows, face_lines, face_nv, len(vertex_rows))


def _logical_lines(data: bytes):
    """``(line number, text)`` of each logical line: physical lines (LF, CRLF or CR ends) joined
    where one ends in a backslash; the number is the logical line's first physical line."""
    lines = data.splitlines()
    if b"\\" not in data:
        yield from enumerate(lines, 1)
        return
    pending, first = b"", 0
    for number, line in enumerate(lines, 1):
        stripped = line.rstrip()
        if not pending:
            first = number
        if stripped.endswith(b"\\"):
            pending += stripped[:-1] + b" "
            continue
        yield first, pending + line
        pending = b""
    if pending:
        yield first, pending


def _parse_vertices(path: str, rows: list, lines: list) -> np.ndarray:
    flat = [t for row in rows for t in row]
    if not all(map(_NUMBER.fullmatch, flat)):  # Python's float() would also take 1_0 and more
        k = next(k for k, t in enumerate(flat) if not _NUMBER.fullmatch(t))
        raise MeshError(f"{path}: line {lines[k // 3]}: cannot read the number {flat[k].decode(errors='replace')[:30]!r}")
    return np.array(rows, dtype=np.float64)  # [V, 3]


def _parse_faces(path: str, rows: list, lines: list, defined: list, n_vertices: int) -> np.ndarray:
    flat = [t for row in rows for t in row]
    if not all(map(_INDEX.fullmatch, flat)):
        k = next(k for k, t in enumerate(flat) if not _INDEX.fullmatch(t))
        raise MeshError(f"{path}: line {lines[k // 3]}: cannot read the vertex index {flat[k].decode(errors='replace')[:30]!r}")
    huge = [k for k, t in enumerate(flat) if len(t.lstrip(b"+-")) > 18]  # beyond int64, and any mesh
    if huge:
        k = huge[0]
        raise MeshError(f"{path}: face indices out of range (line {lines[k // 3]} uses index {flat[k].decode()[:30]}, {n_vertices} vertices in the file)")
    index = np.array(rows, dtype=np.int64)  # [F, 3], 1-based, or negative: relative
    zero = (index == 0).any(axis=1)
    if zero.any():
        raise MeshError(f"{path}: face indices out of range (line {lines[int(np.argmax(zero))]} uses index 0; OBJ indices start at 1)")
    before = np.array(defined, dtype=np.int64)[:, None]  # [F, 1] vertices defined before each face
    faces = np.where(index > 0, index - 1, before + index)  # [F, 3] 0-based
    bad = ((faces < 0) | (faces >= n_vertices)).any(axis=1)
    if bad.any():
        f = int(np.argmax(bad))
        k = int(np.argmax((faces[f] < 0) | (faces[f] >= n_vertices)))
        where = f"{int(before[f, 0])} vertices before it" if index[f, k] < 0 else f"{n_vertices} vertices in the file"
        raise MeshError(f"{path}: face indices out of range (line {lines[f]} uses index {int(index[f, k])}, {where})")
    return faces


def _merge_coincident(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge exactly coincident vertices (first occurrence order), for STL triangle soups."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # unique rows in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return vertices[first[order]], rank[inverse.reshape(-1)][faces]


def write_obj(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, *, digits: int = 17) -> None:
    """Write a planar mesh as a minimal OBJ file, atomically.

    Lines are ``v x y 0`` (``%.{digits}g``; 17 digits round-trip float64 exactly) and ``f a b c``
    (1-based). The text goes to a temporary file in the same directory, then ``os.replace``.

    Args:
        path: output file.
        vertices: float64 ``[V, 2]`` (or ``[V, 3]``; z is written as 0).
        faces: integer ``[F, 3]``, 0-based.
    """
    path = os.fspath(path)
    v = np.asarray(vertices, dtype=np.float64)[:, :2] + 0.0  # + 0.0 turns -0.0 into 0.0
    f = np.asarray(faces, dtype=np.int64) + 1
    fmt = f"%.{int(digits)}g"
    text = (f"v {fmt} {fmt} 0\n" * len(v)) % tuple(v.ravel().tolist())
    text += ("f %d %d %d\n" * len(f)) % tuple(f.ravel().tolist())
    atomic_text(path, text)
