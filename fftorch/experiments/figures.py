"""Figures: the study's grid of cross fields, and histograms of singularity counts.

* :func:`draw_fields` draws, for one mesh of a finished sweep, rows primal and dual and one column
  per run (dedicated, L-BFGS from a random start, from the front, and for a ring also from zero):
  a cross at every node (thinned to about ``max_crosses`` on dense meshes, one per grid cell),
  singularities as markers by sign (+1/4 red discs, -1/4 blue squares, larger for |index| > 1/4),
  the mesh boundary outlined, and a caption with the energy and the singularity count. A curved
  surface is drawn in 3D, from three views (:mod:`fftorch.experiments.figures3d`).
* :func:`draw_histograms` draws, per mesh, the distribution of singularity counts of every seeded
  run side by side, primal and dual, with the seedless runs (dedicated, front, zero) as lines.

Figures are :class:`matplotlib.figure.Figure` objects made without pyplot (:func:`new_figure`),
so nothing here selects or switches a matplotlib backend: in a notebook the figures of
:func:`fields_figure` and :func:`histogram_figure` display as usual, and :func:`field_panel` and
:func:`histogram_panel` draw into an axes a caller passes (``ax=``). Files are written with the
Agg canvas (:func:`save_figure`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = [
    "FORMATS",
    "default_columns",
    "draw_fields",
    "draw_histograms",
    "field_panel",
    "fields_figure",
    "histogram_figure",
    "histogram_panel",
    "new_figure",
    "representative_seed",
    "save_figure",
]

FORMATS = ("png", "pdf", "svg")
MAX_CROSSES = 700
POSITIVE, NEGATIVE = "#d62728", "#1f77b4"


def new_figure(nrows: int = 1, ncols: int = 1, *, figsize, squeeze: bool = True):
    """``(figure, axes)`` like ``pyplot.subplots``, but a :class:`~matplotlib.figure.Figure` that
    pyplot does not manage (no backend is selected, nothing to close) on an Agg canvas."""
    fig = _blank_figure(figsize)
    return fig, fig.subplots(nrows, ncols, squeeze=squeeze)


def _blank_figure(figsize):
    """A :class:`~matplotlib.figure.Figure` without axes, on an Agg canvas, that pyplot does not manage."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def default_columns(mesh: str, runs: list[str], holes: int | None = None, closed: bool = False) -> list[str]:
    """The study's columns present in ``runs``: dedicated, the polished dedicated field
    (``lbfgs:dedicated``), lbfgs:random, both fronts (not on a ``closed`` surface: a sweep plans
    none there), and on a mesh with a hole (the study's third figure) also lbfgs:zero. ``holes``:
    the mesh's number of holes; ``None`` judges by the name (a ring or an annulus)."""
    wanted = ["dedicated", "lbfgs:dedicated", "lbfgs:random"] + ([] if closed else ["lbfgs:front", "lbfgs:front-seq"])
    has_hole = ("ring" in mesh.lower() or "annulus" in mesh.lower()) if holes is None else holes > 0
    if has_hole:
        wanted.append("lbfgs:zero")
    return [c for c in wanted if c in runs]


