"""Figures: the study's grid of cross fields, and histograms of singularity counts.

* :func:`draw_fields` draws, for one mesh of a finished sweep, rows primal and dual and one column
  per run (dedicated, L-BFGS from a random start, from the front, and for a ring also from zero):
  a cross at every node (thinned to about ``max_crosses`` on dense meshes, one per grid cell),
  singularities as markers by sign (+1/4 red discs, -1/4 blue squares, larger for |index| > 1/4),
  the mesh boundary outlined, and a caption with the energy and the singularity count.
* :func:`draw_histograms` draws, per mesh, the distribution of singularity counts of every seeded
  run side by side, primal and dual, with the seedless runs (dedicated, front, zero) as lines.

matplotlib is used with the Agg backend (files only, no screen).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["draw_fields", "draw_histograms", "default_columns", "representative_seed", "FORMATS"]

FORMATS = ("png", "pdf", "svg")
MAX_CROSSES = 700
POSITIVE, NEGATIVE = "#d62728", "#1f77b4"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def default_columns(mesh: str, runs: list[str]) -> list[str]:
    """The study's columns present in ``runs``: dedicated, lbfgs:random, lbfgs:front, and for a
    ring or annulus (the study's third figure) also lbfgs:zero."""
    wanted = ["dedicated", "lbfgs:random", "lbfgs:front"]
    if "ring" in mesh.lower() or "annulus" in mesh.lower():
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
    from fftorch.mesh.validate import signed_areas
    from fftorch.mesh.generate import _boundary_loops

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
    """Draw the study's grid for ``mesh`` of the finished sweep in ``out_dir``; returns the file.

    Args:
        columns: run texts (default :func:`default_columns`).
        seed: the seed shown for seeded runs (default: the median-count seed of each run).
        fmt: ``png``, ``pdf`` or ``svg`` (used when ``path`` is None:
            ``out_dir/figures/fields_MESH.FMT``).
    """
    from fftorch.graph import build_graph
    from fftorch.experiments.sweep import SweepError, config_from_folder, load_fields, load_mesh_copy, parse_run

    if fmt not in FORMATS:
        raise SweepError(f'invalid figure format "{fmt}", expected one of {", ".join(FORMATS)}')
    out_dir = Path(out_dir)
    config = config_from_folder(out_dir)
    if mesh not in config.mesh_names:
        raise SweepError(f'{out_dir}: no mesh "{mesh}" in this sweep (meshes: {", ".join(config.mesh_names)})')
    runs = [r.text for r in config.runs]
    columns = [parse_run(c).text for c in columns] if columns else default_columns(mesh, runs)
    missing = [c for c in columns if c not in runs]
    if missing or not columns:
        raise SweepError(f"{out_dir}: runs {', '.join(missing) or '(none)'} not in this sweep (runs: {', '.join(runs)})")
    m = load_mesh_copy(out_dir, mesh)
    plt = _plt()
    rows = list(config.graphs)
    extent = m.vertices[:, :2].max(0) - m.vertices[:, :2].min(0)
    aspect = float(np.clip(extent[1] / max(extent[0], 1e-12), 0.3, 2.0))
    width = 4.2 if aspect < 0.7 else 3.6
    fig, axes = plt.subplots(len(rows), len(columns), figsize=(width * len(columns), (width * aspect + 0.7) * len(rows) + 0.5), squeeze=False)
    for i, kind in enumerate(rows):
        layout = _layout(build_graph(m, kind), m, max_crosses)
        for j, col in enumerate(columns):
            f = load_fields(out_dir, mesh, kind, col)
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
            _panel(axes[i, j], layout, f["theta"][k], f["sing_cycle"][sel], idx, caption)
            if i == 0:
                axes[i, j].set_title(_column_title(col), fontsize=10)
            if j == 0:
                axes[i, j].set_ylabel(f"{kind} graph", fontsize=10)
    handles, labels = [], []
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    if handles:
        order = sorted(range(len(labels)), key=lambda k: labels[k] != "+1/4")
        fig.legend([handles[k] for k in order], [labels[k] for k in order], loc="upper right", fontsize=8, frameon=False)
    fig.suptitle(f"{mesh}: cross fields and singularities", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    if path is None:
        path = out_dir / "figures" / f"fields_{mesh}.{fmt}"
    return _save(fig, path, dpi)


def _column_title(run: str) -> str:
    if run == "dedicated":
        return "dedicated solver"
    method, _, init = run.partition(":")
    name = {"lbfgs": "L-BFGS", "torch-lbfgs": "torch L-BFGS (stacked)"}.get(method.split("[")[0], method)
    start = {"random": "random start", "front": "advancing front", "zero": "zero start", "dedicated": "dedicated start"}.get(init, init)
    params = method[len(method.split("[")[0]) :].strip("[]")
    return f"{name}, {start}" + (f" ({params})" if params else "")


def _save(fig, path: Path, dpi: int) -> Path:
    """Write ``fig`` to ``path`` atomically (its folder created), close it, return the path."""
    from fftorch._io import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda fh: fig.savefig(fh, dpi=dpi, format=path.suffix.lstrip(".") or "png"))
    _plt().close(fig)
    return path


def draw_histograms(summary: dict, out_dir, *, fmt: str = "png", dpi: int = 130) -> list[Path]:
    """One histogram figure per mesh of a :func:`fftorch.stats.summarize` summary; returns the files
    (``out_dir/figures/hist_MESH.FMT``)."""
    plt = _plt()
    out_dir = Path(out_dir)
    paths = []
    meshes = list(dict.fromkeys(g["mesh"] for g in summary["groups"]))
    for mesh in meshes:
        groups = [g for g in summary["groups"] if g["mesh"] == mesh]
        kinds = list(dict.fromkeys(g["graph"] for g in groups))
        fig, axes = plt.subplots(1, len(kinds), figsize=(5.2 * len(kinds), 3.4), squeeze=False)
        for ax, kind in zip(axes[0], kinds):
            seeded = [g for g in groups if g["graph"] == kind and g["n"] > 1]
            single = [g for g in groups if g["graph"] == kind and g["n"] == 1]
            width = 0.8 / max(len(seeded), 1)
            for k, g in enumerate(seeded):
                xs = np.array(list(g["histogram"].keys()), dtype=float)
                ys = np.array(list(g["histogram"].values()), dtype=float) / g["n"]
                ax.bar(xs - 0.4 + width * (k + 0.5), ys, width=width, label=f"{g['run']} (n={g['n']}, mean {g['mean']:.1f})")
            styles = ["--", ":", "-.", (0, (5, 1))]
            for k, g in enumerate(single):
                ax.axvline(g["mean"], color="black", linestyle=styles[k % len(styles)], linewidth=1.2, label=f"{g['run']}: {g['mean']:g}")
            ax.set_title(f"{mesh}, {kind} graph", fontsize=10)
            ax.set_xlabel("number of singularities")
            ax.set_ylabel("share of seeds")
            ax.legend(fontsize=7, frameon=False)
        fig.tight_layout()
        paths.append(_save(fig, out_dir / "figures" / f"hist_{mesh}.{fmt}", dpi))
    return paths
