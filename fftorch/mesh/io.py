"""Mesh files: reading (OBJ, OFF, PLY, STL) and writing (OBJ).

OBJ files are read by :func:`read_obj`, this package's own reader, for every OBJ file: trimesh
misreads valid OBJ text that users meet (it drops lines that are indented or separated by tabs,
fails on old Mac CR line ends and on comments after data, and splits a mesh at each ``usemtl``
between faces, duplicating its vertices). OFF files are read by :func:`read_off`, also this
package's own (trimesh accepts truncated files, triangulates polygons and guesses the encoding of
non-UTF-8 comments with a package that may be absent). PLY and STL go through trimesh with
``process=False``, which keeps the file's vertex and face order, after a check of the raw bytes:
faces that are not triangles are refused (the dual graph's nodes are the file's faces), as are
truncated or miscounted ASCII PLY data; non-ASCII bytes of PLY header comments and ASCII STL
text are replaced by ``?`` so trimesh guesses no encoding. The conventions (file order,
counter-clockwise faces) are in ``docs/conventions.md``.
"""

from __future__ import annotations

import os
import re

import numpy as np

from fftorch._io import atomic_text
from fftorch.mesh.validate import Mesh, MeshError, mesh_from_arrays

__all__ = ["SUPPORTED_SUFFIXES", "load_mesh", "read_obj", "read_off", "write_obj"]

SUPPORTED_SUFFIXES = (".obj", ".off", ".ply", ".stl")

