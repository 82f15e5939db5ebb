"""Outlines of the shipped models, as code: closed polylines of line segments and circular arcs.

Three planar models are defined here, with no external data (plus the disk of the resolution
study, :data:`EXTRA_SHAPES`):

* ``ring``: an annulus, outer radius 1, inner radius 0.5, centred at the origin.
* ``rocker``: a rocker-arm-like part about 3.5 units long: a hub lobe and an end lobe joined by a
  tapered arm, a big hub hole and a smaller end hole, a rectangular tab, a rectangular notch and
  a pointed tooth (all with sharp corners).
* ``duck``: a duck silhouette (body, tail, head, pointed beak; one cubic spline) with a small round
  eye hole. The coarse edge length samples the eye as a regular octagon with one edge per side,
  kept on purpose (the shipped ``duck_coarse`` is unchanged): its eight 135-degree corners are
  where the 4-fold boundary average cancels exactly, and its eight edges are where consecutive
  boundary angles tie at 45 degrees, so the model exercises the bisector rule of
  ``docs/conventions.md`` section 5 and the tie rule of ``docs/topology.md`` section 2
  (``tests/test_invariance.py`` moves it around).

The domains (:data:`DOMAIN_SHAPES`; shipped as ``meshes/{name}_{coarse,fine}.obj`` too, listed by
:func:`fftorch.data.domain_models` apart from the models above, meshed with
:data:`DOMAIN_EDGE_LENGTHS`):

* ``gear``: a 14-tooth spur gear, tip radius 1, root radius 0.8: straight flanks, flat (straight)
  tops, root arcs between the teeth, 56 sharp corners; one central round hole of radius 0.3.
* ``plate``: a 3 x 2 rectangle with corners rounded at radius 0.3 (a smooth outline) and four
  round holes of radii 0.35, 0.25, 0.2 and 0.15, apart from each other and from the edge.
* ``annulus030`` and ``annulus070``: annuli of outer radius 1 and inner radius 0.3 and 0.7 (the
  ring's ratio is 0.5).

:func:`outline` returns the outline of a model as a list of closed loops (float64 ``[n, 2]``
arrays, the last point not repeated): the first loop is the outer boundary, counter-clockwise;
the others are holes, clockwise. Arcs are sampled finely (1 degree steps), so the polylines are
the outlines: a vertex whose turning angle exceeds :data:`CORNER_ANGLE_DEG` is a sharp corner
(:func:`sharp_corners`), the rest is a smooth curve. Meshing an outline is
:mod:`fftorch.mesh.generate`'s job.
"""

from __future__ import annotations

import numpy as np

from fftorch.data import DOMAIN_SHAPES as _DOMAIN_SHAPES

__all__ = ["SHAPES", "EXTRA_SHAPES", "DOMAIN_SHAPES", "DOMAIN_EDGE_LENGTHS", "CORNER_ANGLE_DEG", "outline", "sharp_corners", "check_shape", "join_loop"]

SHAPES = ("ring", "rocker", "duck")
#: Shapes that are not shipped in ``meshes/`` but can be generated (the resolution study's disk).
EXTRA_SHAPES = ("disk",)
#: The domains with holes (issue 14), shipped in ``meshes/`` but listed apart from :data:`SHAPES`
#: (:func:`fftorch.data.domain_models`), so the tests that run over every shipped model keep to those.
DOMAIN_SHAPES = _DOMAIN_SHAPES
#: Edge lengths of the shipped domain meshes ``meshes/{name}_{resolution}.obj`` (``generate_mesh``
#: with default options): "coarse" about 1800 triangles, "fine" about 4.5 times as many.
DOMAIN_EDGE_LENGTHS = {
    "gear": {"coarse": 0.052, "fine": 0.0245},
    "plate": {"coarse": 0.08, "fine": 0.037},
    "annulus030": {"coarse": 0.06, "fine": 0.028},
    "annulus070": {"coarse": 0.045, "fine": 0.021},
}

#: An outline vertex whose polyline turns by more than this (degrees) is a sharp corner.
CORNER_ANGLE_DEG = 20.0

_ARC_STEP = np.deg2rad(1.0)  # angular sampling of circular arcs in the outlines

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


