"""Meshing: quality planar triangle meshes of outlines (the shipped models), and refinement.

:func:`generate_mesh` meshes a model of :mod:`fftorch.mesh.outlines` with a target edge length
(:func:`mesh_outline` any polygon with holes): every loop is resampled at about that spacing along
its arc length (sharp corners kept exactly), the polygon with holes is triangulated (boundary
samples plus a hexagonal lattice of interior points, Delaunay, outside and zero-area triangles
dropped, any missing boundary edge recovered by splitting it), the triangulation is remeshed
isotropically by pymeshlab with the boundary kept fixed (a strip of guard triangles outside it
makes it a selection border), and interior vertices are then smoothed with moves that never lower
the minimum angle or fold a triangle. A large triangulation (over :data:`WHOLE_REMESH_MAX_FACES`
triangles) is remeshed and smoothed only in a band along the boundary, its equilateral lattice
interior kept, so the cost grows about linearly with the number of triangles. The result must
pass the one validator, :func:`fftorch.mesh.mesh_from_arrays`, with every input triangle
counter-clockwise, plus the generator's own requirements (the expected boundary loops, boundary
edges that do not even touch, the minimum angle); a failed attempt is retried with another
lattice, and :class:`MeshGenerationError` is raised if no attempt passes, so a folded mesh is
never returned.

``scripts/make_meshes.py`` regenerates the shipped files ``meshes/{name}_{coarse,fine}.obj`` with
:func:`default_mesh` (:data:`DEFAULT_EDGE_LENGTHS`). Everything is deterministic: the same
arguments give bit-identical arrays. :func:`subdivide` refines a mesh by midpoint subdivision.
"""

from __future__ import annotations

import numpy as np

from fftorch.mesh.outlines import DOMAIN_EDGE_LENGTHS, check_shape, join_loop, outline, sharp_corners
from fftorch.mesh.validate import (
    Mesh,
    MeshError,
    boundary_crossings,
    boundary_loops,
    corner_angles,
    mesh_from_arrays,
    signed_areas,
)

__all__ = [
    "RESOLUTIONS",
    "DEFAULT_EDGE_LENGTHS",
    "MIN_ANGLE_DEG",
    "WHOLE_REMESH_MAX_FACES",
    "BAND_WIDTH",
    "MeshGenerationError",
    "generate_mesh",
    "default_mesh",
    "mesh_outline",
    "mesh_stats",
    "subdivide",
]

RESOLUTIONS = ("coarse", "fine")

#: Target edge lengths of the shipped meshes ``meshes/{name}_{resolution}.obj``: "coarse" gives
#: about 1000 vertices, "fine" about 4.5 times as many.
DEFAULT_EDGE_LENGTHS = {
    "ring": {"coarse": 0.055, "fine": 0.025},
    "rocker": {"coarse": 0.057, "fine": 0.0265},
    "duck": {"coarse": 0.058, "fine": 0.0265},
    **DOMAIN_EDGE_LENGTHS,  # gear, plate, annulus030, annulus070 (fftorch.mesh.outlines)
}

#: Default lower bound on every triangle angle of a generated mesh (degrees).
MIN_ANGLE_DEG = 20.0

#: Initial triangulations with up to this many triangles (every shipped mesh, the resolution
#: study's finest) are remeshed and smoothed whole. Larger ones only in the faces with a vertex
#: within :data:`BAND_WIDTH` edge lengths of the boundary: the rest is the Delaunay triangulation
#: of a regular hexagonal lattice, equilateral already, and remeshing it whole would make pymeshlab
#: the bulk of the cost (about 0.1 ms per triangle).
WHOLE_REMESH_MAX_FACES = 60_000
#: Width of that band, in edge lengths.
BAND_WIDTH = 3.0


class MeshGenerationError(ValueError):
    """No valid mesh could be generated. A ValueError, like ``fftorch.mesh.MeshError``. The message
    says which checks failed and whether the outline is narrower than 2 edge lengths anywhere (the
    usual cause: an edge length too coarse for the outline) or nowhere."""


# ----------------------------------------------------------------------------------------------
# Geometry helpers (vectorised)


