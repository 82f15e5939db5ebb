"""Cross fields drawn on curved surfaces (matplotlib's 3D axes), for :mod:`fftorch.experiments.figures`.

Each panel is one view of the surface: the triangles shaded by their normal, the crosses on the
surface (lifted off it a little, on the viewer's side), singularities as discs (+) and squares (-) in the colours of the planar figures. A cross
is drawn from its node's frame (``docs/surfaces.md`` section 2): on the dual graph the triangle's
plane, its direction 0 along the triangle's first edge; on the primal graph the vertex's
reference edge projected to the plane normal to the vertex (the area-weighted mean of its
triangles' normals), and the scaled angle turned back by ``1 / s_v`` (the arms are drawn at right
angles; on a vertex with ``s_v != 1`` the field's arms are at right angles in the scaled plane,
within a few degrees of this).

matplotlib draws the elements of a 3D axes in a painter's order that cannot hide a cross behind
another part of the surface, so each view draws only what it sees: a cross or a singularity is
drawn when the ray from it towards the viewer meets no triangle (a vectorised ray-triangle test,
Moller-Trumbore, over all triangles), and the surface is drawn first, the crosses over it.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["VIEWS", "surface_layout", "surface_panel", "view_direction"]

#: The views of a surface panel, ``(elevation, azimuth)`` in degrees: two from above, opposite
#: sides, and one from below.
VIEWS = ((30.0, -60.0), (30.0, 120.0), (-55.0, 30.0))


def view_direction(elev: float, azim: float) -> np.ndarray:
    """Unit vector from the scene towards the viewer of matplotlib's ``view_init(elev, azim)``."""
    e, a = math.radians(elev), math.radians(azim)
    return np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])


def _face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n  # length: twice the area


