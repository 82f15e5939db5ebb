"""Planar triangle meshes: the :class:`Mesh` record and its one validator, :func:`mesh_from_arrays`.

A :class:`Mesh` holds ``vertices`` as float64 ``[V, 2]`` and ``faces`` as int64 ``[F, 3]``
(numpy arrays, one row per triangle, counter-clockwise). Vertex and face order are the input's:
primal graph nodes are the vertices in file order, dual graph nodes the faces in file order
(``docs/conventions.md``).

Every validation failure raises :class:`MeshError` (a ``ValueError``) whose message names the
source and the problem, e.g. ``"part.obj: mesh is not planar (z spans 0.3, tolerance 1e-06)"``.
The geometric and topological primitives the checks use (signed areas, corner angles, boundary
half-edges and loops, connected components, boundary crossings) are public here, and every other
module (mesh generation, figures) uses these, so each exists once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Mesh",
    "MeshError",
    "mesh_from_arrays",
    "signed_areas",
    "corner_angles",
    "boundary_loops",
    "count_components",
    "boundary_crossings",
]

# Tolerances relative to the mesh size (bounding-box diagonal L).
PLANAR_RTOL = 1e-6  # |z - z_mean| <= PLANAR_RTOL * L
AREA_RTOL = 1e-12  # a triangle is degenerate when |area| <= AREA_RTOL * L**2


class MeshError(ValueError):
    """A mesh file or array that cannot be used (the message names the source and the problem)."""


@dataclass(frozen=True)
class Mesh:
    """A validated planar triangle mesh (build it with :func:`mesh_from_arrays` or
    :func:`fftorch.mesh.load_mesh`).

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
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def size(self) -> float:
        """Bounding-box diagonal, the length scale used by tolerances."""
        return _bbox_diagonal(self.vertices)

    def __repr__(self) -> str:
        return f"Mesh({self.source!r}, V={self.n_vertices}, F={self.n_faces})"


def _bbox_diagonal(xy: np.ndarray) -> float:
    return float(np.linalg.norm(xy.max(axis=0) - xy.min(axis=0)))


# ----------------------------------------------------------------------------------------------
# Primitives


def signed_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed area of each triangle, float64 ``[F]`` (positive when counter-clockwise).

    Args:
        vertices: float64 ``[V, 2]``.
        faces: integer ``[F, 3]``.
    """
    a, b, c = (vertices[faces[:, k]] for k in range(3))  # [F, 2] each
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def corner_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unsigned interior angle (radians) at each corner of each triangle, float64 ``[F, 3]``.

    Args:
        vertices: float64 ``[V, 2]``.
        faces: integer ``[F, 3]``; corner ``k`` of face ``f`` sits at ``faces[f, k]``.
    """
    p = vertices[faces]  # [F, 3, 2]
    e1 = np.roll(p, -1, axis=1) - p  # to next corner
    e2 = np.roll(p, 1, axis=1) - p  # to previous corner
    cross = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
    dot = (e1 * e2).sum(-1)
    return np.arctan2(np.abs(cross), dot)


def _open_half_edges(a: np.ndarray, b: np.ndarray, n_vertices: int) -> np.ndarray:
    """bool ``[H]``: the half-edges ``a -> b`` whose twin ``b -> a`` is absent (the boundary).

    Exact membership of the twins' keys among the half-edges' keys, by a sorted search of the
    sorted twins (as ``~np.isin``, several times faster: this runs on every mesh and graph)."""
    keys = np.sort(a * n_vertices + b)
    twin = b * n_vertices + a
    absent = np.ones(twin.size, dtype=bool)
    if twin.size:
        order = np.argsort(twin)
        sorted_twin = twin[order]
        pos = np.minimum(np.searchsorted(keys, sorted_twin), keys.size - 1)
        absent[order] = keys[pos] != sorted_twin
    return absent


def boundary_loops(faces: np.ndarray, n_vertices: int, vertices: np.ndarray | None = None) -> tuple:
    """Boundary half-edges of an oriented edge-manifold mesh, their loop labels and, given the
    coordinates, each loop's vertices in boundary order (the one routine for boundary loops: the
    graphs' ``loops`` come from here).

    Args:
        faces: int64 ``[F, 3]``, consistently oriented (counter-clockwise for ``vertices``).
        n_vertices: V.
        vertices: optional float ``[V, 2]`` coordinates; with them the loops are also walked, and
            the outer one found, which needs a vertex-manifold boundary (each boundary vertex
            starts one boundary half-edge, as in every :class:`Mesh`).

    Returns:
        ``(edges int64 [B, 2], loop int64 [B])``: each boundary half-edge ``a -> b`` (as in its
        triangle, in face order) and the loop it belongs to, ``0 .. n_loops - 1`` numbered in the
        order of the loops' lowest vertices.

        With ``vertices``: ``(edges, loop, walks)``, the loops numbered outer first (the loop of
        largest signed area, the only positive one), then the holes in the order of their lowest
        vertices; ``walks[k]`` (int64 ``[n_k]``) is the vertices of loop ``k`` from its lowest
        vertex along its half-edges (interior on the left: the outer loop counter-clockwise, the
        holes clockwise).
    """
    a, b = faces.reshape(-1), faces[:, [1, 2, 0]].reshape(-1)
    boundary = _open_half_edges(a, b, n_vertices)
    edges = np.stack([a[boundary], b[boundary]], axis=1)
    if len(edges) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return (edges, empty) if vertices is None else (edges, empty, [])
    _, label = _components(n_vertices, edges[:, 0], edges[:, 1])  # [V], interior vertices alone
    loop = np.unique(label[edges[:, 0]], return_inverse=True)[1].reshape(-1).astype(np.int64)
    if vertices is None:
        return edges, loop
    walks = _walk_loops(edges, loop)
    p = np.asarray(vertices)
    # shoelace area per loop: positive for the outer loop (CCW), negative for holes
    areas = [0.5 * float(np.sum(p[w, 0] * p[np.roll(w, -1), 1] - p[np.roll(w, -1), 0] * p[w, 1])) for w in walks]
    outer = int(np.argmax(areas))
    order = [outer] + [k for k in range(len(walks)) if k != outer]
    rank = np.empty(len(walks), dtype=np.int64)
    rank[order] = np.arange(len(walks))
    return edges, rank[loop], [walks[k] for k in order]


