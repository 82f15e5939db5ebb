"""Shipped model outlines and their quality planar triangle meshes.

Three planar models are defined here as code (line segments and circular arcs, plus one
cubic spline), with no external data:

* ``ring``: an annulus, outer radius 1, inner radius 0.5, centred at the origin.
* ``rocker``: a rocker-arm-like part about 3.5 units long: a hub lobe and an end lobe joined by a
  tapered arm, a big hub hole and a smaller end hole, a rectangular tab, a rectangular notch and
  a pointed tooth (all with sharp corners).
* ``duck``: a duck silhouette (body, tail, head, pointed beak) with a small round eye hole.

:func:`outline` returns the outline of a model as a list of closed loops (float64 ``[n, 2]``
arrays, the last point not repeated): the first loop is the outer boundary, counter-clockwise;
the others are holes, clockwise. Arcs are sampled finely (1 degree steps), so the polylines are
the outlines: a vertex whose turning angle exceeds :data:`CORNER_ANGLE_DEG` is a sharp corner
(:func:`sharp_corners`), the rest is a smooth curve.

:func:`generate_mesh` meshes a model with a target edge length: every loop is resampled at about
that spacing along its arc length (sharp corners kept exactly), the polygon with holes is
triangulated (boundary samples plus a hexagonal lattice of interior points, Delaunay, outside
triangles dropped, any missing boundary edge recovered by splitting it), the triangulation is
remeshed isotropically by pymeshlab with the boundary kept fixed (a strip of guard triangles
outside it makes it a selection border), and interior vertices are then smoothed with moves that
never lower the minimum angle or fold a triangle. The result is checked (positive
triangle areas, manifold, one component, an embedding, the expected boundary loops, minimum
angle); a failed attempt is retried with another lattice, and :class:`MeshGenerationError` is
raised if no attempt passes, so a folded mesh is never returned.

:func:`write_obj` writes a mesh as a minimal OBJ file; ``scripts/make_meshes.py`` regenerates the
shipped files ``meshes/{name}_{coarse,fine}.obj`` with :data:`DEFAULT_EDGE_LENGTHS`.
Everything is deterministic: the same arguments give bit-identical arrays.
"""

from __future__ import annotations

import os

import numpy as np

from fftorch._io import atomic_text

__all__ = [
    "SHAPES",
    "EXTRA_SHAPES",
    "RESOLUTIONS",
    "DEFAULT_EDGE_LENGTHS",
    "CORNER_ANGLE_DEG",
    "MIN_ANGLE_DEG",
    "MeshGenerationError",
    "outline",
    "sharp_corners",
    "generate_mesh",
    "default_mesh",
    "mesh_outline",
    "mesh_stats",
    "write_obj",
]

SHAPES = ("ring", "rocker", "duck")
#: Shapes that are not shipped in ``meshes/`` but can be generated (the resolution study's disk).
EXTRA_SHAPES = ("disk",)
RESOLUTIONS = ("coarse", "fine")

#: Target edge lengths of the shipped meshes ``meshes/{name}_{resolution}.obj``: "coarse" gives
#: about 1000 vertices, "fine" about 4.5 times as many.
DEFAULT_EDGE_LENGTHS = {
    "ring": {"coarse": 0.055, "fine": 0.025},
    "rocker": {"coarse": 0.057, "fine": 0.0265},
    "duck": {"coarse": 0.058, "fine": 0.0265},
}

#: An outline vertex whose polyline turns by more than this (degrees) is a sharp corner.
CORNER_ANGLE_DEG = 20.0
#: Default lower bound on every triangle angle of a generated mesh (degrees).
MIN_ANGLE_DEG = 20.0

_ARC_STEP = np.deg2rad(1.0)  # angular sampling of circular arcs in the outlines


class MeshGenerationError(ValueError):
    """No valid mesh could be generated (the message says which checks failed). A ValueError, like
    ``fftorch.mesh.MeshError``: the usual cause is an edge length too coarse for the outline."""


