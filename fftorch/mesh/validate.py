"""Planar triangle meshes: loading and validation.

A :class:`Mesh` holds ``vertices`` as float64 ``[V, 2]`` and ``faces`` as int64 ``[F, 3]``
(numpy arrays, one row per triangle, counter-clockwise). Vertex and face order are the file's:
primal graph nodes are the vertices in file order, dual graph nodes the faces in file order.

Every validation failure raises :class:`MeshError` (a ``ValueError``) whose message names the
source and the problem, e.g. ``"part.obj: mesh is not planar (z spans 0.3, tolerance 1e-06)"``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from fftorch import _gc

__all__ = ["Mesh", "MeshError", "load_mesh", "mesh_from_arrays", "subdivide"]

SUPPORTED_SUFFIXES = (".obj", ".off", ".ply", ".stl")

# Tolerances relative to the mesh size (bounding-box diagonal L).
PLANAR_RTOL = 1e-6  # |z - z_mean| <= PLANAR_RTOL * L
AREA_RTOL = 1e-12  # a triangle is degenerate when |area| <= AREA_RTOL * L**2


class MeshError(ValueError):
    """A mesh file or array that cannot be used (the message names the source and the problem)."""


@dataclass(frozen=True)
class Mesh:
    """A validated planar triangle mesh.

    Attributes:
        vertices: float64 ``[V, 2]`` xy coordinates, in file order.
        faces: int64 ``[F, 3]`` vertex indices, counter-clockwise, in file order.
        source: where the mesh came from (file path or a label), used in messages.
        flipped: bool ``[F]``, True where the input triangle was clockwise and was reversed.
    """

    vertices: np.ndarray
    faces: np.ndarray
    source: str = "<arrays>"
    flipped: np.ndarray | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def size(self) -> float:
        """Bounding-box diagonal, the length scale used by tolerances."""
        return _bbox_diagonal(self.vertices)

    def __repr__(self) -> str:
        return f"Mesh({self.source!r}, V={self.n_vertices}, F={self.n_faces})"


def _bbox_diagonal(xy: np.ndarray) -> float:
    return float(np.linalg.norm(xy.max(axis=0) - xy.min(axis=0)))


def signed_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed area of each triangle, float64 ``[F]`` (positive when counter-clockwise)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))  # [F, 2] each
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read a planar triangle mesh (OBJ, OFF, PLY or STL) and validate it.

    The file is read with trimesh and ``process=False`` (OBJ with ``maintain_order=True``), so the
    vertex and face order of the file is kept; plain OBJ files (``v`` lines and triangles of
    positive indices, see :func:`_read_plain_obj`) are read directly, with the same result, which
    spares the import of trimesh. STL stores no shared vertices: its coincident
    vertices are merged. Triangles are oriented counter-clockwise.

    Raises:
        MeshError: the file is missing, unreadable, empty, or fails a check of
            :func:`mesh_from_arrays`; the message starts with the path.
    """
    path = os.fspath(path)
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
        plain = _read_plain_obj(path)
        if plain is not None:
            return mesh_from_arrays(*plain, source=name)

    import trimesh  # imported here: it is slow to import (about 0.5 s) and only needed for files

    kwargs = {"process": False, "force": "mesh"}
    if suffix == ".obj":
        kwargs["maintain_order"] = True
        _check_obj_face_indices(path)
    try:
        tm = trimesh.load(path, **kwargs)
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


# OBJ statements the plain reader skips anywhere, and those it accepts only before the first face
# (a later group or material may make trimesh split the mesh, so such files go to trimesh).
_OBJ_SKIPPED = frozenset((b"vt", b"vn", b"vp", b"s"))
_OBJ_HEADER = frozenset((b"o", b"g", b"usemtl", b"mtllib"))