def _frames(graph, mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(e1, e2, normal, scale)`` per node: the node's direction 0, the direction at +90 degrees,
    the unit normal, and the angle scale (``s_v`` on the primal graph, 1 on the dual)."""
    from fftorch.mesh.surface import SurfaceFrames

    v, f = mesh.vertices, mesh.faces
    fn = _face_normals(v, f)
    if graph.kind == "dual":
        normal = fn / np.linalg.norm(fn, axis=1, keepdims=True)
        e1 = v[f[:, 1]] - v[f[:, 0]]
        scale = np.ones(len(f))
    else:
        frames = SurfaceFrames(mesh)
        normal = np.zeros_like(v)
        for k in range(3):  # the three corners of every triangle
            np.add.at(normal, f[:, k], fn)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        ref = frames.reference
        src, dst = f.reshape(-1), f[:, [1, 2, 0]].reshape(-1)
        e1 = v[dst[ref]] - v[src[ref]]
        e1 = e1 - (e1 * normal).sum(1, keepdims=True) * normal
        scale = frames.scale
    e1 = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normal, e1)
    return e1, e2, normal, scale


def thin_surface(pos: np.ndarray, max_points: int, area: float) -> np.ndarray:
    """Indices of at most about ``max_points`` of ``pos [N, 3]``: one per cell of a cubic grid of
    cells of side ``sqrt(area / max_points)`` (the node nearest the cell's centre)."""
    n = len(pos)
    if n <= max_points:
        return np.arange(n)
    cell = math.sqrt(area / max_points)
    lo = pos.min(0)
    ijk = np.floor((pos - lo) / cell).astype(np.int64)
    dims = ijk.max(0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    dist = np.linalg.norm(pos - (lo + (ijk + 0.5) * cell), axis=1)
    order = np.lexsort((dist, key))
    first = order[np.r_[True, key[order][1:] != key[order][:-1]]]
    return np.sort(first)


def surface_layout(graph, mesh, max_crosses: int) -> dict:
    """What every panel of one graph of a surface shares."""
    pos = graph.pos.detach().cpu().double().numpy()
    v, f = mesh.vertices, mesh.faces
    fn = _face_normals(v, f)
    area = 0.5 * float(np.linalg.norm(fn, axis=1).sum())
    keep = thin_surface(pos, max_crosses, area)
    e1, e2, normal, scale = _frames(graph, mesh)
    cyc = graph.cycle_pos.detach().cpu().double().numpy()
    if graph.kind == "dual":  # singularities sit at vertices: their normals
        cyc_normal = np.zeros_like(v)
        for k in range(3):
            np.add.at(cyc_normal, f[:, k], fn)
        cyc_normal = cyc_normal[graph.cycle_site.cpu().numpy()]
    else:  # at triangles
        cyc_normal = fn[graph.cycle_site.cpu().numpy()]
    cyc_normal = cyc_normal / np.linalg.norm(cyc_normal, axis=1, keepdims=True)
    return {
        "surface": True,
        "vertices": v,
        "faces": f,
        "face_normals": fn / np.linalg.norm(fn, axis=1, keepdims=True),
        "pos": pos[keep],
        "keep": keep,
        "e1": e1[keep],
        "e2": e2[keep],
        "normal": normal[keep],
        "scale": scale[keep],
        "half": 0.38 * math.sqrt(area / max(len(keep), 1)),
        "cycle_pos": cyc,
        "cycle_normal": cyc_normal,
        "size": float(np.linalg.norm(v.max(0) - v.min(0))),
    }


def _visible(points: np.ndarray, toward: np.ndarray, v: np.ndarray, f: np.ndarray, eps: float) -> np.ndarray:
    """bool ``[P]``: the ray from each point (moved ``eps`` towards the viewer) along ``toward``
    meets no triangle (Moller-Trumbore, vectorised in blocks of points)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1, e2 = b - a, c - a
    p = np.cross(toward, e2)  # [F, 3]
    det = (e1 * p).sum(1)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    out = np.ones(len(points), dtype=bool)
    origin_all = points + eps * toward
    for lo in range(0, len(points), 256):  # blocks of points: [256, F] at a time
        o = origin_all[lo : lo + 256]
        s = o[:, None, :] - a[None]  # [P, F, 3]
        u = (s * p[None]).sum(-1) * inv
        q = np.cross(s, e1[None])
        w = (q * toward).sum(-1) * inv
        t = (q * e2[None]).sum(-1) * inv
        hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)
        out[lo : lo + 256] = ~hit.any(1)
    return out


def surface_panel(ax, layout: dict, theta, sing_cycle, sing_index, caption: str, view=VIEWS[0]) -> None:
    """Draw one view of one field into the 3D axes ``ax``."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    from fftorch.experiments.figures import NEGATIVE, POSITIVE

    elev, azim = view
    toward = view_direction(elev, azim)
    v, f = layout["vertices"], layout["faces"]
    light = np.clip(np.abs(layout["face_normals"] @ view_direction(elev + 20, azim - 30)), 0, 1)
    shade = (0.55 + 0.4 * light)[:, None] * np.ones(3)
    ax.computed_zorder = False
    ax.add_collection3d(Poly3DCollection(v[f], facecolors=shade, edgecolors="none", linewidths=0, zorder=0))
    eps = 1e-4 * layout["size"]
    # crosses
    t = np.asarray(theta, dtype=np.float64)[layout["keep"]] / layout["scale"]
    pos, n = layout["pos"], layout["normal"]
    side = np.where(n @ toward >= 0, 1.0, -1.0)[:, None]  # lifted off the surface on the viewer's side
    lift = pos + 0.08 * layout["half"] * side * n
    seen = _visible(lift, toward, v, f, eps)
    segs = []
    for k in range(2):  # the cross's two arms
        a = t + k * math.pi / 2
        d = (np.cos(a)[:, None] * layout["e1"] + np.sin(a)[:, None] * layout["e2"]) * layout["half"]
        segs.append(np.stack([lift - d, lift + d], axis=1)[seen])
    if seen.any():
        ax.add_collection3d(Line3DCollection(np.concatenate(segs), colors="0.15", linewidths=0.6, zorder=1))
    cn = layout["cycle_normal"]
    cpos = layout["cycle_pos"] + 0.1 * layout["half"] * np.where(cn @ toward >= 0, 1.0, -1.0)[:, None] * cn
    for sign, colour, marker, label in ((1, POSITIVE, "o", "+1/4"), (-1, NEGATIVE, "s", "-1/4")):
        sel = np.sign(sing_index) == sign
        if sel.any():
            p = cpos[sing_cycle[sel]]
            big = np.abs(sing_index[sel]) > 1
            vis = _visible(p, toward, v, f, eps)
            if vis.any():
                ax.scatter(p[vis, 0], p[vis, 1], p[vis, 2], s=np.where(big[vis], 80, 32), c=colour, marker=marker, edgecolors="white",
                           linewidths=0.5, depthshade=False, zorder=2, label=label)
    lo, hi = v.min(0), v.max(0)
    mid, half = (lo + hi) / 2, float((hi - lo).max()) / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()
    ax.set_title(caption, fontsize=7, y=-0.02)