def representative_seed(seeds: np.ndarray, counts: np.ndarray) -> int:
    """Row of the seed whose singularity count is the (lower) median; the lowest seed on ties."""
    order = np.lexsort((seeds, counts))
    return int(order[(len(order) - 1) // 2])


def thin(pos: np.ndarray, max_points: int, area: float | None = None) -> np.ndarray:
    """Indices of at most about ``max_points`` of ``pos [N, 2]``: on a uniform grid of cells sized
    for ``max_points`` over ``area`` (default: the bounding box), the node nearest each cell's
    centre."""
    n = len(pos)
    if n <= max_points:
        return np.arange(n)
    lo, hi = pos.min(0), pos.max(0)
    area = area or float(np.prod(np.maximum(hi - lo, 1e-12)))
    cell = math.sqrt(area / max_points)
    ij = np.floor((pos - lo) / cell).astype(np.int64)
    key = ij[:, 0] * (ij[:, 1].max() + 1) + ij[:, 1]
    dist = np.linalg.norm(pos - (lo + (ij + 0.5) * cell), axis=1)
    order = np.lexsort((dist, key))
    first = order[np.r_[True, key[order][1:] != key[order][:-1]]]
    return np.sort(first)


def _cross_segments(pos: np.ndarray, theta: np.ndarray, half: float) -> np.ndarray:
    segs = []
    for k in range(2):
        a = theta + k * math.pi / 2
        d = np.stack([np.cos(a), np.sin(a)], axis=1) * half
        segs.append(np.stack([pos - d, pos + d], axis=1))
    return np.concatenate(segs)


def _layout(graph, mesh, max_crosses: int) -> dict:
    """What every panel of one graph shares: node and cycle positions, the thinned crosses, the
    boundary outline, the mesh wireframe (small meshes) and the axis limits."""
    from fftorch.mesh import signed_areas
    from fftorch.mesh import boundary_loops as _boundary_loops

    pos = graph.pos.detach().cpu().double().numpy()
    v = mesh.vertices[:, :2]
    area = float(np.abs(signed_areas(mesh.vertices, mesh.faces)).sum())
    keep = thin(pos, max_crosses, area)
    pad = 0.03 * float(max(pos.max(0) - pos.min(0)))
    return {
        "pos": pos[keep],
        "keep": keep,
        "half": 0.38 * math.sqrt(area / max(len(keep), 1)),
        "outline": v[_boundary_loops(mesh.faces, mesh.n_vertices)[0]],
        "wire": (v, mesh.faces) if mesh.n_faces <= 6000 else None,
        "cycle_pos": graph.cycle_pos.detach().cpu().double().numpy(),
        "xlim": (v[:, 0].min() - pad, v[:, 0].max() + pad),
        "ylim": (v[:, 1].min() - pad, v[:, 1].max() + pad),
    }


def _panel(ax, layout: dict, theta, sing_cycle, sing_index, caption):
    from matplotlib.collections import LineCollection

    if layout["wire"] is not None:
        v, faces = layout["wire"]
        ax.triplot(v[:, 0], v[:, 1], faces, color="0.85", linewidth=0.25, zorder=0)
    crosses = _cross_segments(layout["pos"], theta[layout["keep"]].astype(np.float64), layout["half"])
    ax.add_collection(LineCollection(crosses, colors="0.2", linewidths=0.6, zorder=1))
    ax.add_collection(LineCollection(layout["outline"], colors="black", linewidths=1.2, zorder=2))
    cpos = layout["cycle_pos"]
    for sign, colour, marker, label in ((1, POSITIVE, "o", "+1/4"), (-1, NEGATIVE, "s", "-1/4")):
        sel = np.sign(sing_index) == sign
        if sel.any():
            big = np.abs(sing_index[sel]) > 1
            p = cpos[sing_cycle[sel]]
            ax.scatter(p[:, 0], p[:, 1], s=np.where(big, 90, 36), c=colour, marker=marker, edgecolors="white", linewidths=0.6, zorder=3, label=label)
    ax.set_aspect("equal")
    ax.set_xlim(*layout["xlim"])
    ax.set_ylim(*layout["ylim"])
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_xlabel(caption, fontsize=8)


def _check_mesh(out_dir: Path, config, mesh: str) -> None:
    from fftorch.experiments.errors import SweepError

    if mesh not in config.mesh_names:
        raise SweepError(f'{out_dir}: no mesh "{mesh}" in this sweep (meshes: {", ".join(config.mesh_names)})')


def _panel_data(out_dir: Path, mesh: str, kind: str, run: str, seed: int | None):
    """What one panel shows: the field, its singular cycles and indices, and the caption."""
    from fftorch.experiments.errors import SweepError
    from fftorch.experiments.fields import load_fields

    f = load_fields(out_dir, mesh, kind, run)
    counts = np.bincount(f["sing_row"], minlength=len(f["seeds"]))
    if f["seeds"][0] < 0:
        k, which = 0, ""
    elif seed is not None:
        hits = np.nonzero(f["seeds"] == seed)[0]
        if not len(hits):
            raise SweepError(f"{out_dir}: seed {seed} not in the sweep's seeds")
        k, which = int(hits[0]), f", seed {seed}"
    else:
        k = representative_seed(f["seeds"], counts)
        which = f", seed {int(f['seeds'][k])} (median of {len(f['seeds'])})"
    sel = f["sing_row"] == k
    idx = f["sing_index"][sel].astype(np.int64)
    caption = f"E = {float(f['energy'][k]):.2f}, {int(sel.sum())} singularities (+{int((idx > 0).sum())}/-{int((idx < 0).sum())}){which}"
    return f["theta"][k], f["sing_cycle"][sel], idx, caption


def field_panel(ax, out_dir, mesh: str, graph: str, run: str, *, seed: int | None = None, max_crosses: int = MAX_CROSSES, view=None):
    """Draw one field of the finished sweep in ``out_dir`` into the axes ``ax``: the run ``run``
    (any spelling of its text) on graph ``graph`` of ``mesh``, seed ``seed`` (default: the
    median-count seed; seedless runs have one field). Returns ``ax``.

    On a curved surface ``ax`` must be a 3D axes (``projection="3d"``), and ``view`` is its
    ``(elevation, azimuth)`` (default the first of :data:`fftorch.experiments.figures3d.VIEWS`)."""
    from fftorch.experiments.errors import SweepError
    from fftorch.experiments.folder import config_from_folder, load_mesh_copy
    from fftorch.experiments.runs import parse_run
    from fftorch.graph import build_graph

    out_dir = Path(out_dir)
    config = config_from_folder(out_dir)
    _check_mesh(out_dir, config, mesh)
    run = parse_run(run).text
    if run not in [r.text for r in config.runs] or graph not in config.graphs:
        raise SweepError(f"{out_dir}: no run {run} on the {graph} graph in this sweep")
    m = load_mesh_copy(out_dir, mesh)
    if m.is_surface:
        from fftorch.experiments.figures3d import VIEWS, surface_layout, surface_panel

        if getattr(ax, "name", "") != "3d":
            raise SweepError(f'{out_dir}: {mesh} is a curved surface: draw it into a 3D axes (projection="3d")')
        surface_panel(ax, surface_layout(build_graph(m, graph), m, max_crosses), *_panel_data(out_dir, mesh, graph, run, seed), view=view or VIEWS[0])
        return ax
    layout = _layout(build_graph(m, graph), m, max_crosses)
    _panel(ax, layout, *_panel_data(out_dir, mesh, graph, run, seed))
    return ax


def fields_figure(out_dir, mesh: str, *, columns: list[str] | None = None, seed: int | None = None, max_crosses: int = MAX_CROSSES):
    """The study's grid for ``mesh`` of the finished sweep in ``out_dir``, as a
    :class:`~matplotlib.figure.Figure`: one row per graph, one column per run (``columns``: run
    texts, default :func:`default_columns`); ``seed`` as in :func:`field_panel`."""
    from fftorch.experiments.errors import SweepError
    from fftorch.experiments.folder import config_from_folder, load_mesh_copy
    from fftorch.experiments.runs import parse_run
    from fftorch.graph import build_graph

    out_dir = Path(out_dir)
    config = config_from_folder(out_dir)
    _check_mesh(out_dir, config, mesh)
    runs = [r.text for r in config.runs]
    m = load_mesh_copy(out_dir, mesh)
    if columns:
        columns = [parse_run(c).text for c in columns]
    else:
        from fftorch.mesh.validate import boundary_loops

        _, loop = boundary_loops(np.asarray(m.faces), len(m.vertices))
        columns = default_columns(mesh, runs, holes=int(loop.max()) if loop.size else 0, closed=loop.size == 0)
    missing = [c for c in columns if c not in runs]
    if missing or not columns:
        raise SweepError(f"{out_dir}: runs {', '.join(missing) or '(none)'} not in this sweep (runs: {', '.join(runs)})")
    if m.is_surface:
        return _surface_figure(out_dir, mesh, m, config, columns, seed, max_crosses)
    rows = list(config.graphs)
    extent = m.vertices[:, :2].max(0) - m.vertices[:, :2].min(0)
    aspect = float(np.clip(extent[1] / max(extent[0], 1e-12), 0.3, 2.0))
    width = 4.2 if aspect < 0.7 else 3.6
    fig, axes = new_figure(len(rows), len(columns), figsize=(width * len(columns), (width * aspect + 0.7) * len(rows) + 0.5), squeeze=False)
    for i, kind in enumerate(rows):
        layout = _layout(build_graph(m, kind), m, max_crosses)
        for j, col in enumerate(columns):
            _panel(axes[i, j], layout, *_panel_data(out_dir, mesh, kind, col, seed))
            if i == 0:
                axes[i, j].set_title(_column_title(col), fontsize=10)
            if j == 0:
                axes[i, j].set_ylabel(f"{kind} graph", fontsize=10)
    _legend_and_title(fig, axes.flat, mesh)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return fig


def _legend_and_title(fig, axes, mesh: str) -> None:
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    if handles:
        order = sorted(range(len(labels)), key=lambda k: labels[k] != "+1/4")
        fig.legend([handles[k] for k in order], [labels[k] for k in order], loc="upper right", fontsize=8, frameon=False)
    fig.suptitle(f"{mesh}: cross fields and singularities", fontsize=11)


def _surface_figure(out_dir, mesh: str, m, config, columns: list[str], seed, max_crosses: int):
    """The grid of a curved surface: one row per graph and view (:data:`figures3d.VIEWS`), one
    column per run, 3D axes."""
    from fftorch.experiments.figures3d import VIEWS, surface_layout, surface_panel
    from fftorch.graph import build_graph

    kinds = list(config.graphs)
    n_rows = len(kinds) * len(VIEWS)
    fig = _blank_figure((3.3 * len(columns), 3.1 * n_rows + 0.5))
    axes = []
    for i, kind in enumerate(kinds):
        layout = surface_layout(build_graph(m, kind), m, max_crosses)
        for j, col in enumerate(columns):
            data = _panel_data(out_dir, mesh, kind, col, seed)
            for k, view in enumerate(VIEWS):
                row = i * len(VIEWS) + k
                ax = fig.add_subplot(n_rows, len(columns), row * len(columns) + j + 1, projection="3d")
                surface_panel(ax, layout, *data, view=view)
                if row == 0:
                    ax.text2D(0.5, 1.02, _column_title(col), transform=ax.transAxes, ha="center", fontsize=10)
                if j == 0:
                    ax.text2D(-0.05, 0.5, f"{kind} graph, view {k + 1}", transform=ax.transAxes, rotation=90, va="center", ha="right", fontsize=9)
                axes.append(ax)
    _legend_and_title(fig, axes, mesh)
    fig.subplots_adjust(left=0.04, right=0.98, top=0.95, bottom=0.01, wspace=0.02, hspace=0.08)
    return fig


def draw_fields(
    out_dir,
    mesh: str,
    path=None,
    *,
    columns: list[str] | None = None,
    seed: int | None = None,
    fmt: str = "png",
    max_crosses: int = MAX_CROSSES,
    dpi: int = 150,
) -> Path:
    """Draw the study's grid for ``mesh`` of the finished sweep in ``out_dir`` (:func:`fields_figure`)
    to a file; returns the file.

    Args:
        columns: run texts (default :func:`default_columns`).
        seed: the seed shown for seeded runs (default: the median-count seed of each run).
        fmt: ``png``, ``pdf`` or ``svg`` (used when ``path`` is None:
            ``out_dir/figures/fields_MESH.FMT``).
    """
    from fftorch.experiments.errors import SweepError

    if fmt not in FORMATS:
        raise SweepError(f'invalid figure format "{fmt}", expected one of {", ".join(FORMATS)}')
    out_dir = Path(out_dir)
    fig = fields_figure(out_dir, mesh, columns=columns, seed=seed, max_crosses=max_crosses)
    if path is None:
        path = out_dir / "figures" / f"fields_{mesh}.{fmt}"
    return save_figure(fig, path, dpi)


def _column_title(run: str) -> str:
    if run == "dedicated":
        return "dedicated solver"
    method, _, init = run.partition(":")
    name = {"lbfgs": "L-BFGS", "torch-lbfgs": "torch L-BFGS (stacked)", "start": "no solve"}.get(method.split("[")[0], method)
    start = {
        "random": "random start",
        "front": "advancing front",
        "front-seq": "sequential front",
        "zero": "zero start",
        "dedicated": "dedicated start",
    }.get(init, init)
    params = method[len(method.split("[")[0]) :].strip("[]")
    return f"{name}, {start}" + (f" ({params})" if params else "")


def save_figure(fig, path, dpi: int) -> Path:
    """Write ``fig`` to ``path`` atomically (its folder created; the format from the suffix, png
    when there is none); returns the path."""
    from fftorch._io import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda fh: fig.savefig(fh, dpi=dpi, format=path.suffix.lstrip(".") or "png"))
    return path


def histogram_panel(ax, summary: dict, mesh: str, graph: str):
    """Draw the singularity-count histogram of ``mesh`` on ``graph`` of a
    :func:`fftorch.experiments.stats.summarize` summary into the axes ``ax``: every seeded run's
    distribution side by side, the seedless runs as vertical lines. Returns ``ax``."""
    groups = [g for g in summary["groups"] if g["mesh"] == mesh and g["graph"] == graph]
    seeded = [g for g in groups if g["n"] > 1]
    single = [g for g in groups if g["n"] == 1]
    width = 0.8 / max(len(seeded), 1)
    for k, g in enumerate(seeded):
        xs = np.array(list(g["histogram"].keys()), dtype=float)
        ys = np.array(list(g["histogram"].values()), dtype=float) / g["n"]
        ax.bar(xs - 0.4 + width * (k + 0.5), ys, width=width, label=f"{g['run']} (n={g['n']}, mean {g['mean']:.1f})")
    styles = ["--", ":", "-.", (0, (5, 1))]
    for k, g in enumerate(single):
        ax.axvline(g["mean"], color="black", linestyle=styles[k % len(styles)], linewidth=1.2, label=f"{g['run']}: {g['mean']:g}")
    ax.set_title(f"{mesh}, {graph} graph", fontsize=10)
    ax.set_xlabel("number of singularities")
    ax.set_ylabel("share of seeds")
    ax.legend(fontsize=7, frameon=False)
    return ax


def histogram_figure(summary: dict, mesh: str):
    """The histograms of ``mesh`` (:func:`histogram_panel`), its graphs side by side, as a
    :class:`~matplotlib.figure.Figure`."""
    kinds = list(dict.fromkeys(g["graph"] for g in summary["groups"] if g["mesh"] == mesh))
    fig, axes = new_figure(1, len(kinds), figsize=(5.2 * len(kinds), 3.4), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        histogram_panel(ax, summary, mesh, kind)
    fig.tight_layout()
    return fig


def draw_histograms(summary: dict, out_dir, *, fmt: str = "png", dpi: int = 130) -> list[Path]:
    """One histogram figure per mesh of a :func:`fftorch.experiments.stats.summarize` summary
    (:func:`histogram_figure`); returns the files (``out_dir/figures/hist_MESH.FMT``)."""
    out_dir = Path(out_dir)
    meshes = list(dict.fromkeys(g["mesh"] for g in summary["groups"]))
    return [save_figure(histogram_figure(summary, mesh), out_dir / "figures" / f"hist_{mesh}.{fmt}", dpi) for mesh in meshes]
