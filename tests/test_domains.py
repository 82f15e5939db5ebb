"""The shipped domains with holes (issue 14): gear, plate and two annuli, coarse and fine.

Their own listing (``fftorch.data.domain_models``, apart from ``shipped_models``), lookup by name,
hole counts, mesh quality, and the primal index sum fixed by the boundary (docs/topology.md
section 4): ``4 chi`` quarter turns minus one per convex right-angle corner, plus one per reflex
one. The geometry and the corner turns are measured here from the outlines and the files, not
taken from the package.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import fftorch
from fftorch.data import close_models, domain_models, model_path, shipped_models
from fftorch.mesh import outline, sharp_corners
from fftorch.solvers.dedicated import solve_dedicated

HOLES = {"gear": 1, "plate": 4, "annulus030": 1, "annulus070": 1}
MODELS = [f"{shape}_{res}" for shape in HOLES for res in ("coarse", "fine")]

#: Dedicated-solver singularity counts, (primal, dual), as recorded when the models were made.
#: The annuli and the gear (chi 0, corner turns cancelling) need none; the plate (chi -3) at
#: least 12 on the primal graph.
DEDICATED_COUNTS = {"gear": (0, 0), "plate": (20, 20), "annulus030": (0, 0), "annulus070": (0, 0)}


def _shape(model: str) -> str:
    return model.rsplit("_", 1)[0]


def _corner_quarter_turns(shape: str) -> int:
    """Sum over the outline's sharp corners of the turn rounded to quarter turns (convex > 0)."""
    total = 0
    for lp in outline(shape):
        a = lp - np.roll(lp, 1, axis=0)
        b = np.roll(lp, -1, axis=0) - lp
        turn = np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], (a * b).sum(axis=1))[sharp_corners(lp)]
        q = turn / (math.pi / 2)
        assert np.all(np.abs(q - np.round(q)) < 0.25), "a corner turn far from a multiple of 90 degrees"
        total += int(np.round(q).sum())
    return total


def test_listing_and_lookup():
    assert domain_models() == sorted(MODELS)
    assert not set(shipped_models()) & set(MODELS)
    assert len(shipped_models()) == 6  # the suite's models stay the ring, rocker and duck
    mesh = fftorch.load_mesh("gear_coarse")
    assert mesh.source == model_path("gear_coarse") and model_path("gear_coarse").endswith("gear_coarse.obj")
    assert close_models("plate") == ["plate_coarse", "plate_fine"]
    with pytest.raises(ValueError, match=r"gear_medium: not a shipped model \(did you mean gear_coarse or gear_fine\?\)"):
        model_path("gear_medium")


@pytest.mark.parametrize("model", MODELS)
def test_domain_model(model):
    """Valid counter-clockwise mesh, the right number of holes on both graphs, chi = 1 - holes,
    minimum angle over 20 degrees; the dedicated field's singularity counts; the primal index sum
    of every field is 4 chi minus the corners' quarter turns."""
    shape, holes = _shape(model), HOLES[_shape(model)]
    mesh = fftorch.load_mesh(model)
    v, f = mesh.vertices, mesh.faces
    assert not mesh.flipped.any()
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    angles = []
    for x, y, z in ((p0, p1, p2), (p1, p2, p0), (p2, p0, p1)):
        e1, e2 = y - x, z - x
        angles.append(np.arccos(np.clip((e1 * e2).sum(1) / np.linalg.norm(e1, axis=1) / np.linalg.norm(e2, axis=1), -1, 1)))
    assert np.degrees(np.min(angles)) > 20.0
    edges = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    chi = len(v) - len(edges) + len(f)
    assert chi == 1 - holes
    assert (800 <= len(v) <= 1300) if model.endswith("_coarse") else (3800 <= len(v) <= 6000)
    expected_sum = 4 * chi - _corner_quarter_turns(shape)
    for k, kind in enumerate(("primal", "dual")):
        g = fftorch.build_graph(mesh, kind)
        assert g.n_holes == holes
        theta = solve_dedicated(g).theta
        s = fftorch.singularities(theta, g)
        assert s.count.item() == DEDICATED_COUNTS[shape][k], (kind, s.count.item())
        if kind == "primal":
            assert s.count.item() >= abs(expected_sum)  # each singularity is one quarter turn
            fields = torch.cat([theta[None], fftorch.initial_field(g, "random", range(8)), fftorch.initial_field(g, "zero")])
            assert (fftorch.singularities(fields, g).index_sum == expected_sum).all()


def test_corner_turns():
    """The gear's 56 corners: 28 convex and 28 reflex, near right angles, so they cancel."""
    assert _corner_quarter_turns("gear") == 0
    assert sum(len(sharp_corners(lp)) for lp in outline("gear")) == 56
    assert all(_corner_quarter_turns(s) == 0 and not any(len(sharp_corners(lp)) for lp in outline(s))
               for s in ("plate", "annulus030", "annulus070"))


def test_fftorch_mesh_generates_a_domain(tmp_path):
    """`fftorch mesh gear` (any domain name) writes a valid mesh with its hole."""
    from fftorch.cli import main

    out = tmp_path / "gear.obj"
    assert main(["mesh", "gear", "--edge-length", "0.1", "--out", str(out)]) == 0
    g = fftorch.build_graph(fftorch.load_mesh(str(out)), "primal")
    assert g.n_holes == 1
