"""Curved triangle surfaces: their validation, and the tangent frames and transport of both graphs.

A surface is a :class:`~fftorch.mesh.validate.Mesh` with ``vertices [V, 3]``: a manifold,
consistently oriented triangle mesh in 3D, open (with boundary loops) or closed, of any genus, in
one connected component (:func:`check_surface`). The geometry a cross field needs on it is
intrinsic (corner angles and edge lengths), computed here with NumPy in float64 once per graph
(``docs/surfaces.md`` has the derivations):

* **Primal graph** (:func:`vertex_frames`): each vertex's tangent plane flattened by angle-sum
  scaling (the discrete Levi-Civita connection of Knoppel et al. 2013): the directions of the
  vertex's outgoing edges, counter-clockwise from a reference edge (the vertex's lowest corner,
  or on the boundary its outgoing boundary edge), at the cumulative corner angles times
  ``s_v = 2 pi / Theta_v`` at interior vertices (``Theta_v`` the angle sum) and ``s_v = 1`` on the
  boundary, where the plane is not closed. A planar mesh then has a flat connection (no
  curvature in any triangle), as the plane should.
* **Dual graph** (:func:`face_frames`): each triangle's own plane, its reference direction along
  its first edge ``faces[f, 0] -> faces[f, 1]``.
* **Transport** (both functions above): per graph edge ``(i, j)``, ``i < j``, the angle
  ``rho_ij`` with which the energy compares the two crosses, ``2 (1 - cos 4 (theta_i - theta_j -
  rho_ij))``: a smooth field has ``theta_i = theta_j + rho_ij``. It is the difference of the
  edge's direction in the two frames, reduced modulo ``pi / 2`` into ``[-pi/4, pi/4)`` (only
  ``4 rho`` matters).
* **Curvature of the cycles**: the angle by which transport turns a vector around each cycle
  of the graph, counter-clockwise. Primal (triangles): ``K_f = sum over the corners of (s_v - 1)
  alpha_c``; dual (rings around interior vertices): the angle defect ``2 pi - Theta_v``. They sum
  to ``sum over interior vertices of (2 pi - Theta_v)``, the discrete Gauss-Bonnet total.
"""

from __future__ import annotations

import numpy as np

from fftorch.mesh.validate import AREA_RTOL, Mesh, MeshError, _normalised, _open_half_edges, corner_angles, count_components, edge_multiplicities

__all__ = ["check_surface", "vertex_frames", "face_frames", "reduce_quarter", "SurfaceFrames"]

QUARTER = np.pi / 2


def reduce_quarter(x: np.ndarray) -> np.ndarray:
    """Angles reduced modulo ``pi / 2`` into ``[-pi/4, pi/4)``."""
    return x - QUARTER * np.floor((x + np.pi / 4) / QUARTER)


# ----------------------------------------------------------------------------------------------
# Validation