# OBJ statements that carry nothing a triangle mesh uses here: skipped wherever they are.
_OBJ_IGNORED = frozenset(
    b"vt vn vp s o g l p usemtl mtllib mg lod usemap maplib bevel c_interp d_interp shadow_obj trace_obj".split()
)
# Free-form geometry: refused, since skipping it would silently drop part of the model.
_OBJ_FREEFORM = frozenset(b"cstype deg bmat step curv curv2 surf parm trim hole scrv sp end con ctech stech".split())
_INDEX = re.compile(rb"[-+]?[0-9]+")  # an OBJ vertex reference
_NUMBER = re.compile(rb"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?|[-+]?(?:nan|inf|infinity)", re.IGNORECASE)


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read a triangle mesh (OBJ, OFF, PLY or STL), or a shipped model by name, and validate it:
    a planar mesh, or a curved surface where the coordinates are not planar (``docs/surfaces.md``).

    ``path`` is a file, or the bare name of a shipped model (``"duck_coarse"``, see
    :func:`fftorch.data.shipped_models`); a bare name that is neither gets an error suggesting the
    close shipped names.

    OBJ and OFF files are read by :func:`read_obj` and :func:`read_off`; PLY and STL by trimesh
    with ``process=False`` (imported only for them), after a check that every face is a triangle,
    so the vertex and face order of the file is kept. STL stores no
    shared vertices: its coincident vertices are merged (first occurrence order). Triangles are
    oriented counter-clockwise by :func:`fftorch.mesh.mesh_from_arrays`.

    Raises:
        MeshError: the file is missing, unreadable, empty, truncated or miscounted, has a face
            that is not a triangle, or fails a check of :func:`fftorch.mesh.mesh_from_arrays`;
            one line, starting with the path.
    """
    from fftorch.data import resolve_mesh_path

    try:
        path = resolve_mesh_path(os.fspath(path))
    except ValueError as exc:  # a bare name that is neither a file nor a shipped model
        raise MeshError(str(exc)) from None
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

    if suffix == ".off":
        return mesh_from_arrays(*read_off(path), source=name)
    data = _read_bytes(name)
    if suffix == ".ply":
        data, n_faces = _check_ply(name, data)
    else:
        data, n_faces = _check_stl(name, data)

    import io

    import trimesh  # imported here: it is slow to import (about 0.5 s) and only needed for these formats

    try:
        # the checked bytes, not the path: the PLY header's non-ASCII comment bytes are replaced
        tm = trimesh.load(io.BytesIO(data), file_type=suffix[1:], process=False, force="mesh")
    except IndexError as exc:
        raise MeshError(f"{name}: face indices out of range ({exc})") from None
    except Exception as exc:  # trimesh raises many types on malformed files
        raise MeshError(f"{name}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    vertices = np.asarray(getattr(tm, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(tm, "faces", np.zeros((0, 3))), dtype=np.int64)
    if vertices.size == 0 or faces.size == 0:
        raise MeshError(f"{name}: no triangles found (empty or unreadable mesh)")
    if n_faces is not None and len(faces) != n_faces:  # trimesh split or dropped faces
        raise MeshError(f"{name}: the file has {n_faces} faces, read as {len(faces)} triangles; only triangle meshes are supported")
    if suffix == ".stl":
        vertices, faces = _merge_coincident(vertices, faces)
    return mesh_from_arrays(vertices, faces, source=name)


def _read_bytes(path: str) -> bytes:
    """The whole file, or a one-line MeshError naming it."""
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except OSError as exc:
        raise MeshError(f"{path}: cannot read ({exc.strerror})") from None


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
    data = _read_bytes(path)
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


_POLYGON = "quads/polygons are not supported: dual nodes are the file's faces; triangulate first"
_NON_ASCII = bytes(range(128)) + b"?" * 128  # bytes.translate table: every non-ASCII byte to '?'
_OFF_KEY = re.compile(rb"(?:ST)?C?N?OFF")  # OFF and the variants whose vertex lines start with x y z
_COUNT = re.compile(rb"[0-9]+")


def read_off(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of an ASCII OFF file, in file order (no validation beyond the format).

    Read from bytes (comments, ``#`` to the end of the line, are dropped undecoded, so any
    encoding works there): the keyword ``OFF`` (or ``COFF``, ``NOFF``, ``CNOFF``, ``STOFF``...),
    the counts ``V F [E]`` (on the keyword's line or the next), ``V`` vertex lines ``x y z ...``
    and ``F`` face lines ``3 a b c ...`` (0-based; numbers after the indices, a colour, are
    ignored). Blank lines are skipped.

    Returns:
        ``(vertices float64 [V, 3], faces int64 [F, 3])``.

    Raises:
        MeshError: naming the file (and the line): not an OFF file, unreadable counts, fewer or
            more vertex and face lines than the counts announce, a non-numeric token, a face that
            is not a triangle (the dual graph's nodes are the file's faces), an index out of range.
    """
    path = os.fspath(path)
    data = _read_bytes(path)
    rows = [(n, t) for n, line in enumerate(data.splitlines(), 1) if (t := line.split(b"#", 1)[0].split())]
    if not rows:
        raise MeshError(f"{path}: no triangles found (empty or unreadable mesh)")
    number, tokens = rows[0]
    key = tokens[0]
    if not _OFF_KEY.fullmatch(key):
        shown = key.decode(errors="replace")[:20]
        raise MeshError(f"{path}: cannot read mesh: not an OFF file (line {number} starts with {shown!r}, expected OFF)")
    if tokens[1:2] == [b"BINARY"]:
        raise MeshError(f"{path}: line {number}: binary OFF is not supported (ASCII OFF only)")
    if len(tokens) > 1:
        body = rows[1:]
    else:
        if len(rows) < 2:
            raise MeshError(f"{path}: cannot read mesh: no vertex and face counts after line {number}")
        number, tokens = rows[1][0], [b""] + rows[1][1]
        body = rows[2:]
    counts = tokens[1:]
    if len(counts) not in (2, 3) or not all(map(_COUNT.fullmatch, counts)) or max(len(c) for c in counts) > 18:
        shown = b" ".join(counts).decode(errors="replace")[:40]
        raise MeshError(f"{path}: line {number}: cannot read the counts {shown!r} (expected: vertices faces [edges])")
    n_vertices, n_faces = int(counts[0]), int(counts[1])
    head = f"the header (line {number}) announces {n_vertices} vertices and {n_faces} faces"
    if len(body) < n_vertices + n_faces:
        nv, nf = min(len(body), n_vertices), max(len(body) - n_vertices, 0)
        raise MeshError(f"{path}: truncated: {head}, but {nv} vertices and {nf} faces are present")
    if len(body) > n_vertices + n_faces:
        extra = len(body) - n_vertices - n_faces
        raise MeshError(
            f"{path}: {head}, but {extra} more data lines follow (from line {body[n_vertices + n_faces][0]}): wrong counts"
        )
    if n_vertices == 0 or n_faces == 0:
        raise MeshError(f"{path}: no triangles found ({n_vertices} vertices, {n_faces} faces)")
    for number, tokens in body:  # one mesh file, read once: not a hot path
        if not all(map(_NUMBER.fullmatch, tokens)):
            bad = next(t for t in tokens if not _NUMBER.fullmatch(t))
            raise MeshError(f"{path}: line {number}: cannot read the number {bad.decode(errors='replace')[:30]!r}")
    for number, tokens in body[:n_vertices]:
        if len(tokens) < 3:
            raise MeshError(f"{path}: line {number}: a vertex needs x y z, got {len(tokens)} numbers")
    face_rows = []
    for number, tokens in body[n_vertices:]:
        if not _INDEX.fullmatch(tokens[0]) or tokens[0].startswith(b"-"):
            raise MeshError(f"{path}: line {number}: a face line starts with its vertex count, got {tokens[0].decode()[:30]!r}")
        size = int(tokens[0])
        if size > 3:
            raise MeshError(f"{path}: line {number}: a face with {size} vertices; {_POLYGON}")
        if size < 3:
            raise MeshError(f"{path}: line {number}: a face needs 3 vertices, got {size}")
        if len(tokens) < 4:
            raise MeshError(f"{path}: line {number}: a face of 3 vertices lists {len(tokens) - 1} indices")
        bad = next((t for t in tokens[1:4] if not _INDEX.fullmatch(t)), None)
        if bad is not None:
            raise MeshError(f"{path}: line {number}: cannot read the vertex index {bad.decode()[:30]!r}")
        index = [int(t) for t in tokens[1:4]]
        if min(index) < 0 or max(index) >= n_vertices:
            shown = next(i for i in index if i < 0 or i >= n_vertices)
            raise MeshError(f"{path}: face indices out of range (line {number} uses index {shown}, {n_vertices} vertices in the file)")
        face_rows.append(index)
    vertices = np.array([tokens[:3] for _, tokens in body[:n_vertices]], dtype=np.float64)  # [V, 3]
    return vertices, np.array(face_rows, dtype=np.int64)  # [F, 3]