def _walk_loops(edges: np.ndarray, loop: np.ndarray) -> list[np.ndarray]:
    """Vertices of each loop ``0 .. n_loops - 1`` (labelled by :func:`boundary_loops`, in the order
    of their lowest vertices), from the lowest along the half-edges ``edges [B, 2]``: one
    breadth-first order (scipy) per loop on the successor graph, where each vertex has one
    out-edge, so the order is the walk."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import breadth_first_order

    nodes, first = np.unique(edges[:, 0], return_index=True)  # boundary vertices, increasing
    if nodes.size != len(edges) or not np.array_equal(np.unique(edges[:, 1]), nodes):
        raise ValueError("boundary is not a union of simple loops (a vertex starts several boundary half-edges)")
    n = nodes.size
    succ = np.searchsorted(nodes, edges[first, 1])  # local successor of nodes[i]
    graph = csr_matrix((np.ones(n), succ, np.arange(n + 1)), shape=(n, n))
    _, start = np.unique(loop[first], return_index=True)  # the lowest local vertex of each loop
    return [nodes[breadth_first_order(graph, int(s), directed=True, return_predecessors=False)].astype(np.int64) for s in start]


def _components(n: int, i: np.ndarray, j: np.ndarray) -> tuple[int, np.ndarray]:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    return connected_components(graph, directed=False)


def count_components(n: int, i: np.ndarray, j: np.ndarray) -> int:
    """Number of connected components of the graph on ``n`` nodes with edges ``i[k] - j[k]``
    (int arrays ``[E]``; isolated nodes count as components), by scipy's ``connected_components``."""
    return int(_components(n, np.asarray(i), np.asarray(j))[0])


# ----------------------------------------------------------------------------------------------
# The validator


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
    _, dcount = np.unique(a * nv + b, return_counts=True)
    if (dcount > 1).any():
        raise MeshError(
            f"{source}: folded mesh, {int((dcount > 1).sum())} edges have both triangles on the same side "
            "(not an embedding of the plane)"
        )
    boundary = _open_half_edges(a, b, nv)  # [3F]
    if not boundary.any():
        raise MeshError(f"{source}: mesh has no boundary (closed surface)")
    # Vertex manifoldness: a boundary vertex starts exactly one boundary half-edge and ends one,
    # and the angles around an interior vertex sum to 2*pi (4*pi would be a double cover).
    starts = np.bincount(a[boundary], minlength=nv)
    if (starts > 1).any():
        raise MeshError(f"{source}: {int((starts > 1).sum())} non-manifold vertices (first: {int(np.argmax(starts > 1))}, where several boundary loops touch)")
    angle_sum = np.bincount(f.reshape(-1), weights=corner_angles(v, f).reshape(-1), minlength=nv)
    interior = starts == 0
    off = interior & (np.abs(angle_sum - 2 * np.pi) > 1e-6)
    if off.any():
        raise MeshError(f"{source}: folded mesh, angles around {int(off.sum())} interior vertices do not sum to 2*pi (first: {int(np.argmax(off))})")
    over = ~interior & (angle_sum >= 2 * np.pi - 1e-9)
    if over.any():
        raise MeshError(f"{source}: folded mesh, triangles around {int(over.sum())} boundary vertices overlap (angles sum to 2*pi or more; first: {int(np.argmax(over))})")
    crossings = boundary_crossings(v, a[boundary], b[boundary])
    if crossings:
        raise MeshError(f"{source}: folded mesh, boundary edges cross each other ({crossings} crossings; the mesh overlaps itself)")
    n_comp = count_components(nv, a, b)
    if n_comp > 1:
        raise MeshError(f"{source}: mesh has {n_comp} connected components, expected one")
    return Mesh(vertices=v, faces=f, source=source, flipped=flipped)


def boundary_crossings(v: np.ndarray, src: np.ndarray, dst: np.ndarray, touching: bool = False) -> int:
    """Number of pairs of boundary edges ``src[k] -> dst[k]`` (vertex ids ``[nb]``, coordinates
    ``v [V, 2]``) that share no vertex and cut each other: cross at an interior point, or with
    ``touching=True`` also touch (an end on the other segment, collinear overlap).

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

    s1, s2 = orient(p[i], q[i], p[j]) * orient(p[i], q[i], q[j]), orient(p[j], q[j], p[i]) * orient(p[j], q[j], q[i])
    if not touching:
        return int(((s1 < 0) & (s2 < 0)).sum())
    # touching: signs may be 0, so the closed bounding boxes must meet too (collinear segments)
    boxes = ((lo[i] <= hi[j]) & (lo[j] <= hi[i])).all(axis=1)
    return int((boxes & (s1 <= 0) & (s2 <= 0)).sum())