def _quality(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Triangle quality, float64 [F]: the minimum angle in degrees, negated when the triangle is
    clockwise or degenerate (so that folded triangles rank below every valid one)."""
    q = np.degrees(corner_angles(v, f).min(axis=1))
    return np.where(signed_areas(v, f) > 0, q, -q - 1e-9)


def _inside(points: np.ndarray, loops: list[np.ndarray]) -> np.ndarray:
    """Even-odd point-in-polygon test of points [P, 2] against closed loops, bool [P].

    A point crosses loop edge a -> b when ``min(a_y, b_y) <= y < max(a_y, b_y)`` and it lies left
    of the edge's crossing with its horizontal line. The straddling points of each edge are a range
    of the points sorted by y (a sorted search), so the cost is about (P + crossings) log P rather
    than P times the number of edges."""
    result = np.zeros(len(points), dtype=bool)
    if len(points) == 0:
        return result
    order = np.argsort(points[:, 1], kind="stable")
    ys = points[order, 1]
    for loop in loops:  # a loop over outline loops
        a, b = loop, np.roll(loop, -1, axis=0)
        lo = np.searchsorted(ys, np.minimum(a[:, 1], b[:, 1]), side="left")
        n = np.searchsorted(ys, np.maximum(a[:, 1], b[:, 1]), side="left") - lo  # straddling points
        edge = np.repeat(np.arange(len(a)), n)
        pt = order[np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + lo[edge]]
        ae, be = a[edge], b[edge]
        x_cross = ae[:, 0] + (points[pt, 1] - ae[:, 1]) * (be[:, 0] - ae[:, 0]) / (be[:, 1] - ae[:, 1])
        result ^= (np.bincount(pt[points[pt, 0] < x_cross], minlength=len(points)) % 2).astype(bool)
    return result


def _far_from_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """bool [P]: each point [P, 2] is farther than ``radius`` from every segment a[S]-b[S].

    Only the point-segment pairs that can be that close (the point within ``radius`` plus half
    the longest segment of the segment's midpoint, found by k-d trees) are measured, so the cost
    is about linear in P + S."""
    from scipy.spatial import cKDTree

    ab = b - a
    ab2 = np.maximum((ab * ab).sum(axis=1), 1e-300)
    reach = (radius + 0.5 * float(np.sqrt(ab2.max()))) * (1.0 + 1e-9)  # conservative: never misses a pair
    pairs = cKDTree(points).sparse_distance_matrix(cKDTree(0.5 * (a + b)), reach, output_type="ndarray")
    i, j = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    p = points[i]
    t = np.clip(((p - a[j]) * ab[j]).sum(axis=-1) / ab2[j], 0.0, 1.0)
    d = p - (a[j] + t[:, None] * ab[j])
    far = np.ones(len(points), dtype=bool)
    far[i[np.sqrt((d * d).sum(axis=-1)) <= radius]] = False
    return far


# ----------------------------------------------------------------------------------------------
# Mesh checks


def _check(vertices: np.ndarray, faces: np.ndarray, *, n_loops: int | None = None,
           min_angle_deg: float | None = None) -> dict:
    """Validate a generated mesh and return its statistics (:func:`mesh_stats`).

    Args:
        vertices: float64 ``[V, 2]``.
        faces: int64 ``[F, 3]``, expected counter-clockwise.
        n_loops: expected number of boundary loops (None: not checked).
        min_angle_deg: lower bound on every triangle angle (None: not checked).

    Checks: :func:`fftorch.mesh.mesh_from_arrays` (shapes, indices, unreferenced vertices,
    degenerate triangles, manifold edges and vertices, an embedding, one component), then what a
    generated mesh must also satisfy: every triangle counter-clockwise as given, the boundary loop
    count, no two boundary edges that touch (not only cross), and the minimum angle.

    Raises:
        MeshGenerationError: a check failed (the message names it).
    """
    v, f = vertices, faces
    if v.ndim != 2 or v.shape[1] != 2 or f.ndim != 2 or f.shape[1] != 3:
        raise MeshGenerationError(f"bad array shapes: vertices {v.shape}, faces {f.shape}")
    try:
        mesh = mesh_from_arrays(v, f, source="generated mesh")
    except MeshError as exc:
        raise MeshGenerationError(str(exc)) from None
    if mesh.flipped.any():
        raise MeshGenerationError(f"{int(mesh.flipped.sum())} folded triangles (clockwise)")
    bedges, bloop = boundary_loops(f, len(v))
    n_found = int(bloop.max()) + 1 if len(bloop) else 0
    if n_loops is not None and n_found != n_loops:
        raise MeshGenerationError(f"{n_found} boundary loops, expected {n_loops}")
    touching = boundary_crossings(v, bedges[:, 0], bedges[:, 1], touching=True)
    if touching:
        raise MeshGenerationError(f"{touching} pairs of boundary edges touch or cross")
    stats = _stats(v, f, corner_angles(v, f), n_found)
    if min_angle_deg is not None and stats["min_angle_deg"] < min_angle_deg:
        raise MeshGenerationError(f"minimum angle {stats['min_angle_deg']:.2f} deg < {min_angle_deg} deg")
    return stats


def _stats(v: np.ndarray, f: np.ndarray, angles: np.ndarray, n_loops: int) -> dict:
    e = np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=-1)
    deg = np.degrees(angles)
    return {
        "n_vertices": int(len(v)),
        "n_faces": int(len(f)),
        "n_boundary_loops": int(n_loops),
        "min_angle_deg": float(deg.min()),
        "max_angle_deg": float(deg.max()),
        "mean_edge_length": float(e.mean()),
        "min_edge_length": float(e.min()),
        "max_edge_length": float(e.max()),
    }


def mesh_stats(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """Statistics of a valid mesh (float64 ``[V, 2]``, int64 ``[F, 3]``): ``n_vertices``, ``n_faces``,
    ``n_boundary_loops``, ``min_angle_deg``, ``max_angle_deg`` and mean/min/max edge length.

    Raises:
        MeshGenerationError: the mesh fails the checks of :func:`generate_mesh`.
    """
    return _check(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64))


# ----------------------------------------------------------------------------------------------
# Meshing


class _Loop:
    """A closed outline loop with an arc-length parametrisation and its boundary samples."""

    def __init__(self, points: np.ndarray, edge_length: float):
        self.points = points
        closed = np.concatenate([points, points[:1]])
        self.s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]  # [n+1]
        self.length = float(self.s[-1])
        self._closed = closed
        corners = sharp_corners(points)
        self.corner_t = self.s[corners] if len(corners) else np.zeros(1)
        self.corner_xy = points[corners] if len(corners) else points[:1]
        # Uniform samples on each corner-to-corner piece (whole loop when smooth), >= 8 per loop.
        ends = np.r_[self.corner_t, self.corner_t[0] + self.length]
        spans = np.diff(ends)
        counts = np.maximum(1, np.rint(spans / edge_length)).astype(np.int64)
        if counts.sum() < 8:
            counts = np.maximum(1, np.rint(spans / (self.length / 8))).astype(np.int64)
        piece = np.repeat(np.arange(len(spans)), counts)
        k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        self.t = ends[piece] + spans[piece] * k / counts[piece]  # increasing, in [t0, t0 + L)
        self.is_corner = k == 0

    def xy(self) -> np.ndarray:
        """Sample positions [m, 2]: exact outline vertices at corners, interpolated elsewhere."""
        t = np.mod(self.t, self.length)
        xy = np.stack([np.interp(t, self.s, self._closed[:, 0]), np.interp(t, self.s, self._closed[:, 1])], axis=1)
        xy[self.is_corner] = self.corner_xy[np.cumsum(self.is_corner)[self.is_corner] - 1]
        return xy

    def split(self, local_edges: np.ndarray) -> None:
        """Insert a sample at mid arc length of each sample edge i -> i+1 listed in ``local_edges``."""
        t_next = np.r_[self.t[1:], self.t[0] + self.length]
        new_t = 0.5 * (self.t[local_edges] + t_next[local_edges])
        order = np.argsort(np.r_[self.t, new_t], kind="stable")
        self.t = np.r_[self.t, new_t][order]
        self.is_corner = np.r_[self.is_corner, np.zeros(len(new_t), dtype=bool)][order]


def _boundary(loops: list[_Loop]) -> tuple[np.ndarray, np.ndarray]:
    """Boundary samples of all loops, concatenated: points [B, 2] and edges int64 [B, 2]
    (sample i -> the next sample of its loop)."""
    pts = [lp.xy() for lp in loops]
    sizes = np.array([len(p) for p in pts])
    start = np.r_[0, np.cumsum(sizes)[:-1]]
    which = np.repeat(np.arange(len(loops)), sizes)
    idx = np.arange(sizes.sum())
    nxt = np.where(idx + 1 == (start + sizes)[which], start[which], idx + 1)
    return np.concatenate(pts), np.stack([idx, nxt], axis=1)


def _initial_triangulation(loops: list[_Loop], h: float, rng: np.random.Generator):
    """Triangulate the sampled polygon with holes: boundary samples plus a hexagonal lattice of
    interior points at spacing ``h`` (kept ``0.8 h`` away from the boundary), Delaunay, triangles
    outside dropped. Boundary edges missing from the Delaunay triangulation are split and the
    triangulation redone. Returns (vertices [V, 2], faces int64 [F, 3] CCW, number of boundary
    samples B: vertices[:B] are the samples)."""
    from scipy.spatial import Delaunay

    # Lattice rotated and shifted at random (seeded), clipped to the polygon.
    angle = rng.uniform(0, np.pi / 3)
    shift = rng.uniform(0, 1, size=2) * [h, h * np.sqrt(3) / 2]
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    pts0, _ = _boundary(loops)
    scale = float(np.linalg.norm(pts0.max(axis=0) - pts0.min(axis=0)))
    center = 0.5 * (pts0.min(axis=0) + pts0.max(axis=0))
    radius = 0.5 * np.linalg.norm(pts0.max(axis=0) - pts0.min(axis=0)) + 2 * h
    rows = np.arange(-np.ceil(radius / (h * np.sqrt(3) / 2)), np.ceil(radius / (h * np.sqrt(3) / 2)) + 1)
    cols = np.arange(-np.ceil(radius / h) - 1, np.ceil(radius / h) + 2)
    jj, ii = np.meshgrid(cols, rows)
    lattice = np.stack([(jj + 0.5 * (ii % 2)) * h, ii * h * np.sqrt(3) / 2], axis=-1).reshape(-1, 2) + shift
    lattice = lattice @ rot.T + center
    # Points farther than h outside the samples' bounding box are outside the polygon: drop them
    # before the point-in-polygon test (the lattice covers a square about the bounding circle).
    lattice = lattice[((lattice >= pts0.min(axis=0) - h) & (lattice <= pts0.max(axis=0) + h)).all(axis=1)]

    for _ in range(8):
        pts, edges = _boundary(loops)
        polygon = [pts[idx] for idx in _loop_indices(loops)]
        interior = lattice[_inside(lattice, polygon)]
        interior = interior[_far_from_segments(interior, pts[edges[:, 0]], pts[edges[:, 1]], 0.8 * h)]
        verts = np.concatenate([pts, interior])
        tri = Delaunay(verts).simplices.astype(np.int64)
        tri = tri[_inside(verts[tri].mean(axis=1), polygon)]
        # Three collinear boundary samples (an outline segment longer than 2 h) can make a Delaunay
        # sliver whose centroid is on the boundary, so the test above may keep it: such a
        # (near) zero-area triangle is never part of the polygon.
        area = signed_areas(verts, tri)
        keep = np.abs(area) > 1e-9 * h * scale
        tri, area = tri[keep], area[keep]
        flip = area < 0
        tri[flip] = tri[flip][:, [0, 2, 1]]
        nv = len(verts)
        nxt = np.roll(tri, -1, axis=1)
        tri_keys = np.sort((np.minimum(tri, nxt) * nv + np.maximum(tri, nxt)).reshape(-1))
        wanted = np.minimum(edges[:, 0], edges[:, 1]) * nv + np.maximum(edges[:, 0], edges[:, 1])
        present = tri_keys[np.minimum(np.searchsorted(tri_keys, wanted), len(tri_keys) - 1)] == wanted
        if present.all():
            return verts, tri, len(pts)
        start = 0
        for lp in loops:  # split the missing edges of each loop (a loop over outline loops)
            m = len(lp.t)
            missing = np.flatnonzero(~present[start:start + m])
            if len(missing):
                lp.split(missing)
            start += m
    raise MeshGenerationError("could not recover the boundary edges in the initial triangulation")


def _loop_indices(loops: list[_Loop]) -> list[np.ndarray]:
    """Index arrays selecting each loop's samples (in order) from the concatenated samples."""
    sizes = np.array([len(lp.t) for lp in loops])
    start = np.r_[0, np.cumsum(sizes)[:-1]]
    return [np.arange(s, s + n) for s, n in zip(start, sizes)]


def _guard_strip(vertices: np.ndarray, faces: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Append a strip of "guard" triangles just outside the boundary: one guard vertex per boundary
    vertex, offset by ``width`` along the outward vertex normal, and two triangles per boundary
    edge. Remeshing only the original faces then keeps the boundary (now a selection border)
    exactly. Returns (vertices [V + B, 2], faces int64 [F + 2B, 3]); the originals come first."""
    bedges, _ = boundary_loops(faces, len(vertices))
    a, b = bedges[:, 0], bedges[:, 1]  # boundary half-edges a -> b, interior on the left
    d = vertices[b] - vertices[a]
    out = np.stack([d[:, 1], -d[:, 0]], axis=1) / np.linalg.norm(d, axis=1)[:, None]  # right normal
    normal = np.zeros_like(vertices)
    np.add.at(normal, a, out)
    np.add.at(normal, b, out)
    norm = np.linalg.norm(normal[a], axis=1)
    direction = np.where(norm[:, None] > 1e-6, normal[a] / np.maximum(norm, 1e-300)[:, None], out)  # cusp: edge normal
    guard = np.full(len(vertices), -1)
    guard[a] = len(vertices) + np.arange(len(a))  # each boundary vertex starts one boundary edge
    strip = np.concatenate([np.stack([a, guard[a], guard[b]], axis=1), np.stack([a, guard[b], b], axis=1)])
    return np.concatenate([vertices, vertices[a] + width * direction]), np.concatenate([faces, strip])


def _remesh(vertices: np.ndarray, faces: np.ndarray, h: float, iterations: int,
            band: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Isotropic remeshing by pymeshlab (``meshing_isotropic_explicit_remeshing``) with absolute
    target edge length ``h``, boundary kept: a guard strip (:func:`_guard_strip`) is added and only
    the original faces are selected and remeshed, then the guard is dropped, and z too.

    With ``band`` (bool [F]) only those faces are remeshed: pymeshlab gets them, the faces sharing
    a vertex with them (kept, so the band's inner border is a selection border too) and the guard,
    and the faces outside the band are kept unchanged; the band's border vertices must come back
    exactly where they were.

    Every filter parameter is passed explicitly: pymeshlab remembers the last values used in the
    process, so relying on a default would make the result depend on earlier calls.

    Returns float64 [V, 2] (unreferenced vertices removed), int64 [F, 3] and the number of leading
    faces that pymeshlab made (all of them without ``band``; the kept faces follow).
    """
    import pymeshlab

    absolute = getattr(pymeshlab, "PureValue", None) or getattr(pymeshlab, "AbsoluteValue")
    percentage = getattr(pymeshlab, "PercentageValue", None) or getattr(pymeshlab, "Percentage")
    gv, gf = _guard_strip(vertices, faces, 0.3 * h)
    if band is None:
        sub_ids, sub_faces, n_selected = None, gf, len(faces)
    else:
        touched = np.zeros(len(gv), dtype=bool)
        touched[faces[band].reshape(-1)] = True
        around = touched[gf].any(axis=1) & ~np.r_[band, np.zeros(len(gf) - len(faces), dtype=bool)]
        sub_ids, local = np.unique(np.concatenate([gf[:len(faces)][band], gf[around]]), return_inverse=True)
        sub_faces, n_selected, gv = local.reshape(-1, 3), int(band.sum()), gv[sub_ids]
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.c_[gv, np.zeros(len(gv))], face_matrix=sub_faces.astype(np.int32)))
    ms.compute_selection_by_condition_per_face(condselect=f"fi < {n_selected}")
    ms.meshing_isotropic_explicit_remeshing(
        iterations=int(iterations), adaptive=False, selectedonly=True, targetlen=absolute(float(h)),
        featuredeg=30.0, checksurfdist=True, maxsurfdist=percentage(1.0), splitflag=True,
        collapseflag=True, swapflag=True, smoothflag=True, reprojectflag=True)
    m = ms.current_mesh()
    v = np.asarray(m.vertex_matrix(), dtype=np.float64)
    f_all = np.asarray(m.face_matrix(), dtype=np.int64)
    selected = np.asarray(m.face_selection_array(), dtype=bool)
    f = f_all[selected]
    n_made = len(f)
    if n_made == 0:
        raise MeshGenerationError("pymeshlab returned no triangles")
    if np.abs(v[:, 2]).max() > 1e-9 * max(1.0, np.abs(v[:, :2]).max()):
        raise MeshGenerationError("pymeshlab moved vertices out of the plane")
    if sub_ids is not None:  # back to the ids of `vertices`, new vertices after them
        from scipy.spatial import cKDTree

        dist, nearest = cKDTree(gv).query(v[:, :2])
        kept = dist == 0  # an input vertex, where it was
        old_id = sub_ids[nearest]
        fixed = np.zeros(len(v), dtype=bool)
        fixed[f_all[~selected].reshape(-1)] = True
        if (fixed & ~kept).any():
            raise MeshGenerationError("remeshing moved vertices where the remeshed band meets the kept faces")
        if (kept[f] & (old_id[f] >= len(vertices))).any():
            raise MeshGenerationError("remeshing changed the boundary (a remeshed triangle uses a guard vertex)")
        new_id = np.where(kept, old_id, len(vertices) + np.cumsum(~kept) - 1)
        v = np.concatenate([vertices, v[~kept, :2]])
        f = np.concatenate([new_id[f], faces[~band]])
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return np.ascontiguousarray(v[used, :2]), remap[f], n_made


def _snap_boundary(vertices: np.ndarray, faces: np.ndarray, samples: np.ndarray, sample_edges: np.ndarray):
    """Snap the remeshed boundary back onto the boundary samples (bit-exact) and verify that the
    boundary edges are exactly the sample edges. Returns (vertices, is_boundary bool [V])."""
    from scipy.spatial import cKDTree

    bedges, _ = boundary_loops(faces, len(vertices))
    bverts = np.unique(bedges)
    dist, nearest = cKDTree(samples).query(vertices[bverts])
    scale = float(np.linalg.norm(samples.max(axis=0) - samples.min(axis=0)))
    if len(bverts) != len(samples) or (dist > 1e-9 * scale).any() or len(np.unique(nearest)) != len(samples):
        raise MeshGenerationError("remeshing changed the boundary (boundary vertices off the outline samples)")
    to_sample = np.full(len(vertices), -1)
    to_sample[bverts] = nearest
    ns = len(samples)
    got, want = to_sample[bedges], sample_edges  # compared undirected: loops may run either way
    got = np.sort(got.min(axis=1) * ns + got.max(axis=1))
    want = np.sort(want.min(axis=1) * ns + want.max(axis=1))
    if not np.array_equal(got, want):
        raise MeshGenerationError("remeshing changed the boundary edges")
    v = vertices.copy()
    v[bverts] = samples[nearest]
    is_boundary = np.zeros(len(v), dtype=bool)
    is_boundary[bverts] = True
    return v, is_boundary


def _smooth(vertices: np.ndarray, faces: np.ndarray, movable: np.ndarray, *, iterations: int = 10,
            relax: float = 0.5, good_deg: float = 35.0) -> np.ndarray:
    """Laplacian smoothing of the movable vertices (bool [V]) that never lowers the mesh quality.

    Each sweep moves every movable vertex ``relax`` of the way to the mean of its neighbours, then
    reverts the move of every vertex whose worst incident triangle (:func:`_quality`, so folded
    triangles count as worst) got worse than before and than ``good_deg``, repeating until no
    moved vertex is reverted. Hence no fold is created, the minimum angle never drops (unless it
    is above ``good_deg``), and folded triangles get unfolded when moving their vertices helps.
    Returns vertices [V, 2].
    """
    from scipy.sparse import coo_matrix

    nv = len(vertices)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv))
    adj = ((adj + adj.T) > 0).astype(np.float64).tocsr()
    degree = np.asarray(adj.sum(axis=1)).ravel()
    corner_vertex = faces.reshape(-1)

    def worst_incident(q: np.ndarray) -> np.ndarray:  # min quality of the triangles at each vertex
        out = np.full(nv, np.inf)
        np.minimum.at(out, corner_vertex, np.repeat(q, 3))
        return out

    v = vertices.copy()
    floor = np.minimum(worst_incident(_quality(v, faces)), good_deg)
    for _ in range(iterations):
        moved = movable.copy()
        trial = v.copy()
        mean = adj @ v
        np.divide(mean, degree[:, None], out=mean, where=degree[:, None] > 0)  # vertices of no face: 0
        trial[moved] += relax * (mean - v)[moved]
        while True:
            worst = worst_incident(_quality(trial, faces))
            revert = moved & (worst < floor)
            if not revert.any():
                break
            trial[revert] = v[revert]
            moved &= ~revert
        if not moved.any():
            break
        v = trial
        floor = np.minimum(worst, good_deg)
    return v