_PLY_TYPES = {
    b"char": "i1", b"int8": "i1", b"uchar": "u1", b"uint8": "u1", b"short": "i2", b"int16": "i2",
    b"ushort": "u2", b"uint16": "u2", b"int": "i4", b"int32": "i4", b"uint": "u4", b"uint32": "u4",
    b"float": "f4", b"float32": "f4", b"double": "f8", b"float64": "f8",
}


def _check_ply(name: str, data: bytes) -> tuple[bytes, int | None]:
    """Check a PLY file's face lists before trimesh reads it (trimesh silently triangulates
    polygons), and blank out non-ASCII bytes of its header comments (trimesh decodes the header
    as UTF-8). Returns the bytes for trimesh and the header's face count (None where the header
    is not understood here: trimesh then reports the problem)."""
    end = re.search(rb"^end_header[ \t\r]*(?:\n|$)", data, re.MULTILINE)
    if end is None or not data.startswith(b"ply"):
        return data, None
    lines = data[: end.end()].split(b"\n")
    for k, line in enumerate(lines):
        if line.lstrip().startswith((b"comment", b"obj_info")):
            lines[k] = line.translate(_NON_ASCII)  # same length
    data = b"\n".join(lines) + data[end.end():]
    body = data[end.end():]
    elements, fmt = [], None
    for line in lines[1:]:
        t = line.split()
        if not t or t[0] in (b"comment", b"obj_info", b"end_header"):
            continue
        if t[0] == b"format" and len(t) == 3:
            fmt = t[1]
        elif t[0] == b"element" and len(t) == 3 and _COUNT.fullmatch(t[2]):
            elements.append((t[1], int(t[2]), []))
        elif t[0] == b"property" and elements and len(t) == 3 and t[1] in _PLY_TYPES:
            elements[-1][2].append((t[2], None, _PLY_TYPES[t[1]]))
        elif t[0] == b"property" and elements and len(t) == 5 and t[1] == b"list" and t[2] in _PLY_TYPES and t[3] in _PLY_TYPES:
            elements[-1][2].append((t[4], _PLY_TYPES[t[2]], _PLY_TYPES[t[3]]))
        else:
            return data, None
    faces = [e for e in elements if e[0] == b"face"]
    if fmt not in (b"ascii", b"binary_little_endian", b"binary_big_endian") or len(faces) != 1:
        return data, None
    lists = [k for k, (pname, ctype, _) in enumerate(faces[0][2]) if ctype is not None]
    named = [k for k in lists if faces[0][2][k][0] in (b"vertex_indices", b"vertex_index")]
    if not (named or len(lists) == 1):
        return data, None
    which = (named or lists)[0]  # the face element's index list, as trimesh picks it
    header_lines = len(lines) - 1 if lines[-1] == b"" else len(lines)

    def refuse_size(where: str, size: int):
        if size > 3:
            raise MeshError(f"{name}: {where}: a face with {size} vertices; {_POLYGON}")
        raise MeshError(f"{name}: {where}: a face needs 3 vertices, got {size}")

    if fmt == b"ascii":
        rows = body.splitlines()
        first = 0
        for ename, count, props in elements:
            if first + count > len(rows):
                raise MeshError(
                    f"{name}: truncated: the header announces {count} {ename.decode(errors='replace')} elements, "
                    f"{max(len(rows) - first, 0)} present"
                )
            for r in range(first, first + count):
                tokens, number = rows[r].split(), header_lines + r + 1
                if not all(map(_NUMBER.fullmatch, tokens)):
                    bad = next(t for t in tokens if not _NUMBER.fullmatch(t))
                    raise MeshError(f"{name}: line {number}: cannot read the number {bad.decode(errors='replace')[:30]!r}")
                pos = 0
                for k, (pname, ctype, _) in enumerate(props):
                    if ctype is None:
                        pos += 1
                        continue
                    if pos >= len(tokens) or not _COUNT.fullmatch(tokens[pos]):
                        raise MeshError(f"{name}: line {number}: cannot read the list length of {pname.decode(errors='replace')!r}")
                    size = int(tokens[pos])
                    if ename == b"face" and k == which and size != 3:
                        refuse_size(f"line {number}", size)
                    pos += 1 + size
                if pos != len(tokens):
                    raise MeshError(f"{name}: line {number}: {len(tokens)} numbers, the header's properties give {pos}")
            first += count
        extra = [r for r in range(first, len(rows)) if rows[r].strip()]
        if extra:
            raise MeshError(f"{name}: line {header_lines + extra[0] + 1}: more data than the header announces")
        return data, faces[0][1]
    import struct

    order = "<" if fmt == b"binary_little_endian" else ">"
    codes = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I"}
    if any(ctype is not None and ctype not in codes for _, _, props in elements for _, ctype, _ in props):
        return data, None  # a float list length: left to trimesh
    pos, truncated = 0, False
    for ename, count, props in elements:
        if all(ctype is None for _, ctype, _ in props):
            pos += count * sum(int(itype[1]) for _, _, itype in props)
            continue
        for r in range(count):  # rows of an element with lists, one by one (one file, read once)
            for k, (pname, ctype, itype) in enumerate(props):
                if ctype is None:
                    pos += int(itype[1])
                    continue
                if pos + int(ctype[1]) > len(body):
                    truncated = True
                    break
                size = struct.unpack_from(order + codes[ctype], body, pos)[0]
                if ename == b"face" and k == which and size != 3:
                    refuse_size(f"face {r}", size)
                pos += int(ctype[1]) + size * int(itype[1])
            if truncated or pos > len(body):
                break
        if truncated or pos > len(body):
            raise MeshError(f"{name}: truncated: the header announces more data than the {len(body)} bytes after it")
    if pos > len(body):
        raise MeshError(f"{name}: truncated: the header announces more data than the {len(body)} bytes after it")
    return data, faces[0][1]


