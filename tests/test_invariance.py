"""The same shape gives the same answer: rigid motions, uniform scalings and mirror images of every
shipped model give the same topology (counts, signs, twists) and the same energies.

A transformed mesh maps a cross direction ``theta`` to ``s * theta + alpha`` (``s = -1`` for a
mirror, ``alpha`` the rotation angle). Rotations by multiples of 90 degrees, mirrors, power-of-two
scalings and the shift of a shape whose shifted coordinates are exact are exact in floating point,
and so is everything computed from them (the boundary rule of ``docs/conventions.md`` section 5
uses the normals' components only through products, and ``numpy.angle`` negates exactly under
conjugation): those give bitwise the same rows, random starts included. Other transforms round
the coordinates (a shift by 1e6 of a model of size 3 moves every vertex by up to 1e-10); they keep
the dedicated topology and every field's topology, with energies within 1e-9 relative.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import fftorch
from fftorch.data import shipped_models
from fftorch.mesh import mesh_from_arrays
from fftorch.solvers.base import LBFGSOptions
from fftorch.solvers.dispatch import lbfgs_from

MODELS = shipped_models()
SEEDS = range(4)


def _rotation(a: float):
    c, s = math.cos(a), math.sin(a)
    return lambda p: np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]], axis=1)


SHIFT = np.array([1e6, -7e5])

#: Exact in floating point, and the same graph: name -> (map of the coordinates [V, 2], s), the
#: cross ``theta`` staying ``theta`` (a multiple of pi/2 is the same cross).
EXACT = {
    "rotate-90": (lambda p: np.stack([-p[:, 1], p[:, 0]], axis=1)),
    "rotate-180": (lambda p: -p),
    "rotate-270": (lambda p: np.stack([p[:, 1], -p[:, 0]], axis=1)),
    "scale-2^20": (lambda p: p * 2.0**20),
    "scale-2^-20": (lambda p: p * 2.0**-20),
    "scale-2^-900": (lambda p: p * 2.0**-900),
    "scale-2^900": (lambda p: p * 2.0**900),
}

#: Rounded: name -> (map, s, alpha, energy rtol), the cross ``theta`` going to ``s * theta + alpha``. Each
#: moves the vertices by a rounding error (a shift by 1e6 of a model of size 3: up to 1e-10), so
#: the mesh is a slightly different shape. Mirrors are exact on the coordinates but reverse every
#: triangle (other sums' order) and map a boundary angle at the ends of [-pi/4, pi/4] to the same
#: end where the 4-fold sum is exactly real: the same cross, another number.
ROUNDED = {
    # the shift moves vertices by up to 6e-11 (half an ulp of 1e6), edges of 0.05 turn by 1e-9:
    # the dedicated energy of that other shape differs by up to 1.0e-9 relative (rocker_coarse dual)
    "shift-1e6": (lambda p: p + SHIFT, 1, 0.0, 2e-9),
    "shift-1": (lambda p: p + 1.0, 1, 0.0, 1e-9),
    "rotate-0.3": (_rotation(0.3), 1, 0.3, 1e-9),
    "rotate-2.1": (_rotation(-2.1), 1, -2.1, 1e-9),
    "scale-1e-6": (lambda p: p * 1e-6, 1, 0.0, 1e-9),
    "scale-1e6": (lambda p: p * 1e6, 1, 0.0, 1e-9),
    "scale-3.7": (lambda p: p * 3.7, 1, 0.0, 1e-9),
    "mirror-x": (lambda p: np.stack([-p[:, 0], p[:, 1]], axis=1), -1, 0.0, 1e-9),
    "mirror-diagonal": (lambda p: p[:, ::-1].copy(), -1, math.pi / 2, 1e-9),
    "mirror-rotate-shift": (lambda p: _rotation(0.7)(np.stack([p[:, 0], -p[:, 1]], axis=1)) * 2.5 + 40.0, -1, 0.7, 1e-9),
}


def _topology(res, sign: int = 1) -> tuple:
    """Counts, signs, index sum and twist (times ``sign``: a mirror reverses the turning along
    the twist's path, so the twist of a mirrored field is the negated twist)."""
    s = res.singularities
    twist = (sign * res.twist).tolist() if res.twist is not None else None
    return s.count.tolist(), s.n_positive.tolist(), s.n_negative.tolist(), s.index_sum.tolist(), twist


def _lbfgs_from(graph, theta0):
    """L-BFGS (native backend where available) from the given full fields ``[B, N]``."""
    theta, res = lbfgs_from(graph, theta0, LBFGSOptions())
    return theta, res.nit


def _angle_gap(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest difference of two cross fields (angles mod pi/2), in radians."""
    return float(torch.angle(torch.exp(4j * (a - b).to(torch.float64))).abs().max()) / 4


def _state(mesh, kind: str, theta0=None) -> dict:
    graph = fftorch.build_graph(mesh, kind)
    if theta0 is None:
        theta0 = fftorch.initial_field(graph, "random", SEEDS)
    theta0 = torch.where(graph.boundary, graph.boundary_angle, theta0)
    theta, nit = _lbfgs_from(graph, theta0)
    return dict(mesh=mesh, kind=kind, graph=graph, dedicated=fftorch.solve(graph, "dedicated"), theta0=theta0, theta=theta, nit=nit)


@pytest.fixture(scope="module", params=[(m, g) for m in MODELS for g in ("primal", "dual")], ids=lambda p: f"{p[0]}-{p[1]}")
def original(request):
    name, kind = request.param
    return _state(fftorch.load_mesh(name), kind)


def _assert_same_rows(a: dict, b: dict) -> None:
    """Bitwise the same results (the fields as crosses: equal up to the map's sign)."""
    assert _topology(a["dedicated"]) == _topology(b["dedicated"])
    assert a["dedicated"].energy.item() == b["dedicated"].energy.item()
    assert torch.equal(a["nit"], b["nit"])
    sa, sb = fftorch.singularities(a["theta"], a["graph"]), fftorch.singularities(b["theta"], b["graph"])
    for name in ("count", "n_positive", "n_negative", "index_sum"):
        assert torch.equal(getattr(sa, name), getattr(sb, name)), name
    assert torch.equal(fftorch.twist(a["theta"], a["graph"]), fftorch.twist(b["theta"], b["graph"]))
    assert torch.equal(fftorch.energy(a["theta"], a["graph"]), fftorch.energy(b["theta"], b["graph"]))


@pytest.mark.parametrize("transform", list(EXACT))
def test_exact_motions_give_bitwise_the_same_rows(original, transform):
    """Rotations by 90 degrees and power-of-two scalings (up to 2^+-900, about 1e+-271):
    the boundary angles map bitwise, and the dedicated field and the random starts give bitwise
    the same energies, iteration counts, singularities and twists."""
    fmap = EXACT[transform]
    moved = mesh_from_arrays(fmap(original["mesh"].vertices), original["mesh"].faces, source=transform)
    graph = original["graph"]
    other = _state(moved, original["kind"], original["theta0"])
    assert torch.equal(other["graph"].boundary, graph.boundary)
    assert torch.equal(other["graph"].boundary_angle, graph.boundary_angle)
    _assert_same_rows(original, other)


def test_translation_of_a_shape_gives_bitwise_the_same_rows(original):
    """A shape and its copy shifted by 1e6 (the copy's coordinates hold the same shape exactly:
    the shifted mesh shifted back by an exact subtraction)."""
    far = original["mesh"].vertices + SHIFT
    near = far - SHIFT  # exact (Sterbenz): the same shape as `far`, near the origin
    a = _state(mesh_from_arrays(near, original["mesh"].faces), original["kind"], original["theta0"])
    b = _state(mesh_from_arrays(far, original["mesh"].faces), original["kind"], original["theta0"])
    assert torch.equal(a["graph"].boundary_angle, b["graph"].boundary_angle)
    _assert_same_rows(a, b)


@pytest.mark.parametrize("transform", list(ROUNDED))
def test_rounded_motions_keep_topology_and_energy(original, transform):
    """Arbitrary rotations, shifts up to 1e6, scalings 1e-6 to 1e6, mirrors, and all at once:
    the dedicated field keeps its singularities, signs and twists (a mirror negates a twist), with its energy within 1e-9
    relative (2e-9 for the shift by 1e6, whose rounding changes the shape that much); every optimised field, mapped onto the moved mesh, keeps its topology and energy.

    (An optimiser started from the mapped start is not compared seed by seed: L-BFGS turns the
    rounding differences of a moved mesh into different minima for some seeds, as it does for
    any perturbation of 1e-16; its distributions are what a sweep compares.)"""
    fmap, s, alpha, rtol = ROUNDED[transform]
    mesh, graph = original["mesh"], original["graph"]
    moved = mesh_from_arrays(fmap(mesh.vertices), mesh.faces, source=transform)
    g2 = fftorch.build_graph(moved, original["kind"])
    assert torch.equal(g2.boundary, graph.boundary)
    mapped = s * graph.boundary_angle + alpha
    assert _angle_gap(g2.boundary_angle[graph.boundary], mapped[graph.boundary]) <= 1e-7

    d1, d2 = original["dedicated"], fftorch.solve(g2, "dedicated")
    assert _topology(d2) == _topology(d1, s)
    e1, e2 = d1.energy.item(), d2.energy.item()
    assert abs(e2 - e1) <= rtol * abs(e1), (e1, e2)

    theta = torch.where(g2.boundary, g2.boundary_angle, s * original["theta"] + alpha)
    r1 = fftorch.singularities(original["theta"], graph)
    r2 = fftorch.singularities(theta, g2)
    assert torch.equal(r2.index, r1.index)
    assert torch.equal(fftorch.twist(theta, g2), s * fftorch.twist(original["theta"], graph))
    en1, en2 = fftorch.energy(original["theta"], graph), fftorch.energy(theta, g2)
    assert torch.allclose(en2, en1, rtol=rtol, atol=0), (en1 - en2).abs().max()


@pytest.mark.parametrize("scale", [1e-300, 1e300])
@pytest.mark.parametrize("name", ["duck_coarse", "ring_coarse", "rocker_coarse"])
def test_extreme_scales(name, scale):
    """Coordinates near 1e-300 or 1e300 are valid meshes with the same topology (no false
    "degenerate" or "coincide" verdicts: the checks run on normalised coordinates)."""
    mesh = fftorch.load_mesh(name)
    moved = mesh_from_arrays(mesh.vertices * scale, mesh.faces, source="scaled")
    assert np.array_equal(moved.flipped, mesh.flipped)
    for kind in ("primal", "dual"):
        a = fftorch.solve(fftorch.build_graph(mesh, kind), "dedicated")
        b = fftorch.solve(fftorch.build_graph(moved, kind), "dedicated")
        assert _topology(a) == _topology(b)
        assert abs(a.energy.item() - b.energy.item()) <= 1e-12 * a.energy.item()
