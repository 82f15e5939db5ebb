"""Figures: the study's grid and the histograms are written and are real pictures; thinning and
the choice of the representative seed."""

import numpy as np
import pytest

from fftorch.experiments import figures, stats
from fftorch.experiments import sweep as S

from _meshes import annulus


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fig")
    m = annulus(7)
    path = tmp / "ring_small.obj"
    lines = [f"v {x!r} {y!r} 0.0" for x, y in m.vertices[:, :2].tolist()] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in m.faces.tolist()]
    path.write_text("\n".join(lines) + "\n")
    cfg = S.SweepConfig(meshes=[str(path)], runs=["dedicated", "lbfgs:random", "lbfgs:front", "lbfgs:zero"], seeds=5)
    list(S.sweep(cfg, tmp / "out"))
    return tmp / "out"


def _image(path):
    import matplotlib.image as mpimg

    return mpimg.imread(str(path))[..., :3]


def _has_colour(img, hex_colour, tol=0.08):
    rgb = np.array([int(hex_colour[i : i + 2], 16) / 255 for i in (1, 3, 5)])
    return bool((np.abs(img - rgb).max(axis=2) < tol).any())


def test_field_grid_png(swept):
    path = figures.draw_fields(swept, "ring_small")
    assert path == swept / "figures" / "fields_ring_small.png"
    img = _image(path)
    assert img.shape[0] > 400 and img.shape[1] > 4 * 300  # four columns on a ring (zero start included)
    dark = (img.mean(axis=2) < 0.5).mean()
    assert 0.01 < dark < 0.6  # crosses and outlines drawn, not a blank or black page
    f = S.load_fields(swept, "ring_small", "dual", "lbfgs:random")
    assert (f["sing_index"] > 0).any() and (f["sing_index"] < 0).any()  # random dual starts keep both signs
    assert _has_colour(img, figures.POSITIVE) and _has_colour(img, figures.NEGATIVE)
    plain = _image(figures.draw_fields(swept, "ring_small", columns=["dedicated"], fmt="png"))
    assert not _has_colour(plain, figures.POSITIVE) and not _has_colour(plain, figures.NEGATIVE)  # no singularity there


def test_field_grid_formats_and_errors(swept, tmp_path):
    pdf = figures.draw_fields(swept, "ring_small", fmt="pdf", columns=["dedicated", "lbfgs:zero"], seed=3)
    assert pdf.read_bytes()[:5] == b"%PDF-" and pdf.stat().st_size > 5000
    svg = figures.draw_fields(swept, "ring_small", tmp_path / "x.svg", fmt="svg")
    assert b"<svg" in svg.read_bytes()[:2000]
    with pytest.raises(S.SweepError, match='no mesh "duck"'):
        figures.draw_fields(swept, "duck")
    with pytest.raises(S.SweepError, match="lbfgs:dedicated"):
        figures.draw_fields(swept, "ring_small", columns=["lbfgs:dedicated"])
    with pytest.raises(S.SweepError, match="seed 99"):
        figures.draw_fields(swept, "ring_small", seed=99)
    with pytest.raises(S.SweepError, match="format"):
        figures.draw_fields(swept, "ring_small", fmt="gif")


def test_histograms(swept):
    summary = stats.summarize(S.read_rows(swept))
    (path,) = figures.draw_histograms(summary, swept)
    img = _image(path)
    assert img.shape[1] > 2 * 300  # primal and dual side by side
    assert (img.std(axis=2) > 0.1).mean() > 0.001  # coloured bars


