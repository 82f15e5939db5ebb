"""Mesh generation at scale: fine edge lengths (the boundary-band remeshing of large meshes), the
boundary slivers of collinear samples, the point-in-polygon and clearance tests against brute
force, and the advice of a failed generation. The shipped files' byte identity is
``test_shapes.test_shipped_files_match_regeneration``.

Properties only; no test asserts a running time.
"""

from __future__ import annotations

import numpy as np
import pytest

from fftorch import mesh as shapes
from fftorch.mesh import generate
from test_shapes import assert_valid_mesh  # noqa: E402  (the independent structural checks)

FINE_H = 0.009  # above WHOLE_REMESH_MAX_FACES initial triangles for every shape, a few seconds each


def _edges(f):
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])


def _area(loops):
    """Area of a polygon with holes (shoelace; outer loop CCW, holes CW as in outline())."""
    return sum(0.5 * np.sum(lp[:, 0] * np.roll(lp[:, 1], -1) - np.roll(lp[:, 0], -1) * lp[:, 1]) for lp in loops)


def _boundary_distance(points, loops):
    """Distance from points [P, 2] to the nearest outline segment (brute force, chunked)."""
    a = np.concatenate(loops)
    b = np.concatenate([np.roll(lp, -1, axis=0) for lp in loops])
    out = np.empty(len(points))
    for s in range(0, len(points), 2000):
        p = points[s:s + 2000, None]
        t = np.clip(((p - a) * (b - a)).sum(-1) / ((b - a) ** 2).sum(-1), 0, 1)
        out[s:s + 2000] = np.linalg.norm(p - (a + t[..., None] * (b - a)), axis=-1).min(1)
    return out


@pytest.mark.parametrize("name", shapes.SHAPES + shapes.EXTRA_SHAPES)
def test_fine_mesh_valid_sized_and_isotropic(name):
    loops = shapes.outline(name)
    v, f = shapes.generate_mesh(name, FINE_H)
    assert len(f) > generate.WHOLE_REMESH_MAX_FACES  # the band path
    assert_valid_mesh(v, f, loops)
    expected = _area(loops) / (np.sqrt(3) / 4 * FINE_H**2)
    assert 0.9 < len(f) / expected < 1.1
    lengths = np.linalg.norm(np.subtract(*v[_edges(f)].transpose(1, 0, 2)), axis=1) / FINE_H
    assert abs(lengths.mean() - 1) < 0.03 and lengths.min() > 0.4 and lengths.max() < 1.6
    # Beyond the band the mesh is the untouched lattice: equilateral triangles of side h.
    far = _boundary_distance(v, loops) > (generate.BAND_WIDTH + 2) * FINE_H
    deep = far[f].all(axis=1)
    assert deep.sum() > len(f) // 4
    np.testing.assert_allclose(lengths.reshape(3, -1)[:, deep], 1.0, rtol=1e-9)


def test_fine_mesh_deterministic():
    v, f = shapes.generate_mesh("disk", FINE_H)
    v2, f2 = shapes.generate_mesh("disk", FINE_H)
    assert v.tobytes() == v2.tobytes() and f.tobytes() == f2.tobytes()


@pytest.mark.slow
def test_ring_200k_triangles():
    """The case of the issue: the ring at h = 0.0052 (about 200k triangles) used to fail."""
    h = 0.0052
    loops = shapes.outline("ring")
    v, f = shapes.generate_mesh("ring", h)
    assert_valid_mesh(v, f, loops)
    assert 0.95 < len(f) / (_area(loops) / (np.sqrt(3) / 4 * h**2)) < 1.05
    r = np.linalg.norm(v, axis=1)
    assert r.max() <= 1 + 1e-12 and r.min() >= 0.5 * np.cos(np.radians(0.5)) - 1e-12


@pytest.mark.parametrize("n, h", [(36, 0.05), (60, 0.03)])
def test_collinear_boundary_samples(n, h):
    """Outline segments several edge lengths long give runs of collinear samples, whose Delaunay
    slivers must not be taken for triangles of the annulus (they made pymeshlab pull guard
    vertices into the mesh, and every attempt fail)."""
    t = np.arange(n) * 2 * np.pi / n
    outer = np.stack([np.cos(t), np.sin(t)], axis=1)
    hole = 0.5 * outer[::-1]
    sampled = [generate._Loop(lp, h) for lp in (outer, hole)]
    v0, f0, _ = generate._initial_triangulation(sampled, h, np.random.default_rng([0, 0]))
    assert generate.signed_areas(v0, f0).min() > 0.1 * h**2
    v, f = shapes.mesh_outline([outer, hole], h)
    assert_valid_mesh(v, f, [outer, hole])


def test_inside_and_clearance_match_brute_force():
    rng = np.random.default_rng(3)
    h = 0.03
    sampled = [generate._Loop(lp, h) for lp in shapes.outline("rocker")]
    pts, edges = generate._boundary(sampled)
    polygon = [pts[idx] for idx in generate._loop_indices(sampled)]
    q = np.concatenate([rng.uniform(pts.min(0) - 0.2, pts.max(0) + 0.2, size=(4000, 2)),
                        pts, 0.5 * (pts[edges[:, 0]] + pts[edges[:, 1]])])  # on-boundary points too
    expect = np.zeros(len(q), dtype=bool)
    for lp in polygon:  # even-odd rule, every point against every edge
        a, b = lp, np.roll(lp, -1, axis=0)
        qx, qy = q[:, None, 0], q[:, None, 1]
        straddle = (a[:, 1] > qy) != (b[:, 1] > qy)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[:, 0] + (qy - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
        expect ^= (np.count_nonzero(straddle & (qx < x_cross), axis=1) % 2).astype(bool)
    assert np.array_equal(generate._inside(q, polygon), expect)
    assert 0 < expect.sum() < len(q)
    a, b = pts[edges[:, 0]], pts[edges[:, 1]]
    t = np.clip(((q[:, None] - a) * (b - a)).sum(-1) / ((b - a) ** 2).sum(-1), 0, 1)
    dist = np.sqrt(((q[:, None] - (a + t[..., None] * (b - a))) ** 2).sum(-1).min(1))
    for radius in (0.8 * h, 3 * h):
        far = generate._far_from_segments(q, a, b, radius)
        assert np.array_equal(far, dist > radius)
        assert far.any() and not far.all()
    assert generate._far_from_segments(np.zeros((0, 2)), a, b, h).shape == (0,)


def test_failure_advice_is_true():
    # Too coarse: the duck's eye hole (0.13 across) is narrower than 2 edge lengths.
    with pytest.raises(shapes.MeshGenerationError, match=r"only 0\.13 wide in places.*below 0\.065"):
        shapes.generate_mesh("duck", 0.2)
    # Not a resolution problem (an unreachable angle bound): no advice to refine.
    with pytest.raises(shapes.MeshGenerationError) as info:
        shapes.generate_mesh("disk", 0.1, min_angle_deg=59.0, max_attempts=2)
    message = str(info.value)
    assert "minimum angle" in message and "nowhere narrower than 2 edge lengths" in message
    assert "smaller edge_length" not in message and "below" not in message
