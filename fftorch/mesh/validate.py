"""Triangle meshes: the :class:`Mesh` record and its one validator, :func:`mesh_from_arrays`.

A :class:`Mesh` holds ``vertices`` as float64 ``[V, 2]`` for a planar mesh, or ``[V, 3]`` for a
curved surface (:attr:`Mesh.is_surface`), and ``faces`` as int64 ``[F, 3]`` (numpy arrays, one row
per triangle; a planar mesh's counter-clockwise, a surface's consistently oriented as given). Vertex
and face order are the input's: primal graph nodes are the vertices in file order, dual graph nodes
the faces in file order (``docs/conventions.md``). Surfaces are validated by
:func:`fftorch.mesh.surface.check_surface` (``docs/surfaces.md``).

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
    "edge_multiplicities",
]

# Tolerances relative to the mesh size (bounding-box diagonal L).
PLANAR_RTOL = 1e-6  # |z - z_mean| <= PLANAR_RTOL * L
AREA_RTOL = 1e-12  # a triangle is degenerate when |area| <= AREA_RTOL * L**2
TOUCH_RTOL = 1e-9  # a boundary vertex within TOUCH_RTOL * L of another boundary edge touches it


class MeshError(ValueError):
    """A mesh file or array that cannot be used (the message names the source and the problem)."""


@dataclass(frozen=True)
class Mesh:
    """A validated triangle mesh, planar or a curved surface (build it with :func:`mesh_from_arrays`
    or :func:`fftorch.mesh.load_mesh`).

    Attributes:
        vertices: float64 ``[V, 2]`` xy coordinates of a planar mesh, or ``[V, 3]`` of a surface,
            in file order.
        faces: int64 ``[F, 3]`` vertex indices in file order: counter-clockwise on a planar mesh;
            on a surface as given (consistently oriented: the normal of each triangle by the
            right-hand rule).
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
    def is_surface(self) -> bool:
        """True for a curved surface (``vertices [V, 3]``), False for a planar mesh (``[V, 2]``)."""
        return self.vertices.shape[1] == 3

    @property
    def size(self) -> float:
        """Bounding-box diagonal, the length scale used by tolerances."""
        return _bbox_diagonal(self.vertices)

    def __repr__(self) -> str:
        return f"Mesh({self.source!r}, V={self.n_vertices}, F={self.n_faces})"


def _bbox_diagonal(xy: np.ndarray) -> float:
    """Bounding-box diagonal, without the underflow of ``norm`` at 1e-300 or overflow at 1e300."""
    extent = xy.max(axis=0) - xy.min(axis=0)
    top = float(np.abs(extent).max())
    if top == 0.0 or not np.isfinite(top):
        return top
    return top * float(np.sqrt(np.sum((extent / top) ** 2)))


def _normalised(xy: np.ndarray) -> np.ndarray:
    """Coordinates moved to the bounding box's corner and divided by its diagonal: every
    tolerance of the checks is then relative, and products of coordinates near 1e300 or 1e-300
    neither overflow nor underflow."""
    lo = xy.min(axis=0)
    size = _bbox_diagonal(xy)
    return (xy - lo) / size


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
    p = vertices[faces]  # [F, 3, 2] (or [F, 3, 3] on a surface)
    e1 = np.roll(p, -1, axis=1) - p  # to next corner
    e2 = np.roll(p, 1, axis=1) - p  # to previous corner
    if p.shape[-1] == 3:
        cross = np.linalg.norm(np.cross(e1, e2), axis=-1)
    else:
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
            starts one boundary half-edge, as in every :class:`Mesh`). On a surface (``[V, 3]``)
            the loop called outer is the longest one (the lowest vertex first among exact ties).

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
    p = _normalised(np.asarray(vertices, dtype=np.float64))
    if p.shape[1] == 3:  # a surface: no signed area; the longest loop first
        lengths = [float(np.linalg.norm(p[np.roll(w, -1)] - p[w], axis=1).sum()) for w in walks]
        outer = int(np.argmax(lengths))
    else:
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


def edge_multiplicities(a: np.ndarray, b: np.ndarray, n_vertices: int, source: str) -> tuple[np.ndarray, np.ndarray]:
    """The half-edges ``a -> b`` ``[3F]`` checked for non-manifold edges (an edge in three
    triangles or more: a MeshError naming the first), then ``(keys, counts)`` of the directed
    half-edges (``a * V + b``): a count above 1 is an edge two triangles walk the same way, which
    each validator reports in its own terms (a fold on a plane, a bad orientation on a surface)."""
    nv = n_vertices
    ukeys, ucount = np.unique(np.minimum(a, b) * nv + np.maximum(a, b), return_counts=True)
    if (ucount > 2).any():
        k = int(ukeys[np.argmax(ucount > 2)])
        raise MeshError(f"{source}: {int((ucount > 2).sum())} non-manifold edges (first: {k // nv}-{k % nv}, in {int(ucount.max())} triangles)")
    return np.unique(a * nv + b, return_counts=True)


# ----------------------------------------------------------------------------------------------
# The validator