def test_default_columns():
    runs = ["dedicated", "lbfgs:random", "lbfgs:front", "lbfgs:zero"]
    assert figures.default_columns("duck_fine", runs) == runs[:3]
    assert figures.default_columns("ring_coarse", runs) == runs
    assert figures.default_columns("ring", runs[:2]) == runs[:2]
    assert figures.default_columns("duck_fine", runs, holes=1) == runs and figures.default_columns("ring", runs, holes=0) == runs[:3]
    every = ["lbfgs:zero", "lbfgs:front-seq", "start:front", "lbfgs:front", "lbfgs:random", "lbfgs:dedicated", "dedicated"]
    assert figures.default_columns("gear", every, holes=1) == ["dedicated", "lbfgs:dedicated", "lbfgs:random", "lbfgs:front", "lbfgs:front-seq", "lbfgs:zero"]


def test_thin_one_node_per_cell():
    rng = np.random.default_rng(0)
    pos = rng.random((5000, 2))
    keep = figures.thin(pos, 400)
    assert 300 <= len(keep) <= 420 and len(np.unique(keep)) == len(keep)
    cell = np.sqrt(np.prod(pos.max(0) - pos.min(0)) / 400)  # cells sized on the bounding box
    ij = np.floor((pos[keep] - pos.min(0)) / cell)
    assert len(np.unique(ij, axis=0)) == len(keep)
    assert np.array_equal(figures.thin(pos[:100], 400), np.arange(100))


def test_representative_seed_is_the_median():
    seeds = np.array([10, 11, 12, 13, 14])
    counts = np.array([9, 3, 5, 5, 1])
    assert seeds[figures.representative_seed(seeds, counts)] == 12  # counts sorted 1 3 5 5 9: the lower 5


def test_figures_leave_the_matplotlib_backend_alone(swept):
    """Nothing selects a backend or goes through pyplot (a notebook's backend stays as it was)."""
    import subprocess
    import sys

    code = (
        "import sys, matplotlib\n"
        "matplotlib.use('svg')\n"
        "from fftorch.experiments import figures, stats, sweep\n"
        f"out = {str(swept)!r}\n"
        "figures.draw_fields(out, 'ring_small', columns=['dedicated'])\n"
        "figures.draw_histograms(stats.summarize(sweep.read_rows(out)), out)\n"
        "print(matplotlib.get_backend(), 'matplotlib.pyplot' in sys.modules)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["svg", "False"]


def test_panels_draw_into_the_callers_axes(swept):
    from matplotlib.figure import Figure

    import fftorch
    from fftorch.experiments.folder import load_mesh_copy

    fig = Figure()
    ax_field, ax_hist = fig.subplots(1, 2)
    assert figures.field_panel(ax_field, swept, "ring_small", "dual", "lbfgs:random", seed=2) is ax_field
    # the markers sit exactly on the singular cycles of seed 2, as stored
    f = S.load_fields(swept, "ring_small", "dual", "lbfgs:random")
    k = int(np.nonzero(f["seeds"] == 2)[0][0])
    g = fftorch.build_graph(load_mesh_copy(swept, "ring_small"), "dual")
    cycles = f["sing_cycle"][f["sing_row"] == k]
    drawn = np.concatenate([c.get_offsets() for c in ax_field.collections if len(c.get_offsets()) and c.get_label() in ("+1/4", "-1/4")])
    want = g.cycle_pos.double().numpy()[cycles]
    assert sorted(map(tuple, np.round(drawn, 9))) == sorted(map(tuple, np.round(want, 9)))
    # histogram bars: the share of seeds at each count, counted here from the rows
    rows = S.read_rows(swept)
    summary = stats.summarize(rows)
    assert figures.histogram_panel(ax_hist, summary, "ring_small", "primal") is ax_hist
    counts = [r["n_singularities"] for r in rows if r["graph"] == "primal" and r["method"] == "lbfgs" and r["init"] == "random"]
    heights = sorted(b.get_height() for b in ax_hist.patches)
    assert heights == sorted(counts.count(c) / len(counts) for c in set(counts))
    with pytest.raises(S.SweepError, match="no run lbfgs:zero on the tri graph"):
        figures.field_panel(ax_field, swept, "ring_small", "tri", "lbfgs:zero")