def _read_plain_obj(path: str) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and faces of an OBJ file in the plain subset most mesh files use, else None.

    The subset: ``v x y z`` lines, triangles ``f a b c`` of positive vertex indices (no ``/``
    texture or normal references), comments, blank lines, ``vt``/``vn``/``vp``/``s`` lines, and
    ``o``/``g``/``usemtl``/``mtllib`` before the first face. Such a file gives what trimesh reads
    with ``process=False, maintain_order=True`` (tested on every shipped and shared mesh), without
    importing trimesh; where trimesh misreads the OBJ format (tabs between tokens, indented lines,
    CR line ends, comments after data) it follows the format. Anything else (quads, relative
    indices, line continuations, vertex colours, groups between faces, unparsable numbers) returns
    None and is left to trimesh. Index 0, which trimesh would silently read as vertex 1, is
    refused as in the trimesh path.
    """
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise MeshError(f"{path}: cannot read ({exc.strerror})") from None
    if b"\\\n" in data or b"\\\r" in data:  # line continuation
        return None
    with _gc.paused():  # one list per line: without the pause, full collections cost 10x the parse
        vertex_rows, face_rows, face_lines = [], [], []
        for number, line in enumerate(data.splitlines(), 1):  # one mesh file, read once: not a hot path
            tokens = line.split(b"#", 1)[0].split()
            if not tokens:
                continue
            key = tokens[0]
            if key == b"v" and len(tokens) == 4:
                vertex_rows.append(tokens[1:])
            elif key == b"f" and len(tokens) == 4:
                face_rows.append(tokens[1:])
                face_lines.append(number)
            elif key in _OBJ_SKIPPED or (key in _OBJ_HEADER and not face_rows):
                continue
            else:
                return None
    if not vertex_rows or not face_rows:
        return None  # trimesh gives the usual "no triangles" verdict
    digits = b"".join(b"".join(row) for row in face_rows)
    if not digits.isdigit() or max(len(t) for row in face_rows for t in row) > 18:
        return None  # signs (relative indices), slashes, indices beyond int64: not plain
    if b"_" in b"".join(b"".join(row) for row in vertex_rows):
        return None  # 1_0 is a number to Python, not in OBJ
    try:
        vertices = np.array(vertex_rows, dtype=np.float64)
    except ValueError:
        return None
    faces = np.array(face_rows, dtype=np.int64)
    zero = (faces == 0).any(axis=1)
    if zero.any():  # trimesh would read vertex 1
        raise _index_zero(path, face_lines[int(np.argmax(zero))])
    return vertices, faces - 1


def _index_zero(path: str, line: int) -> MeshError:
    return MeshError(f"{path}: face indices out of range (line {line} uses index 0; OBJ indices start at 1)")


def _check_obj_face_indices(path: str) -> None:
    """OBJ indices are 1-based (negative: relative); trimesh silently reads a 0 as vertex 1."""
    try:
        with open(path, "rb") as fh:
            for number, line in enumerate(fh, 1):
                tokens = line.split(b"#", 1)[0].split()
                if tokens[:1] == [b"f"]:
                    for token in tokens[1:]:
                        head = token.split(b"/")[0]
                        if head.isdigit() and int(head) == 0:
                            raise _index_zero(path, number)
    except OSError as exc:
        raise MeshError(f"{path}: cannot read ({exc.strerror})") from None


def _merge_coincident(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge exactly coincident vertices (first occurrence order), for STL triangle soups."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # unique rows in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return vertices[first[order]], rank[inverse.reshape(-1)][faces]


def mesh_from_arrays(vertices, faces, source: str = "<arrays>") -> Mesh:
    """Validate vertex and face arrays and build a :class:`Mesh`.

    Args:
        vertices: ``[V, 2]`` or ``[V, 3]`` coordinates (z must be constant).
        faces: ``[F, 3]`` integer vertex indices, any winding.
        source: label used in error messages (usually the file path).

    Checks, in order: shapes, finite coordinates, indices in range, unreferenced vertices,
    planarity, degenerate triangles, non-manifold edges, folds (not an embedding), non-manifold
    vertices, existence of a boundary, a single connected component.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] not in (2, 3) or v.shape[0] == 0:
        raise MeshError(f"{source}: vertices must be [V, 2] or [V, 3] with V > 0, got {list(v.shape)}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise MeshError(f"{source}: faces must be triangles [F, 3] with F > 0, got {list(f.shape)}")
    if not np.issubdtype(f.dtype, np.integer):
        raise MeshError(f"{source}: face indices must be integers, got {f.dtype}")
    f = f.astype(np.int64)
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v)).any(axis=1).sum())
        raise MeshError(f"{source}: {bad} vertices have non-finite coordinates")
    nv = v.shape[0]
    if f.min() < 0 or f.max() >= nv:
        raise MeshError(f"{source}: face indices out of range (found {f.min()}..{f.max()}, {nv} vertices)")
    used = np.zeros(nv, dtype=bool)
    used[f.reshape(-1)] = True
    if not used.all():
        raise MeshError(f"{source}: {int((~used).sum())} unreferenced vertices (first: {int(np.flatnonzero(~used)[0])})")
    size = _bbox_diagonal(v[:, :2]) if v.shape[1] == 2 else _bbox_diagonal(v)
    if size == 0:
        raise MeshError(f"{source}: all vertices coincide")
    if v.shape[1] == 3:
        z = v[:, 2]
        span = float(z.max() - z.min())
        if span > PLANAR_RTOL * size:
            raise MeshError(f"{source}: mesh is not planar (z spans {span:.3g}, tolerance {PLANAR_RTOL * size:.3g})")
        v = v[:, :2]
    v = np.ascontiguousarray(v)
    area = signed_areas(v, f)
    degenerate = np.abs(area) <= AREA_RTOL * size * size
    if degenerate.any():
        raise MeshError(f"{source}: {int(degenerate.sum())} degenerate (zero-area) triangles (first: face {int(np.flatnonzero(degenerate)[0])})")
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    if repeated.any():  # unreachable with non-zero area, kept as a guard for the edge logic below
        raise MeshError(f"{source}: triangles with a repeated vertex")

    # Normalise the winding: every triangle counter-clockwise.
    flipped = area < 0
    f = f.copy()
    f[flipped] = f[flipped][:, [0, 2, 1]]

    # Half-edges a -> b of every CCW triangle; undirected and directed multiplicities.
    a = f.reshape(-1)  # [3F]
    b = f[:, [1, 2, 0]].reshape(-1)  # [3F]
    undirected = np.minimum(a, b) * nv + np.maximum(a, b)
    ukeys, ucount = np.unique(undirected, return_counts=True)
    if (ucount > 2).any():
        k = int(ukeys[np.argmax(ucount > 2)])
        raise MeshError(f"{source}: {int((ucount > 2).sum())} non-manifold edges (first: {k // nv}-{k % nv}, in {int(ucount.max())} triangles)")
    dkeys, dcount = np.unique(a * nv + b, return_counts=True)
    if (dcount > 1).any():
        raise MeshError(
            f"{source}: folded mesh, {int((dcount > 1).sum())} edges have both triangles on the same side "
            "(not an embedding of the plane)"
        )
    # Boundary half-edges: those whose twin b -> a is absent.
    twin = np.isin(b * nv + a, dkeys, assume_unique=False)
    boundary = ~twin  # [3F]
    if not boundary.any():
        raise MeshError(f"{source}: mesh has no boundary (closed surface)")
    # Vertex manifoldness: a boundary vertex starts exactly one boundary half-edge and ends one,
    # and the angles around an interior vertex sum to 2*pi (4*pi would be a double cover).
    starts = np.bincount(a[boundary], minlength=nv)
    if (starts > 1).any():
        raise MeshError(f"{source}: {int((starts > 1).sum())} non-manifold vertices (first: {int(np.argmax(starts > 1))}, where several boundary loops touch)")
    angle_sum = np.bincount(f.reshape(-1), weights=_corner_angles(v, f).reshape(-1), minlength=nv)
    interior = starts == 0
    off = interior & (np.abs(angle_sum - 2 * np.pi) > 1e-6)
    if off.any():
        raise MeshError(f"{source}: folded mesh, angles around {int(off.sum())} interior vertices do not sum to 2*pi (first: {int(np.argmax(off))})")
    over = ~interior & (angle_sum >= 2 * np.pi - 1e-9)
    if over.any():
        raise MeshError(f"{source}: folded mesh, triangles around {int(over.sum())} boundary vertices overlap (angles sum to 2*pi or more; first: {int(np.argmax(over))})")
    crossings = _boundary_crossings(v, a[boundary], b[boundary])
    if crossings:
        raise MeshError(f"{source}: folded mesh, boundary edges cross each other ({crossings} crossings; the mesh overlaps itself)")
    n_comp = _count_components(nv, np.stack([a, b]))
    if n_comp > 1:
        raise MeshError(f"{source}: mesh has {n_comp} connected components, expected one")
    return Mesh(vertices=v, faces=f, source=source, flipped=flipped)