def _narrowest_gap(loops: list[_Loop], h: float) -> float | None:
    """Width of the narrowest part of the sampled outline when it is below ``2 h``, else None.

    Two boundary samples closer than ``2 h`` face each other across a narrow part (of the domain
    or of a gap outside it) when they lie on different loops, or on one loop more than 1.5 times
    their distance apart along it (a neck, a slot, a notch, a small hole) with other than exactly
    one sharp corner between them: the sides of one sharp corner come close near it at every edge
    length. The smallest distance of such a pair is returned."""
    from scipy.spatial import cKDTree

    pts, _ = _boundary(loops)
    sizes = [len(lp.t) for lp in loops]
    loop_of = np.repeat(np.arange(len(loops)), sizes)
    length = np.array([lp.length for lp in loops])
    offset = np.r_[0.0, np.cumsum(length)[:-1]]
    t = np.concatenate([np.mod(lp.t, lp.length) for lp in loops]) + offset[loop_of]  # along all loops
    n_corners = np.array([len(sharp_corners(lp.points)) for lp in loops])  # a loop over outline loops
    corners = np.concatenate([np.sort(np.mod(lp.corner_t, lp.length)) + o if k else np.zeros(0)
                              for lp, o, k in zip(loops, offset, n_corners)])  # along all loops
    pairs = cKDTree(pts).query_pairs(2.0 * h, output_type="ndarray")
    if len(pairs) == 0:
        return None
    i, j = pairs[:, 0], pairs[:, 1]
    dist = np.linalg.norm(pts[i] - pts[j], axis=1)
    x, y = np.minimum(t[i], t[j]), np.maximum(t[i], t[j])
    span, loop_len = y - x, length[loop_of[i]]
    between = np.searchsorted(corners, y, side="left") - np.searchsorted(corners, x, side="right")
    at_ends = np.isin(x, corners).astype(int) + np.isin(y, corners)
    other = n_corners[loop_of[i]] - between - at_ends  # corners strictly inside the other way round
    shorter = span <= loop_len - span
    along = np.where(shorter, span, loop_len - span)
    corners_on_way = np.where(shorter, between, other)
    facing = (loop_of[i] != loop_of[j]) | ((along > 1.5 * dist) & (corners_on_way != 1))
    return float(dist[facing].min()) if facing.any() else None