def _check_stl(name: str, data: bytes) -> tuple[bytes, None]:
    """An ASCII STL's facets must be triangles (trimesh regroups any vertex list in threes);
    non-ASCII bytes (a solid's name) become '?' so that trimesh need not guess an encoding."""
    if len(data) >= 84 and 84 + 50 * int.from_bytes(data[80:84], "little") == len(data):
        return data, None  # binary: triangles by construction
    lower = data.lower()
    for k, loop in enumerate(re.finditer(rb"\bouter\s+loop\b(.*?)\bendloop\b", lower, re.DOTALL)):
        size = len(re.findall(rb"\bvertex\b", loop.group(1)))
        if size != 3:
            number = data.count(b"\n", 0, loop.start()) + 1
            what = f"a face with {size} vertices; {_POLYGON}" if size > 3 else f"a face needs 3 vertices, got {size}"
            raise MeshError(f"{name}: line {number}: facet {k}: {what}")
    return data.translate(_NON_ASCII), None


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
    """Write a mesh as a minimal OBJ file, atomically.

    Lines are ``v x y 0`` for a planar mesh, ``v x y z`` for a surface (``%.{digits}g``; 17 digits
    round-trip float64 exactly) and ``f a b c`` (1-based). The text goes to a temporary file in the
    same directory, then ``os.replace``.

    Args:
        path: output file.
        vertices: float64 ``[V, 2]`` (planar), or ``[V, 3]``: written with its z where any z is
            non-zero (a surface), else as a planar mesh.
        faces: integer ``[F, 3]``, 0-based.
    """
    path = os.fspath(path)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64) + 1
    fmt = f"%.{int(digits)}g"
    if v.shape[1] == 3 and np.any(v[:, 2] != 0):
        v = v + 0.0  # + 0.0 turns -0.0 into 0.0
        text = (f"v {fmt} {fmt} {fmt}\n" * len(v)) % tuple(v.ravel().tolist())
    else:
        v = v[:, :2] + 0.0
        text = (f"v {fmt} {fmt} 0\n" * len(v)) % tuple(v.ravel().tolist())
    text += ("f %d %d %d\n" * len(f)) % tuple(f.ravel().tolist())
    atomic_text(path, text)