def join_loop(pieces) -> np.ndarray:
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

    outer = join_loop([
        _arc(end, r_end, -phi, phi),
        [end_up], notch, [hub_up],
        _arc(hub, r_hub, phi, a_tab),
        [[tab_x, tab_y], [tab_x, -tab_y]],
        _arc(hub, r_hub, 2 * np.pi - a_tab, 2 * np.pi - phi),
        [hub_lo], tooth, [end_lo],
    ])
    return [outer, _circle(hub, 0.3, ccw=False), _circle(end, 0.14, ccw=False)]


def _annulus(r_in: float) -> list[np.ndarray]:
    return [_circle((0.0, 0.0), 1.0, ccw=True), _circle((0.0, 0.0), r_in, ccw=False)]


def _gear(teeth: int = 14, r_tip: float = 1.0, r_root: float = 0.8, r_hole: float = 0.3) -> list[np.ndarray]:
    """Teeth centred at angles 2 pi k / teeth: a tooth spans 0.5 pitch at the root circle and 0.3
    pitch at the tip circle (straight flanks, a straight top), a root arc fills the 0.5 pitch gap."""
    pitch = 2 * np.pi / teeth
    pieces = []
    for k in range(teeth):  # a loop over the teeth of the outline
        c = k * pitch
        tip = c + np.array([-0.15, 0.15]) * pitch
        pieces += [np.stack([r_tip * np.cos(tip), r_tip * np.sin(tip)], axis=1),
                   _arc((0.0, 0.0), r_root, c + 0.25 * pitch, c + 0.75 * pitch)]
    return [join_loop(pieces), _circle((0.0, 0.0), r_hole, ccw=False)]


#: Plate holes: centre x, centre y, radius.
_PLATE_HOLES = ((-0.85, 0.35, 0.35), (0.75, 0.45, 0.25), (0.0, -0.45, 0.2), (1.0, -0.4, 0.15))


def _plate(half_w: float = 1.5, half_h: float = 1.0, r_corner: float = 0.3) -> list[np.ndarray]:
    cx, cy = half_w - r_corner, half_h - r_corner
    outer = join_loop([
        _arc((cx, -cy), r_corner, -np.pi / 2, 0.0), _arc((cx, cy), r_corner, 0.0, np.pi / 2),
        _arc((-cx, cy), r_corner, np.pi / 2, np.pi), _arc((-cx, -cy), r_corner, np.pi, 1.5 * np.pi),
    ])
    return [outer] + [_circle((x, y), r, ccw=False) for x, y, r in _PLATE_HOLES]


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


_BUILDERS = {"ring": _ring, "rocker": _rocker, "duck": _duck, "disk": _disk, "gear": _gear, "plate": _plate,
             "annulus030": lambda: _annulus(0.3), "annulus070": lambda: _annulus(0.7)}


def check_shape(name: str) -> str:
    """``name`` when it is a shape of :func:`outline`, else a ValueError listing the valid names."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown shape {name!r}; valid names: {', '.join(SHAPES + EXTRA_SHAPES + DOMAIN_SHAPES)}")
    return name


def outline(name: str) -> list[np.ndarray]:
    """Outline of a model.

    Args:
        name: one of :data:`SHAPES`, :data:`EXTRA_SHAPES` or :data:`DOMAIN_SHAPES`.

    Returns:
        Closed loops, each a float64 ``[n, 2]`` array (last point not repeated): the outer
        boundary first (counter-clockwise), then the holes (clockwise). Fresh arrays each call.

    Raises:
        ValueError: unknown name (the message lists the valid names).
    """
    return [lp.copy() for lp in _BUILDERS[check_shape(name)]()]


def _turning_angles(loop: np.ndarray) -> np.ndarray:
    """Absolute turning angle (radians) at each vertex of a closed polyline, float64 [n]."""
    a = loop - np.roll(loop, 1, axis=0)
    b = np.roll(loop, -1, axis=0) - loop
    return np.abs(np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], (a * b).sum(axis=1)))


def sharp_corners(loop: np.ndarray, angle_deg: float = CORNER_ANGLE_DEG) -> np.ndarray:
    """Indices (int64 ``[k]``, increasing) of the vertices of a closed loop ``[n, 2]`` where the
    polyline turns by more than ``angle_deg`` degrees. Meshes keep these vertices exactly."""
    return np.flatnonzero(_turning_angles(np.asarray(loop, dtype=np.float64)) > np.deg2rad(angle_deg))