def mesh_outline(loops: list[np.ndarray], edge_length: float, *, iterations: int = 10, seed: int = 0,
                 max_attempts: int = 4, min_angle_deg: float = MIN_ANGLE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Quality triangle mesh of a polygon with holes (see :func:`generate_mesh`).

    Args:
        loops: closed loops, float64 ``[n, 2]`` each: the outer boundary first, then the holes
            (any orientation; loops must be simple, disjoint, holes inside the outer loop).
        edge_length: target edge length (absolute units).
        iterations: pymeshlab isotropic remeshing iterations.
        seed: seed of the interior lattice placement; attempt ``k`` uses ``(seed, k)``.
        max_attempts: number of attempts (different lattices) before giving up.
        min_angle_deg: every triangle angle must be at least this (degrees).

    Returns:
        ``(vertices, faces)``: float64 ``[V, 2]`` and int64 ``[F, 3]`` counter-clockwise.

    Raises:
        ValueError: bad arguments.
        MeshGenerationError: no attempt produced a valid mesh (reasons listed).
    """
    h = float(edge_length)
    if not np.isfinite(h) or h <= 0:
        raise ValueError(f"edge_length must be a positive number, got {edge_length!r}")
    loops = [np.asarray(lp, dtype=np.float64) for lp in loops]
    if not loops or any(lp.ndim != 2 or lp.shape[1] != 2 for lp in loops):
        raise ValueError("loops must be a non-empty list of [n, 2] arrays")
    loops = [join_loop([lp]) for lp in loops]  # drop repeated points (a repeated closing point too)
    if any(len(lp) < 3 for lp in loops) or not all(np.isfinite(lp).all() for lp in loops):
        raise ValueError("each loop needs at least 3 distinct finite points")
    scale = float(np.linalg.norm(loops[0].max(axis=0) - loops[0].min(axis=0)))
    if h > 0.25 * scale:
        raise ValueError(f"edge_length {h} is too large for an outline of size {scale:.3g}")
    reasons = []
    for attempt in range(max_attempts):
        rng = np.random.default_rng([int(seed), attempt])
        try:
            sampled = [_Loop(lp, h) for lp in loops]
            v0, f0, n_samples = _initial_triangulation(sampled, h, rng)
            samples = v0[:n_samples]
            sample_edges = _boundary(sampled)[1]
            band = None
            if len(f0) > WHOLE_REMESH_MAX_FACES:  # remesh (and smooth) along the boundary only
                from scipy.spatial import cKDTree

                band = (cKDTree(samples).query(v0)[0][f0] < BAND_WIDTH * h).any(axis=1)
            v, f, n_made = _remesh(v0, f0, h, iterations + 5 * attempt, band)
            v, is_boundary = _snap_boundary(v, f, samples, sample_edges)
            if band is None:
                v = _smooth(v, f, ~is_boundary)
            else:
                movable = np.zeros(len(v), dtype=bool)
                movable[f[:n_made].reshape(-1)] = True
                movable &= ~is_boundary
                v = _smooth(v, f[movable[f].any(axis=1)], movable)
            _check(v, f, n_loops=len(loops), min_angle_deg=min_angle_deg)
            return v, f
        except MeshGenerationError as exc:
            reasons.append(f"attempt {attempt}: {exc}")
    gap = _narrowest_gap([_Loop(lp, h) for lp in loops], h)
    advice = (f"the outline is only {gap:.3g} wide in places, less than 2 edge lengths: an edge_length "
              f"below {gap / 2:.3g} puts 2 edges across it" if gap is not None else
              "the outline is nowhere narrower than 2 edge lengths, so the edge length is not too coarse "
              "for it; another seed may succeed")
    raise MeshGenerationError(f"could not mesh the outline with edge length {h} ({'; '.join(reasons)}); {advice}")


def generate_mesh(name: str, edge_length: float, *, iterations: int = 10, seed: int = 0,
                  max_attempts: int = 4, min_angle_deg: float = MIN_ANGLE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Quality triangle mesh of a model (:func:`fftorch.mesh.outline`) with about the given edge length.

    Every outline loop is resampled at about ``edge_length`` along its arc length, keeping its
    sharp corners (:func:`sharp_corners`) exactly; the polygon with holes is triangulated and then
    remeshed isotropically by pymeshlab (``meshing_isotropic_explicit_remeshing``, absolute target
    length) with the boundary kept, and interior vertices are smoothed without lowering triangle
    quality (beyond :data:`WHOLE_REMESH_MAX_FACES` triangles only along the boundary). The result
    is checked; a failed attempt is retried with another interior lattice.

    Args:
        name: one of :data:`fftorch.mesh.SHAPES` or :data:`fftorch.mesh.EXTRA_SHAPES`.
        edge_length: target edge length (model units; the ring has outer radius 1).
        iterations: pymeshlab remeshing iterations (attempt ``k`` uses ``iterations + 5 k``).
        seed: seed of the interior lattice placement; same arguments give identical output.
        max_attempts: attempts before giving up.
        min_angle_deg: every triangle angle must be at least this (degrees).

    Returns:
        ``(vertices, faces)``: float64 ``[V, 2]`` and int64 ``[F, 3]``. Triangles are
        counter-clockwise and non-degenerate; the mesh is a manifold embedding, one component,
        every vertex referenced, ``len(outline(name))`` boundary loops whose vertices lie on the
        outline polylines, every sharp corner of the outline a vertex (bit-exact).

    Raises:
        ValueError: unknown name or bad edge length.
        MeshGenerationError: no valid mesh could be produced.
    """
    return mesh_outline(outline(name), edge_length, iterations=iterations, seed=seed,
                        max_attempts=max_attempts, min_angle_deg=min_angle_deg)


def default_mesh(name: str, resolution: str) -> tuple[np.ndarray, np.ndarray]:
    """The mesh shipped as ``meshes/{name}_{resolution}.obj``: :func:`generate_mesh` with
    :data:`DEFAULT_EDGE_LENGTHS` ``[name][resolution]`` and default options.

    Returns float64 ``[V, 2]`` vertices and int64 ``[F, 3]`` faces.

    Raises:
        ValueError: unknown name or resolution (the message lists the valid ones).
    """
    check_shape(name)
    if resolution not in RESOLUTIONS:
        raise ValueError(f"unknown resolution {resolution!r}; valid resolutions: {', '.join(RESOLUTIONS)}")
    return generate_mesh(name, DEFAULT_EDGE_LENGTHS[name][resolution])


# ----------------------------------------------------------------------------------------------
# Refinement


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