# ----------------------------------------------------------------------------------------------
# Outlines
# ----------------------------------------------------------------------------------------------


def _arc(center, radius: float, a0: float, a1: float) -> np.ndarray:
    """Points of a circular arc from angle ``a0`` to ``a1`` (radians, both ends), float64 [n, 2]."""
    n = max(2, int(np.ceil(abs(a1 - a0) / _ARC_STEP)) + 1)
    t = np.linspace(a0, a1, n)
    return np.stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)], axis=1)


def _circle(center, radius: float, ccw: bool) -> np.ndarray:
    """A full circle as a closed loop (no repeated point), starting at angle 0, float64 [n, 2]."""
    n = int(np.ceil(2 * np.pi / _ARC_STEP))
    t = np.arange(n) * (2 * np.pi / n) * (1.0 if ccw else -1.0)
    return np.stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)], axis=1)


def _join(pieces) -> np.ndarray:
    """Concatenate polyline pieces into one closed loop, dropping repeated points."""
    pts = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in pieces])
    keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-12]
    pts = pts[keep]
    if np.linalg.norm(pts[0] - pts[-1]) <= 1e-12:
        pts = pts[:-1]
    return np.ascontiguousarray(pts)


def _ring() -> list[np.ndarray]:
    return [_circle((0.0, 0.0), 1.0, ccw=True), _circle((0.0, 0.0), 0.5, ccw=False)]


def _disk() -> list[np.ndarray]:
    return [_circle((0.0, 0.0), 1.0, ccw=True)]


def _rocker() -> list[np.ndarray]:
    hub, r_hub = np.array([0.0, 0.0]), 0.6  # hub lobe
    end, r_end = np.array([2.2, 0.0]), 0.32  # end lobe
    # External tangents of the two lobes: unit normals (cos phi, +-sin phi).
    phi = np.arccos((r_hub - r_end) / (end[0] - hub[0]))
    n_up, n_lo = np.array([np.cos(phi), np.sin(phi)]), np.array([np.cos(phi), -np.sin(phi)])
    hub_up, end_up = hub + r_hub * n_up, end + r_end * n_up
    hub_lo, end_lo = hub + r_hub * n_lo, end + r_end * n_lo

    # Upper edge, traversed from the end lobe to the hub, with a rectangular notch in its middle.
    u = (hub_up - end_up) / np.linalg.norm(hub_up - end_up)
    inward = np.array([-u[1], u[0]])  # left of the travel direction: into the part
    mid = 0.5 * (hub_up + end_up)
    width, depth = 0.26, 0.13
    notch = [mid - 0.5 * width * u, mid - 0.5 * width * u + depth * inward,
             mid + 0.5 * width * u + depth * inward, mid + 0.5 * width * u]

    # Rectangular tab on the far side of the hub.
    tab_y, tab_x = 0.2, -0.95
    a_tab = np.arctan2(tab_y, -np.sqrt(r_hub**2 - tab_y**2))  # where the tab meets the hub lobe

    # Lower edge, traversed from the hub to the end lobe, with a pointed tooth.
    v = (end_lo - hub_lo) / np.linalg.norm(end_lo - hub_lo)
    outward = np.array([v[1], -v[0]])
    length = np.linalg.norm(end_lo - hub_lo)
    tooth = [hub_lo + 0.42 * length * v, hub_lo + 0.45 * length * v + 0.24 * outward,
             hub_lo + 0.56 * length * v]

    outer = _join([
        _arc(end, r_end, -phi, phi),
        [end_up], notch, [hub_up],
        _arc(hub, r_hub, phi, a_tab),
        [[tab_x, tab_y], [tab_x, -tab_y]],
        _arc(hub, r_hub, 2 * np.pi - a_tab, 2 * np.pi - phi),
        [hub_lo], tooth, [end_lo],
    ])
    return [outer, _circle(hub, 0.3, ccw=False), _circle(end, 0.14, ccw=False)]