def _to_plane(v: np.ndarray, f: np.ndarray, size: float, source: str, refuse: bool = True) -> np.ndarray | None:
    """``[V, 2]`` coordinates of a ``[V, 3]`` mesh in its own plane (None for a mesh that is not
    planar, unless ``refuse``: then a MeshError).

    A mesh at constant z keeps its x and y (bitwise, as a ``[V, 2]`` mesh would). Any other planar
    mesh is mapped to its best-fit plane (the smallest singular direction of the centred points):
    the plane's normal is turned to the side of the mesh's summed area vector, so that most input
    triangles are counter-clockwise in the plane, and the first in-plane axis is the projection of
    the coordinate axis least aligned with the normal. A point farther than ``PLANAR_RTOL * L``
    from that plane is refused (the message gives the distance).
    """
    z = v[:, 2]
    span = float(z.max() - z.min())
    if span <= PLANAR_RTOL * size:
        return np.ascontiguousarray(v[:, :2])
    u = _normalised(v)  # the bounding-box diagonal is 1 (no overflow in the products below)
    centred = u - u.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][2]
    off = float(np.abs(centred @ normal).max())
    if off > PLANAR_RTOL:
        if not refuse:
            return None
        raise MeshError(
            f"{source}: mesh is not planar (a vertex lies {off * size:.3g} from the best-fit plane, tolerance {PLANAR_RTOL * size:.3g})"
        )
    a, b, c = (u[f[:, k]] for k in range(3))
    if float(np.cross(b - a, c - a).sum(axis=0) @ normal) < 0:
        normal = -normal
    axis = np.eye(3)[int(np.argmin(np.abs(normal)))]
    e1 = axis - (axis @ normal) * normal
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    return np.ascontiguousarray(np.stack([v @ e1, v @ e2], axis=1))


def _turning_numbers(u: np.ndarray, walks: list) -> np.ndarray:
    """Turning number of each closed walk (vertex ids) of coordinates ``u [V, 2]``: the sum of
    its signed exterior angles over ``2 pi`` (+1 for a simple counter-clockwise loop)."""
    out = []
    for w in walks:  # one vectorised sum per boundary loop
        d = u[np.roll(w, -1)] - u[w]  # edge k leaves w[k]
        e = np.roll(d, -1, axis=0)  # the next edge
        turn = np.arctan2(d[:, 0] * e[:, 1] - d[:, 1] * e[:, 0], (d * e).sum(axis=1))
        out.append(float(turn.sum()) / (2 * np.pi))
    return np.array(out)