def check_surface(v: np.ndarray, f: np.ndarray, source: str) -> Mesh:
    """Validate a surface ``v [V, 3]`` (float64), ``f [F, 3]`` (int64, indices in range, every
    vertex used: :func:`~fftorch.mesh.validate.mesh_from_arrays` checked those) and build its Mesh.

    Checks, in order: degenerate triangles (area at most ``AREA_RTOL`` of the squared size),
    non-manifold edges (in three triangles or more), inconsistent orientation (an edge walked in
    the same direction by both its triangles: the faces are not oriented alike, or the surface is
    not orientable), non-manifold vertices (the triangles around a vertex form several fans), one
    connected component. Closed surfaces are accepted. The faces are kept as given (no flipping:
    on a surface a triangle's winding is its side).
    """
    u = _normalised(v)
    nv = v.shape[0]
    a_, b_, c_ = (u[f[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b_ - a_, c_ - a_), axis=1)
    degenerate = area <= AREA_RTOL
    if degenerate.any():
        raise MeshError(f"{source}: {int(degenerate.sum())} degenerate (zero-area) triangles (first: face {int(np.flatnonzero(degenerate)[0])})")
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    dkeys, dcount = edge_multiplicities(a, b, nv, source)
    if (dcount > 1).any():
        k = int(dkeys[np.argmax(dcount > 1)])
        raise MeshError(
            f"{source}: inconsistent orientation, {int((dcount > 1).sum())} edges are walked in the same direction by both their "
            f"triangles (first: {k // nv}-{k % nv}); orient the faces alike (trimesh.repair.fix_winding does), or the surface is not orientable"
        )
    fans = _fan_count(f, nv)
    if (fans > 1).any():
        raise MeshError(f"{source}: {int((fans > 1).sum())} non-manifold vertices (first: {int(np.argmax(fans > 1))}, where {int(fans.max())} fans of triangles meet)")
    n_comp = count_components(nv, a, b)
    if n_comp > 1:
        raise MeshError(f"{source}: mesh has {n_comp} connected components, expected one")
    return Mesh(vertices=np.ascontiguousarray(v, dtype=np.float64), faces=f.copy(), source=source, flipped=np.zeros(len(f), dtype=bool))


def _next_corner(f: np.ndarray, nv: int) -> np.ndarray:
    """int64 ``[3F]``: for corner ``c`` (vertex ``v`` of face ``(v, q, r)``, starting half-edge
    ``v -> q``), the corner of the next face counter-clockwise around ``v``, the one starting
    ``v -> r``; -1 where there is none (``r -> v`` is a boundary edge)."""
    src = f.reshape(-1)
    dst = f[:, [1, 2, 0]].reshape(-1)
    prev = f[:, [2, 0, 1]].reshape(-1)
    key = src * nv + dst
    order = np.argsort(key, kind="stable")
    skey = key[order]
    want = src * nv + prev
    pos = np.minimum(np.searchsorted(skey, want), skey.size - 1)
    return np.where(skey[pos] == want, order[pos], -1)


def _fan_count(f: np.ndarray, nv: int) -> np.ndarray:
    """int64 ``[V]``: the number of fans (corners linked across shared edges) at each vertex; 1
    on a manifold vertex."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nxt = _next_corner(f, nv)
    n = nxt.size
    has = nxt >= 0
    graph = coo_matrix((np.ones(int(has.sum())), (np.flatnonzero(has), nxt[has])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    pairs = np.unique(np.stack([f.reshape(-1), label], axis=1), axis=0)
    return np.bincount(pairs[:, 0], minlength=nv)


# ----------------------------------------------------------------------------------------------
# Frames, transport, curvature


class SurfaceFrames:
    """The intrinsic geometry of a surface's corners and half-edges (float64 NumPy), computed once.

    Corner ``c = 3 f + k`` sits at vertex ``faces[f, k]`` and starts the half-edge ``faces[f, k] ->
    faces[f, (k + 1) % 3]`` (as :class:`fftorch.graph._HalfEdges`).

    Attributes:
        alpha: ``[3F]`` corner angles.
        angle_sum: ``[V]`` ``Theta_v``.
        boundary_vertex: bool ``[V]``.
        scale: ``[V]`` ``s_v`` (``2 pi / Theta_v`` inside, 1 on the boundary).
        out_angle: ``[3F]`` direction of each corner's half-edge in its vertex's flattened plane.
        in_angle: ``[V]`` on boundary vertices, the direction of the edge back along the incoming
            boundary half-edge (``Theta_v``); NaN elsewhere.
        face_angle: ``[3F]`` direction of each half-edge in its triangle's frame (half-edge 0 at 0).
        length: ``[3F]`` half-edge lengths.
        reference: ``[V]`` the corner whose half-edge gives each vertex its direction 0.
    """

    def __init__(self, mesh: Mesh):
        f = mesh.faces
        nv = mesh.n_vertices
        v = mesh.vertices
        self.alpha = corner_angles(v, f).reshape(-1)  # [3F]
        src = f.reshape(-1)
        dst = f[:, [1, 2, 0]].reshape(-1)
        self.length = np.linalg.norm(v[dst] - v[src], axis=1)
        self.angle_sum = np.bincount(src, weights=self.alpha, minlength=nv)
        open_ = _open_half_edges(src, dst, nv)
        self.boundary_vertex = np.zeros(nv, dtype=bool)
        self.boundary_vertex[src[open_]] = True
        self.scale = np.where(self.boundary_vertex, 1.0, 2.0 * np.pi / np.where(self.angle_sum > 0, self.angle_sum, 1.0))
        # the walk counter-clockwise around each vertex, from its reference corner
        nxt = _next_corner(f, nv)
        n_corners = src.size
        start = np.full(nv, n_corners, dtype=np.int64)
        np.minimum.at(start, src, np.arange(n_corners))  # the lowest corner
        bstart = np.flatnonzero(open_)  # a boundary vertex starts its walk at its outgoing boundary half-edge
        start[src[bstart]] = bstart
        self.reference = start  # [V]: the corner whose half-edge is each vertex's direction 0
        valence = np.bincount(src, minlength=nv)
        cum = np.zeros(nv)
        cur = start.copy()
        self.out_angle = np.full(n_corners, np.nan)
        for t in range(int(valence.max())):  # loop over ring positions (<= max valence), vectorised over vertices
            live = t < valence
            cv = cur[live]
            self.out_angle[cv] = cum[live] * self.scale[live]
            cum[live] += self.alpha[cv]
            cur[live] = np.where(nxt[cv] >= 0, nxt[cv], cv)
        self.in_angle = np.where(self.boundary_vertex, self.angle_sum, np.nan)
        a3 = self.alpha.reshape(-1, 3)
        self.face_angle = np.stack([np.zeros(len(f)), np.pi - a3[:, 1], 2.0 * np.pi - a3[:, 1] - a3[:, 2]], axis=1).reshape(-1)


def vertex_frames(mesh: Mesh, frames: SurfaceFrames, edge_index: np.ndarray, find) -> dict:
    """The primal graph's surface data.

    Args:
        edge_index: int64 ``[2, E]``, ``i < j``.
        find: ``find(a, b)`` -> the corner of half-edge ``a -> b``, -1 where absent.

    Returns:
        dict with ``transport [E]`` (``rho_ij``), ``edge_angle [E]`` (direction of ``i -> j`` in
        ``i``'s plane) and ``cycle_curvature [F]`` (the triangles' ``K_f``); the boundary normals
        come from :func:`primal_boundary_normals`.
    """
    i, j = edge_index
    ang_ij = _direction(frames, find, i, j)
    ang_ji = _direction(frames, find, j, i)
    transport = reduce_quarter(ang_ij - ang_ji)
    scale = frames.scale[mesh.faces.reshape(-1)]
    curvature = ((scale - 1.0) * frames.alpha).reshape(-1, 3).sum(axis=1)
    return dict(transport=transport, edge_angle=ang_ij, cycle_curvature=curvature)


def _direction(frames: SurfaceFrames, find, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Direction of the edge ``a -> b`` in ``a``'s flattened plane: its half-edge's angle, or for
    an edge whose only half-edge is the boundary ``b -> a``, the end of ``a``'s fan (``Theta_a``)."""
    c = find(a, b)
    return np.where(c >= 0, frames.out_angle[np.maximum(c, 0)], frames.in_angle[a])


def primal_boundary_normals(frames: SurfaceFrames, corners: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals (complex) of the boundary half-edges ``corners`` (``a -> b``) in the
    frames of ``a`` (the reference direction of a boundary vertex is its outgoing boundary edge:
    the normal is at ``-pi/2``) and of ``b`` (the edge comes in along ``Theta_b + pi``: the normal
    is at ``Theta_b + pi/2``)."""
    at_src = np.full(corners.size, -np.pi / 2)
    at_dst = frames.in_angle[dst] + np.pi / 2
    return _unit(at_src), _unit(at_dst)


def face_frames(frames: SurfaceFrames, edge_index: np.ndarray, corner_of: np.ndarray, twin_of: np.ndarray, vertex_centre: np.ndarray) -> dict:
    """The dual graph's surface data.

    Args:
        edge_index: int64 ``[2, E]``, faces ``f < g``.
        corner_of: int64 ``[E]``, the half-edge (corner) of ``f`` on the shared edge.
        twin_of: int64 ``[E]``, its twin, in ``g``.
        vertex_centre: int64 ``[C]``, the interior vertex of each dual cycle.

    Returns:
        dict with ``transport [E]``, ``edge_angle [E]`` (the direction from ``f``'s centroid to
        ``g``'s, ``g`` unfolded into ``f``'s plane about the shared edge, in ``f``'s frame: the
        dual edge's direction, as the planar graph has it) and ``cycle_curvature [C]`` (the angle
        defects).
    """
    ang_f = frames.face_angle[corner_of]
    ang_g = frames.face_angle[twin_of]
    transport = reduce_quarter(ang_f - ang_g)
    curvature = 2.0 * np.pi - frames.angle_sum[vertex_centre]
    # each triangle's corners in its own frame (corner 0 at 0, edge 0 along the real axis)
    a3 = frames.alpha.reshape(-1, 3)
    l3 = frames.length.reshape(-1, 3)
    corner = np.zeros(a3.shape, dtype=np.complex128)
    corner[:, 1] = l3[:, 0]
    corner[:, 2] = l3[:, 2] * _unit(a3[:, 0])
    corner = corner.reshape(-1)  # [3F]: corner c's position in its triangle's frame
    centroid = corner.reshape(-1, 3).mean(axis=1)  # [F]
    f, g = edge_index
    turn = _unit(ang_f + np.pi - ang_g)  # g's frame -> f's frame
    end_f = corner[3 * f + (corner_of - 3 * f + 1) % 3]  # where f's half-edge ends: g's twin starts there
    unfolded = end_f + turn * (centroid[g] - corner[twin_of])
    direction = np.angle(unfolded - centroid[f])
    return dict(transport=transport, edge_angle=direction, cycle_curvature=curvature)


def dual_boundary_normals(frames: SurfaceFrames, corners: np.ndarray) -> np.ndarray:
    """Outward unit normals (complex) of the boundary half-edges ``corners`` in their triangle's frame."""
    return _unit(frames.face_angle[corners] - np.pi / 2)


def _unit(angle: np.ndarray) -> np.ndarray:
    z = np.empty(angle.shape, dtype=np.complex128)
    z.real, z.imag = np.cos(angle), np.sin(angle)
    return z
