"""``fftorch reproduce``: the study on the shipped models and domains, from sweep to ``report.md``.

:func:`reproduce` runs the sweep of :data:`RUNS` on :data:`MESHES` (or any mesh files; resumable:
rerun the same command after an interruption), writes the statistics (``summary.json``,
``summary.md``), the study's observations judged per mesh and graph
(:func:`fftorch.experiments.observations.observations`, to ``observations.json``), the histograms
and the field figures, and ends with ``report.md``: the verdicts counted ("holds on 5 of 9"),
every case with its numbers, the figures and the tables.
"""

from __future__ import annotations

import time
from pathlib import Path

from fftorch.experiments.observations import RUNS, observations, verdict_summary
from fftorch.experiments.stats import summarize, summary_markdown, write_summary

__all__ = ["MESHES", "RUNS", "reproduce", "observations", "observation_lines", "report_markdown"]

#: The default meshes: the shipped models of the study's figures (rocker, Fig. 1; duck coarse and
#: fine, Fig. 2; ring coarse and fine, Fig. 3) and the project's domains with holes, each at two
#: resolutions (a gear with a hole, a plate with four holes, annuli of radius ratios 0.3 and 0.7),
#: on which no default of the package was chosen.
MESHES = (
    "rocker_coarse",
    "duck_coarse",
    "duck_fine",
    "ring_coarse",
    "ring_fine",
    "gear_coarse",
    "gear_fine",
    "plate_coarse",
    "plate_fine",
    "annulus030_coarse",
    "annulus030_fine",
    "annulus070_coarse",
    "annulus070_fine",
)


def _held(h) -> str:
    return "n/a" if h is None else ("✔" if h else "✘")


def observation_lines(entries: list[dict], level: str = "###") -> list[str]:
    """The verdicts of :func:`observations` as markdown: the table counted per observation, then
    every case with its numbers (sections of ``level``)."""
    lines = ["| # | observation | criterion | holds on |", "|---|---|---|---|"]
    verdicts = verdict_summary(entries)
    for v in verdicts:
        na = f" ({v['not_applicable']} n/a)" if v["not_applicable"] else ""
        holds = f"{v['held']} of {v['cases']}{na}" if v["cases"] else f"not measured{na}"
        lines.append(f"| {v['observation']} ({v['variant']}) | {v['claim']} | {v['criterion']} | **{holds}** |")
    for v in verdicts:
        mine = [e for e in entries if (e["observation"], e["variant"]) == (v["observation"], v["variant"])]
        if not mine:
            continue
        lines += ["", f"{level} {v['observation']} ({v['variant']}): {v['claim']}", "", "| mesh | graph | held | measured |", "|---|---|---|---|"]
        lines += [f"| {e['mesh']} | {e['graph']} | {_held(e['held'])} | {e['text']} |" for e in mine]
    return lines


def report_markdown(summary: dict, entries: list[dict], figures: dict, meta: dict) -> str:
    """``report.md``: header, the verdicts counted per observation, every case, figures, then the
    summary tables."""
    lines = [
        "# fftorch reproduce: Inappropriate use of L-BFGS, illustrated on frame field design",
        "",
        f"Meshes: {', '.join(meta['meshes'])}; graphs primal and dual; runs {', '.join(meta['runs'])}; "
        f"{meta['seeds']} random seeds (from {meta['seed_offset']}); {meta['dtype']} on {meta['device']}. "
        f"Total {meta['seconds']:.1f} s (sweep {meta['sweep_seconds']:.1f} s).",
        "",
        f"Reproduce with: `{meta['command']}`",
        "",
        "## The study's observations",
        "",
        "Each observation is judged per mesh and graph (the criteria: `docs/reproduce.md`); a case is "
        "not applicable where the mesh lacks what the observation needs (a hole). Observations 2 and 3 "
        "are one family of tests, Holm-adjusted. Every verdict is also in `observations.json`.",
        "",
    ]
    lines += observation_lines(entries)
    lines += ["", "## Figures", ""]
    for mesh, files in figures.items():
        lines += [f"### {mesh}", ""]
        lines += [f"![{Path(f).stem}]({Path(f).relative_to(meta['out']).as_posix()})" for f in files]
        lines.append("")
    body = summary_markdown(summary).split("\n", 2)[2]  # drop its title
    lines += ["## Statistics", "", body]
    return "\n".join(lines)


def reproduce(
    out="results",
    *,
    seeds: int = 64,
    seed_offset: int = 0,
    batch: int = 64,
    device="cpu",
    dtype: str = "float64",
    meshes=MESHES,
    runs=RUNS,
    fmt: str = "png",
    backend: str = "auto",
    progress: bool = False,
    command: str = "fftorch reproduce",
    log=print,
) -> Path:
    """Run the study into ``out`` and return the path of ``report.md`` (see the module docstring).

    ``backend``: the L-BFGS backend of the ``lbfgs`` runs (:func:`fftorch.experiments.sweep.sweep`;
    each row records the one it used).
    """
    import torch

    from fftorch.data import resolve_mesh_path
    from fftorch.experiments.figures import draw_fields, draw_histograms
    from fftorch._io import atomic_json, atomic_text
    from fftorch.experiments.config import SweepConfig
    from fftorch.experiments.rows import read_rows
    from fftorch.experiments.sweep import sweep

    t0 = time.perf_counter()
    out = Path(out)
    device = torch.device(device)
    paths = [resolve_mesh_path(m) for m in meshes]
    config = SweepConfig(meshes=paths, runs=runs, seeds=seeds, seed_offset=seed_offset, dtype=dtype, device_type=device.type)
    for _ in sweep(config, out, batch=batch, device=device, backend=backend, progress=progress):
        pass
    sweep_seconds = time.perf_counter() - t0
    log(f"sweep done in {sweep_seconds:.1f} s")
    rows = read_rows(out)
    summary = summarize(rows)
    write_summary(out, summary)
    entries = observations(rows)
    atomic_json(out / "observations.json", entries)
    hists = {p.stem[len("hist_") :]: p for p in draw_histograms(summary, out, fmt=fmt)}
    figures = {}
    for mesh in config.mesh_names:
        figures[mesh] = [draw_fields(out, mesh, fmt=fmt), hists[mesh]]
    seconds = time.perf_counter() - t0
    meta = {
        "meshes": list(config.mesh_names),
        "runs": [r.text for r in config.runs],
        "seeds": seeds,
        "seed_offset": seed_offset,
        "dtype": dtype,
        "device": str(device),
        "seconds": seconds,
        "sweep_seconds": sweep_seconds,
        "command": command,
        "out": out,
    }
    report = out / "report.md"
    atomic_text(report, report_markdown(summary, entries, figures, meta) + "\n")
    log(f"wrote {report} ({seconds:.1f} s in all)")
    return report