# Duck control points, counter-clockwise from the beak tip (the only sharp corner).
_DUCK_POINTS = np.array([
    [1.62, 0.93],  # beak tip
    [1.38, 1.03], [1.22, 1.22], [0.98, 1.36], [0.74, 1.26],  # upper beak, forehead, crown
    [0.64, 1.02], [0.58, 0.74], [0.25, 0.62], [-0.35, 0.58],  # nape, back
    [-0.85, 0.68], [-1.22, 0.92], [-1.18, 0.55],  # tail
    [-1.02, 0.12], [-0.65, -0.32], [0.0, -0.5], [0.62, -0.4], [1.05, -0.08],  # belly
    [1.12, 0.32], [0.98, 0.62], [1.14, 0.8], [1.38, 0.86],  # breast, throat, chin, lower beak
    [1.62, 0.93],  # back to the beak tip
])


def _duck() -> list[np.ndarray]:
    from scipy.interpolate import CubicSpline

    p = _DUCK_POINTS
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
    spline = CubicSpline(s, p, bc_type="not-a-knot")  # not periodic: a corner at the beak tip
    outer = spline(np.linspace(0.0, s[-1], 721)[:-1])
    outer[0] = p[0]
    return [np.ascontiguousarray(outer), _circle((1.0, 1.1), 0.065, ccw=False)]


_BUILDERS = {"ring": _ring, "rocker": _rocker, "duck": _duck, "disk": _disk}


def _validate_name(name: str) -> str:
    if name not in _BUILDERS:
        raise ValueError(f"unknown shape {name!r}; valid names: {', '.join(SHAPES + EXTRA_SHAPES)}")
    return name


def outline(name: str) -> list[np.ndarray]:
    """Outline of a shipped model.

    Args:
        name: one of :data:`SHAPES`.

    Returns:
        Closed loops, each a float64 ``[n, 2]`` array (last point not repeated): the outer
        boundary first (counter-clockwise), then the holes (clockwise). Fresh arrays each call.

    Raises:
        ValueError: unknown name (the message lists the valid names).
    """
    return [lp.copy() for lp in _BUILDERS[_validate_name(name)]()]


def _turning_angles(loop: np.ndarray) -> np.ndarray:
    """Absolute turning angle (radians) at each vertex of a closed polyline, float64 [n]."""
    a = loop - np.roll(loop, 1, axis=0)
    b = np.roll(loop, -1, axis=0) - loop
    return np.abs(np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], (a * b).sum(axis=1)))


def sharp_corners(loop: np.ndarray, angle_deg: float = CORNER_ANGLE_DEG) -> np.ndarray:
    """Indices (int64 ``[k]``, increasing) of the vertices of a closed loop ``[n, 2]`` where the
    polyline turns by more than ``angle_deg`` degrees. Meshes keep these vertices exactly."""
    return np.flatnonzero(_turning_angles(np.asarray(loop, dtype=np.float64)) > np.deg2rad(angle_deg))


# ----------------------------------------------------------------------------------------------
# Geometry helpers (vectorised)
# ----------------------------------------------------------------------------------------------


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _signed_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Signed triangle areas, float64 [F] (positive when counter-clockwise)."""
    return 0.5 * _cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def _corner_angles(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Unsigned angle at each triangle corner (radians), float64 [F, 3]."""
    p = v[f]  # [F, 3, 2]
    e1 = np.roll(p, -1, axis=1) - p
    e2 = np.roll(p, 1, axis=1) - p
    return np.arctan2(np.abs(_cross(e1, e2)), (e1 * e2).sum(axis=-1))