def _boundary_crossings(v: np.ndarray, src: np.ndarray, dst: np.ndarray) -> int:
    """Number of pairs of boundary edges that cross (share no vertex, cut each other).

    A locally valid mesh can still overlap itself (a strip winding more than once); its boundary
    then crosses itself. Candidate pairs come from a uniform grid over the edges' bounding boxes,
    so the cost is about linear in the number of boundary edges.
    """
    p, q = v[src], v[dst]  # [nb, 2]
    nb = src.size
    if nb < 4:
        return 0
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    origin = lo.min(axis=0)
    h = 2.0 * float(np.median(np.hypot(*(q - p).T)))
    while True:  # coarsen the grid until the boxes cover a bounded number of cells
        c0 = np.floor((lo - origin) / h).astype(np.int64)
        c1 = np.floor((hi - origin) / h).astype(np.int64)
        nx, ny = c1[:, 0] - c0[:, 0] + 1, c1[:, 1] - c0[:, 1] + 1
        counts = nx * ny
        if counts.sum() <= 16 * nb:
            break
        h *= 2.0
    seg = np.repeat(np.arange(nb), counts)
    local = np.arange(seg.size) - np.repeat(np.cumsum(counts) - counts, counts)
    ix = c0[seg, 0] + local % nx[seg]
    iy = c0[seg, 1] + local // nx[seg]
    key = ix * (int(c1[:, 1].max()) + 1) + iy
    order = np.lexsort((seg, key))
    key, seg = key[order], seg[order]
    first, second = [], []
    shift = 1
    while shift < key.size:  # pairs within a cell: equal keys at distance 1, 2, ... (occupancy)
        same = key[shift:] == key[:-shift]
        if not same.any():
            break
        first.append(seg[:-shift][same])
        second.append(seg[shift:][same])
        shift += 1
    if not first:
        return 0
    i, j = np.concatenate(first), np.concatenate(second)
    pairs = np.unique(np.minimum(i, j) * nb + np.maximum(i, j))
    i, j = pairs // nb, pairs % nb
    apart = (src[i] != src[j]) & (src[i] != dst[j]) & (dst[i] != src[j]) & (dst[i] != dst[j])
    i, j = i[apart], j[apart]

    def orient(a, b, c):
        return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])

    cut = (orient(p[i], q[i], p[j]) * orient(p[i], q[i], q[j]) < 0) & (orient(p[j], q[j], p[i]) * orient(p[j], q[j], q[i]) < 0)
    return int(cut.sum())