def mesh_from_arrays(vertices, faces, source: str = "<arrays>", *, surface: bool | None = None) -> Mesh:
    """Validate vertex and face arrays and build a :class:`Mesh`.

    Args:
        vertices: ``[V, 2]`` or ``[V, 3]`` coordinates. A ``[V, 3]`` mesh at constant z keeps
            its x and y; any other planar one is mapped to its own plane (:func:`_to_plane`); a
            ``[V, 3]`` mesh that is not planar is a curved surface.
        faces: ``[F, 3]`` integer vertex indices, any winding on a planar mesh; on a surface,
            consistently oriented.
        source: label used in error messages (usually the file path).
        surface: None (default): a planar mesh where the coordinates are planar (within
            ``PLANAR_RTOL`` of the size), else a surface. True: a surface in any case (a planar
            mesh too, kept in 3D: the surface code path on it, as the tests compare), validated
            by :func:`fftorch.mesh.surface.check_surface`. False: planar only (a mesh that is not
            is refused, as before surfaces existed).

    Checks, in order: shapes, finite coordinates, indices in range, unreferenced vertices,
    a bounding box within the float64 range, planarity, degenerate triangles, non-manifold
    edges, folds (not an embedding), non-manifold vertices, existence of a boundary, crossing
    and touching boundary edges (T-junctions, collinear overlaps), boundary loops that wind more
    than once (a double cover), a single connected component. The geometric checks run on
    coordinates normalised to a unit bounding-box diagonal, so every tolerance is relative and a
    mesh scaled by 1e-300 or 1e300 gets the same verdicts.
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
    size = _bbox_diagonal(v)
    if not np.isfinite(size):
        raise MeshError(
            f"{source}: coordinates span more than the float64 range (largest magnitude {float(np.abs(v).max()):.3g}); scale the mesh down"
        )
    if size == 0:
        raise MeshError(f"{source}: all vertices coincide")
    if surface is True:
        from fftorch.mesh.surface import check_surface

        v3 = v if v.shape[1] == 3 else np.concatenate([v, np.zeros((len(v), 1))], axis=1)
        return check_surface(v3, f, source)
    if v.shape[1] == 3:
        plane = _to_plane(v, f, size, source, refuse=surface is False)
        if plane is None:
            from fftorch.mesh.surface import check_surface

            return check_surface(v, f, source)
        v = plane
    u = _normalised(v)  # bounding-box diagonal 1: the tolerances below are relative
    area = signed_areas(u, f)
    degenerate = np.abs(area) <= AREA_RTOL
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
    _, dcount = edge_multiplicities(a, b, nv, source)
    if (dcount > 1).any():
        raise MeshError(
            f"{source}: folded mesh, {int((dcount > 1).sum())} edges have both triangles on the same side "
            "(not an embedding of the plane)"
        )
    boundary = _open_half_edges(a, b, nv)  # [3F]
    if not boundary.any():  # unreachable for planar coordinates (kept as a guard)
        raise MeshError(f"{source}: mesh has no boundary (a closed planar mesh)")
    # Vertex manifoldness: a boundary vertex starts exactly one boundary half-edge and ends one,
    # and the angles around an interior vertex sum to 2*pi (4*pi would be a double cover).
    starts = np.bincount(a[boundary], minlength=nv)
    if (starts > 1).any():
        raise MeshError(f"{source}: {int((starts > 1).sum())} non-manifold vertices (first: {int(np.argmax(starts > 1))}, where several boundary loops touch)")
    angle_sum = np.bincount(f.reshape(-1), weights=corner_angles(u, f).reshape(-1), minlength=nv)
    interior = starts == 0
    off = interior & (np.abs(angle_sum - 2 * np.pi) > 1e-6)
    if off.any():
        raise MeshError(f"{source}: folded mesh, angles around {int(off.sum())} interior vertices do not sum to 2*pi (first: {int(np.argmax(off))})")
    over = ~interior & (angle_sum >= 2 * np.pi - 1e-9)
    if over.any():
        raise MeshError(f"{source}: folded mesh, triangles around {int(over.sum())} boundary vertices overlap (angles sum to 2*pi or more; first: {int(np.argmax(over))})")
    src, dst = a[boundary], b[boundary]
    crossings = boundary_crossings(u, src, dst, tol=TOUCH_RTOL)
    if crossings:
        raise MeshError(f"{source}: folded mesh, boundary edges cross each other ({crossings} crossings; the mesh overlaps itself)")
    touching = boundary_crossings(u, src, dst, touching=True, tol=TOUCH_RTOL)
    if touching:
        raise MeshError(
            f"{source}: {touching} pairs of boundary edges touch without sharing a vertex (a boundary vertex on another "
            "boundary edge, a T-junction, or collinear overlapping edges); the triangles must share the vertex"
        )
    n_comp = count_components(nv, a, b)
    if n_comp > 1:
        raise MeshError(f"{source}: mesh has {n_comp} connected components, expected one")
    _, _, walks = boundary_loops(f, nv, u)
    turning = _turning_numbers(u, walks)
    expected = np.r_[1.0, -np.ones(len(walks) - 1)]
    wrong = np.abs(turning - expected) > 1e-6
    if wrong.any():
        k = int(np.argmax(wrong))
        what = "outer boundary" if k == 0 else f"hole {k}"
        raise MeshError(
            f"{source}: folded mesh, the {what} (from vertex {int(walks[k][0])}) turns {turning[k]:+.3g} times, "
            f"expected {expected[k]:+.0f} (the mesh covers part of the plane more than once)"
        )
    return Mesh(vertices=v, faces=f, source=source, flipped=flipped)


def boundary_crossings(v: np.ndarray, src: np.ndarray, dst: np.ndarray, touching: bool = False, tol: float = 0.0) -> int:
    """Number of pairs of boundary edges ``src[k] -> dst[k]`` (vertex ids ``[nb]``, coordinates
    ``v [V, 2]``) that share no vertex and cut each other: cross at an interior point, or with
    ``touching=True`` also touch (an end on the other segment, collinear overlap). With ``tol``,
    an end within distance ``tol`` of the other segment's line counts as on it: it touches, and
    does not cross (rounded coordinates of a T-junction are rarely exactly collinear).

    A locally valid mesh can still overlap itself (a strip winding more than once); its boundary
    then crosses itself. Candidate pairs come from a uniform grid over the edges' bounding boxes,
    so the cost is about linear in the number of boundary edges.
    """
    p, q = v[src], v[dst]  # [nb, 2]
    nb = src.size
    if nb < 4:
        return 0
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    if tol > 0:
        lo, hi = lo - tol, hi + tol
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

    o = [orient(p[i], q[i], p[j]), orient(p[i], q[i], q[j]), orient(p[j], q[j], p[i]), orient(p[j], q[j], q[i])]
    if tol > 0:  # orient(a, b, c) = |b - a| * (signed distance of c from the line a-b)
        li, lj = np.hypot(*(q[i] - p[i]).T), np.hypot(*(q[j] - p[j]).T)
        o = [np.where(np.abs(x) <= tol * l, 0.0, x) for x, l in zip(o, (li, li, lj, lj))]
    if not touching:
        return int(((o[0] * o[1] < 0) & (o[2] * o[3] < 0)).sum())
    # touching: signs may be 0, so the closed bounding boxes must meet too (collinear segments)
    boxes = ((lo[i] <= hi[j]) & (lo[j] <= hi[i])).all(axis=1)
    return int((boxes & (o[0] * o[1] <= 0) & (o[2] * o[3] <= 0)).sum())