def _quality(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Triangle quality, float64 [F]: the minimum angle in degrees, negated when the triangle is
    clockwise or degenerate (so that folded triangles rank below every valid one)."""
    q = np.degrees(_corner_angles(v, f).min(axis=1))
    return np.where(_signed_areas(v, f) > 0, q, -q - 1e-9)


def _inside(points: np.ndarray, loops: list[np.ndarray], chunk: int = 2048) -> np.ndarray:
    """Even-odd point-in-polygon test of points [P, 2] against closed loops, bool [P]."""
    result = np.zeros(len(points), dtype=bool)
    for loop in loops:
        a, b = loop, np.roll(loop, -1, axis=0)
        dy = b[:, 1] - a[:, 1]
        dy = np.where(dy == 0, np.inf, dy)  # horizontal edges never cross (guarded by `straddle`)
        for i in range(0, len(points), chunk):
            q = points[i:i + chunk, None, :]  # [c, 1, 2]
            straddle = (a[:, 1] > q[..., 1]) != (b[:, 1] > q[..., 1])
            x_cross = a[:, 0] + (q[..., 1] - a[:, 1]) * (b[:, 0] - a[:, 0]) / dy
            result[i:i + chunk] ^= (np.count_nonzero(straddle & (q[..., 0] < x_cross), axis=1) % 2).astype(bool)
    return result


def _distance_to_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray, chunk: int = 1 << 21) -> np.ndarray:
    """Distance from each point [P, 2] to the nearest segment a[S]-b[S], float64 [P]."""
    ab = b - a
    ab2 = np.maximum((ab * ab).sum(axis=1), 1e-300)
    out = np.empty(len(points))
    step = max(1, chunk // max(1, len(a)))
    for i in range(0, len(points), step):
        p = points[i:i + step, None, :]
        t = np.clip(((p - a) * ab).sum(axis=-1) / ab2, 0.0, 1.0)
        d = p - (a + t[..., None] * ab)
        out[i:i + step] = np.sqrt((d * d).sum(axis=-1).min(axis=1))
    return out


def _segments_cross(a: np.ndarray, b: np.ndarray, ids: np.ndarray, chunk: int = 512) -> np.ndarray:
    """Pairs (int64 [k, 2]) of segments a[S]-b[S] that touch or cross, among pairs that share no
    endpoint id (``ids`` int64 [S, 2] names the endpoints)."""
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    found = []
    n = len(a)
    for i in range(0, n, chunk):
        j = np.arange(i, min(n, i + chunk))[:, None]  # [c, 1] against all [S]
        k = np.arange(n)[None, :]
        box = ((lo[j] <= hi[k]) & (lo[k] <= hi[j])).all(axis=-1) & (k > j)
        share = ((ids[j, 0] == ids[k, 0]) | (ids[j, 0] == ids[k, 1])
                 | (ids[j, 1] == ids[k, 0]) | (ids[j, 1] == ids[k, 1]))
        cj, ck = np.nonzero(box & ~share)
        if cj.size == 0:
            continue
        cj = cj + i
        p, q, r, s = a[cj], b[cj], a[ck], b[ck]
        o1, o2 = _cross(q - p, r - p), _cross(q - p, s - p)
        o3, o4 = _cross(s - r, p - r), _cross(s - r, q - r)
        hit = (o1 * o2 <= 0) & (o3 * o4 <= 0)
        found.append(np.stack([cj[hit], ck[hit]], axis=1))
    return np.concatenate(found) if found else np.zeros((0, 2), dtype=np.int64)


# ----------------------------------------------------------------------------------------------
# Mesh checks
# ----------------------------------------------------------------------------------------------


def _boundary_loops(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Boundary half-edges of an oriented edge-manifold mesh and their loop labels.

    Returns ``(edges int64 [B, 2], loop int64 [B])``: each boundary half-edge ``a -> b`` (as in its
    triangle) and the index of the boundary loop it belongs to.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    a, b = faces.reshape(-1), faces[:, [1, 2, 0]].reshape(-1)
    directed = a * n_vertices + b
    boundary = ~np.isin(b * n_vertices + a, directed)
    edges = np.stack([a[boundary], b[boundary]], axis=1)
    if len(edges) == 0:
        return edges, np.zeros(0, dtype=np.int64)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices, n_vertices))
    _, label = connected_components(graph, directed=False)
    return edges, label[edges[:, 0]].astype(np.int64)


def _check(vertices: np.ndarray, faces: np.ndarray, *, n_loops: int | None = None,
           min_angle_deg: float | None = None) -> dict:
    """Validate a planar mesh and return its statistics (:func:`mesh_stats`).

    Args:
        vertices: float64 ``[V, 2]``.
        faces: int64 ``[F, 3]``, expected counter-clockwise.
        n_loops: expected number of boundary loops (None: not checked).
        min_angle_deg: lower bound on every triangle angle (None: not checked).

    Checks: shapes and finite values, indices in range, no unreferenced vertex, every triangle
    counter-clockwise and non-degenerate, edge-manifold (an undirected edge in 1 or 2 triangles,
    consistently oriented), vertex-manifold (the triangles around each vertex form one fan), one
    connected component, an embedding (angles around interior vertices sum to 2 pi, angles around
    boundary vertices sum to the boundary's interior angle, boundary edges do not cross), the
    boundary loop count and the minimum angle.

    Raises:
        MeshGenerationError: a check failed (the message names it).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v, f = vertices, faces
    if v.ndim != 2 or v.shape[1] != 2 or f.ndim != 2 or f.shape[1] != 3 or len(v) == 0 or len(f) == 0:
        raise MeshGenerationError(f"bad array shapes: vertices {v.shape}, faces {f.shape}")
    if v.dtype != np.float64 or f.dtype != np.int64:
        raise MeshGenerationError(f"bad dtypes: vertices {v.dtype}, faces {f.dtype}")
    if not np.isfinite(v).all():
        raise MeshGenerationError("non-finite vertex coordinates")
    nv = len(v)
    if f.min() < 0 or f.max() >= nv:
        raise MeshGenerationError("face index out of range")
    used = np.bincount(f.reshape(-1), minlength=nv)
    if (used == 0).any():
        raise MeshGenerationError(f"{int((used == 0).sum())} unreferenced vertices")

    size = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    area = _signed_areas(v, f)
    angles = _corner_angles(v, f)
    bad = area <= 1e-12 * size * size
    if bad.any():
        raise MeshGenerationError(f"{int(bad.sum())} folded or degenerate triangles (signed area <= 0)")

    a, b = f.reshape(-1), f[:, [1, 2, 0]].reshape(-1)  # half-edges a -> b, [3F]
    _, count = np.unique(np.minimum(a, b) * nv + np.maximum(a, b), return_counts=True)
    if (count > 2).any():
        raise MeshGenerationError(f"{int((count > 2).sum())} non-manifold edges (in more than 2 triangles)")
    directed = a * nv + b
    order = np.argsort(directed, kind="stable")
    if (np.diff(directed[order]) == 0).any():
        raise MeshGenerationError("inconsistently oriented (or folded) edge pairs")

    # Vertex manifoldness: corners (face, vertex) joined across interior edges form one fan per vertex.
    twin_key = b * nv + a
    pos = np.searchsorted(directed[order], twin_key)
    pos = np.minimum(pos, len(order) - 1)
    has_twin = directed[order][pos] == twin_key
    h = np.flatnonzero(has_twin)  # half-edge h = 3 * face + k goes a -> b, from corner h
    g = order[pos[has_twin]]  # its twin goes b -> a, from corner g
    h_end, g_end = 3 * (h // 3) + (h % 3 + 1) % 3, 3 * (g // 3) + (g % 3 + 1) % 3  # corners at b, at a
    link = np.concatenate([np.stack([h, g_end]), np.stack([h_end, g])], axis=1)  # same-vertex corners
    fan = coo_matrix((np.ones(link.shape[1]), (link[0], link[1])), shape=(3 * len(f),) * 2)
    n_fans = connected_components(fan, directed=False)[0]
    if n_fans != nv:
        raise MeshGenerationError(f"non-manifold vertices ({n_fans} triangle fans around {nv} vertices)")

    adjacency = coo_matrix((np.ones(len(a)), (a, b)), shape=(nv, nv))
    n_comp = connected_components(adjacency, directed=False)[0]
    if n_comp != 1:
        raise MeshGenerationError(f"{n_comp} connected components, expected 1")

    bedges, bloop = _boundary_loops(f, nv)
    if len(bedges) == 0:
        raise MeshGenerationError("no boundary")
    n_found = int(bloop.max()) + 1 if len(bloop) else 0
    if n_loops is not None and n_found != n_loops:
        raise MeshGenerationError(f"{n_found} boundary loops, expected {n_loops}")

    # Embedding: local injectivity at every vertex, then a simple boundary.
    angle_sum = np.bincount(f.reshape(-1), weights=angles.reshape(-1), minlength=nv)
    expected = np.full(nv, 2 * np.pi)
    prev = np.empty(nv, dtype=np.int64)
    prev[bedges[:, 1]] = bedges[:, 0]
    vb, wb = bedges[:, 0], bedges[:, 1]  # boundary vertex vb, next wb, previous prev[vb]
    d_next, d_prev = v[wb] - v[vb], v[prev[vb]] - v[vb]
    expected[vb] = np.mod(np.arctan2(_cross(d_next, d_prev), (d_next * d_prev).sum(axis=1)), 2 * np.pi)
    off = np.abs(angle_sum - expected) > 1e-6
    if off.any():
        raise MeshGenerationError(
            f"not an embedding: angles around {int(off.sum())} vertices do not add up (overlapping triangles)")
    crossing = _segments_cross(v[bedges[:, 0]], v[bedges[:, 1]], bedges)
    if len(crossing):
        raise MeshGenerationError(f"{len(crossing)} pairs of boundary edges touch or cross")

    stats = _stats(v, f, angles, n_found)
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
# ----------------------------------------------------------------------------------------------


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
    center = 0.5 * (pts0.min(axis=0) + pts0.max(axis=0))
    radius = 0.5 * np.linalg.norm(pts0.max(axis=0) - pts0.min(axis=0)) + 2 * h
    rows = np.arange(-np.ceil(radius / (h * np.sqrt(3) / 2)), np.ceil(radius / (h * np.sqrt(3) / 2)) + 1)
    cols = np.arange(-np.ceil(radius / h) - 1, np.ceil(radius / h) + 2)
    jj, ii = np.meshgrid(cols, rows)
    lattice = np.stack([(jj + 0.5 * (ii % 2)) * h, ii * h * np.sqrt(3) / 2], axis=-1).reshape(-1, 2) + shift
    lattice = lattice @ rot.T + center

    for _ in range(8):
        pts, edges = _boundary(loops)
        polygon = [pts[idx] for idx in _loop_indices(loops)]
        interior = lattice[_inside(lattice, polygon)]
        interior = interior[_distance_to_segments(interior, pts[edges[:, 0]], pts[edges[:, 1]]) > 0.8 * h]
        verts = np.concatenate([pts, interior])
        tri = Delaunay(verts).simplices.astype(np.int64)
        tri = tri[_inside(verts[tri].mean(axis=1), polygon)]
        flip = _signed_areas(verts, tri) < 0
        tri[flip] = tri[flip][:, [0, 2, 1]]
        nv = len(verts)
        present = np.isin(np.minimum(edges[:, 0], edges[:, 1]) * nv + np.maximum(edges[:, 0], edges[:, 1]),
                          np.minimum(tri, np.roll(tri, -1, axis=1)) * nv + np.maximum(tri, np.roll(tri, -1, axis=1)))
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
    bedges, _ = _boundary_loops(faces, len(vertices))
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


def _remesh(vertices: np.ndarray, faces: np.ndarray, h: float, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remeshing by pymeshlab (``meshing_isotropic_explicit_remeshing``) with absolute
    target edge length ``h``, boundary kept: a guard strip (:func:`_guard_strip`) is added and only
    the original faces are selected and remeshed, then the guard is dropped, and z too.

    Every filter parameter is passed explicitly: pymeshlab remembers the last values used in the
    process, so relying on a default would make the result depend on earlier calls.

    Returns float64 [V, 2] (unreferenced vertices removed) and int64 [F, 3].
    """
    import pymeshlab

    absolute = getattr(pymeshlab, "PureValue", None) or getattr(pymeshlab, "AbsoluteValue")
    percentage = getattr(pymeshlab, "PercentageValue", None) or getattr(pymeshlab, "Percentage")
    gv, gf = _guard_strip(vertices, faces, 0.3 * h)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.c_[gv, np.zeros(len(gv))], face_matrix=gf.astype(np.int32)))
    ms.compute_selection_by_condition_per_face(condselect=f"fi < {len(faces)}")
    ms.meshing_isotropic_explicit_remeshing(
        iterations=int(iterations), adaptive=False, selectedonly=True, targetlen=absolute(float(h)),
        featuredeg=30.0, checksurfdist=True, maxsurfdist=percentage(1.0), splitflag=True,
        collapseflag=True, swapflag=True, smoothflag=True, reprojectflag=True)
    m = ms.current_mesh()
    v = np.asarray(m.vertex_matrix(), dtype=np.float64)
    f = np.asarray(m.face_matrix(), dtype=np.int64)[np.asarray(m.face_selection_array(), dtype=bool)]
    if len(f) == 0:
        raise MeshGenerationError("pymeshlab returned no triangles")
    if np.abs(v[:, 2]).max() > 1e-9 * max(1.0, np.abs(v[:, :2]).max()):
        raise MeshGenerationError("pymeshlab moved vertices out of the plane")
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return np.ascontiguousarray(v[used, :2]), remap[f]


def _snap_boundary(vertices: np.ndarray, faces: np.ndarray, samples: np.ndarray, sample_edges: np.ndarray):
    """Snap the remeshed boundary back onto the boundary samples (bit-exact) and verify that the
    boundary edges are exactly the sample edges. Returns (vertices, is_boundary bool [V])."""
    from scipy.spatial import cKDTree

    bedges, _ = _boundary_loops(faces, len(vertices))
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
        trial[moved] += relax * ((adj @ v) / degree[:, None] - v)[moved]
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
    loops = [_join([lp]) for lp in loops]  # drop repeated points (a repeated closing point too)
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
            v, f = _remesh(v0, f0, h, iterations + 5 * attempt)
            v, is_boundary = _snap_boundary(v, f, samples, sample_edges)
            v = _smooth(v, f, ~is_boundary)
            _check(v, f, n_loops=len(loops), min_angle_deg=min_angle_deg)
            return v, f
        except MeshGenerationError as exc:
            reasons.append(f"attempt {attempt}: {exc}")
    raise MeshGenerationError(f"could not mesh the outline with edge length {h} ({'; '.join(reasons)}); "
                              "features smaller than the edge length need a smaller edge_length")


def generate_mesh(name: str, edge_length: float, *, iterations: int = 10, seed: int = 0,
                  max_attempts: int = 4, min_angle_deg: float = MIN_ANGLE_DEG) -> tuple[np.ndarray, np.ndarray]:
    """Quality triangle mesh of a shipped model with about the given edge length.

    Every outline loop is resampled at about ``edge_length`` along its arc length, keeping its
    sharp corners (:func:`sharp_corners`) exactly; the polygon with holes is triangulated and then
    remeshed isotropically by pymeshlab (``meshing_isotropic_explicit_remeshing``, absolute target
    length) with the boundary kept, and interior vertices are smoothed without lowering triangle
    quality. The result is checked; a failed attempt is retried with another interior lattice.

    Args:
        name: one of :data:`SHAPES`.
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
    _validate_name(name)
    if resolution not in RESOLUTIONS:
        raise ValueError(f"unknown resolution {resolution!r}; valid resolutions: {', '.join(RESOLUTIONS)}")
    return generate_mesh(name, DEFAULT_EDGE_LENGTHS[name][resolution])

# ----------------------------------------------------------------------------------------------
# Output
# ----------------------------------------------------------------------------------------------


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