def _corner_angles(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Interior angle at each corner of each triangle, float64 ``[F, 3]``."""
    p = v[f]  # [F, 3, 2]
    e1 = np.roll(p, -1, axis=1) - p  # to next corner
    e2 = np.roll(p, 1, axis=1) - p  # to previous corner
    cross = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
    dot = (e1 * e2).sum(-1)
    return np.arctan2(np.abs(cross), dot)


def _count_components(n: int, edges: np.ndarray) -> int:
    """Number of connected components of the graph on ``n`` nodes with ``edges`` ``[2, E]``."""
    root = component_roots(n, edges[0], edges[1])
    return int((root == np.arange(n)).sum())


def component_roots(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Smallest node id of each node's connected component, int64 ``[n]`` (edges ``i - j``).

    Vectorised union-find (no scipy import, which costs about 0.25 s): every round hooks the larger
    root of each edge whose ends lie in different trees onto the smaller one, then compresses the
    paths by pointer jumping; each round at least halves the number of trees that still touch
    another, so there are O(log n) rounds.
    """
    parent = np.arange(n, dtype=np.int64)
    i, j = np.asarray(i, dtype=np.int64), np.asarray(j, dtype=np.int64)
    while True:
        while True:  # pointer jumping until every node points at its root
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
        ri, rj = parent[i], parent[j]
        cross = ri != rj
        if not cross.any():
            return parent
        np.minimum.at(parent, np.maximum(ri[cross], rj[cross]), np.minimum(ri[cross], rj[cross]))


def subdivide(mesh: Mesh, levels: int = 1) -> Mesh:
    """Midpoint subdivision (each triangle into four), ``levels`` times; vertex 0..V-1 kept first.

    New vertices (edge midpoints) follow the original ones in the order of their sorted edge keys,
    and each face ``(a, b, c)`` becomes ``(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)``
    in face order, so the result is deterministic and counter-clockwise.
    """
    if levels < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    v, f = mesh.vertices, mesh.faces
    for _ in range(levels):
        nv = v.shape[0]
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        keys = np.stack([np.minimum(x, y) * nv + np.maximum(x, y) for x, y in ((a, b), (b, c), (c, a))], axis=1)
        uniq, inv = np.unique(keys.reshape(-1), return_inverse=True)
        mid = nv + inv.reshape(-1, 3)  # [F, 3] vertex ids of ab, bc, ca
        ab, bc, ca = mid[:, 0], mid[:, 1], mid[:, 2]
        v = np.concatenate([v, 0.5 * (v[uniq // nv] + v[uniq % nv])])
        f = np.stack([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1), np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)], axis=1).reshape(-1, 3)
    return mesh_from_arrays(v, f, source=f"{mesh.source} (subdivided x{levels})" if levels else mesh.source)
