"""``fftorch reproduce``: the study on the shipped models, from sweep to ``report.md``.

:func:`reproduce` runs the sweep (resumable: rerun the same command after an interruption),
writes the statistics (``summary.json``, ``summary.md``), the histograms and the field figures,
and ends with ``report.md``: the figures, the tables, and the study's observations
(:func:`observations`), each with its measured numbers, the criterion used, and whether it held.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from fftorch.experiments.stats import bootstrap_diff_ci, group_rows, summarize, summary_markdown, write_summary

__all__ = ["MESHES", "RUNS", "reproduce", "observations"]

#: The shipped models of the study's figures: rocker (Fig. 1), duck coarse and fine (Fig. 2), ring (Fig. 3).
MESHES = ("rocker_coarse", "duck_coarse", "duck_fine", "ring_coarse")
RUNS = ("dedicated", "lbfgs:random", "lbfgs:front", "lbfgs:zero")


def _signed(row) -> tuple:
    return (row["n_singularities"], row["n_positive"], row["n_negative"])


def _close(mean: float, dedicated: int) -> bool:
    return abs(mean - dedicated) <= max(2.0, 0.25 * dedicated)


def observations(rows, summary: dict | None = None) -> list[dict]:
    """The study's observations measured on sweep rows (runs of :data:`RUNS`).

    Each entry: ``claim``, ``criterion``, ``cases`` (one line of numbers per mesh/graph, with its
    own verdict) and ``held`` (``"yes"``, ``"no"`` or ``"partly"``; ``None`` when the rows lack
    the runs it needs).
    """
    rows = list(rows)
    summary = summary or summarize(rows)
    groups = group_rows(rows)
    described = {(g["mesh"], g["graph"], g["method"], g["init"]): g for g in summary["groups"]}
    meshes = list(dict.fromkeys(r["mesh"] for r in rows))

    def ded(mesh, kind):
        g = described.get((mesh, kind, "dedicated", ""))
        return None if g is None else int(g["mean"])

    def observation(claim, criterion, cases):
        flags = [c["held"] for c in cases]
        held = None if not flags else ("yes" if all(flags) else ("no" if not any(flags) else "partly"))
        return {"claim": claim, "criterion": criterion, "cases": cases, "held": held}

    out = []
    # 1. primal, random starts: close to the dedicated topology
    cases = []
    for mesh in meshes:
        g, d = described.get((mesh, "primal", "lbfgs", "random")), ded(mesh, "primal")
        if g is None or d is None:
            continue
        cases.append(
            {
                "case": f"{mesh} primal",
                "numbers": f"random {g['mean']:.2f} [{g['ci_mean'][0]:.2f}, {g['ci_mean'][1]:.2f}] vs dedicated {d}; "
                f"{100 * g['share_dedicated']:.0f}% of {g['n']} seeds reach it",
                "held": _close(g["mean"], d),
            }
        )
    out.append(
        observation(
            "Primal graph: L-BFGS from random starts finds a topology close to the dedicated solver's",
            "mean singularity count within max(2, 25%) of the dedicated count",
            cases,
        )
    )
    # 2. dual, random starts: far from it, and worse than primal
    cases = []
    dvp = {(c["mesh"], c["run"]): c for c in summary["comparisons"]["dual_vs_primal"]}
    vsd = {(c["mesh"], c["graph"], c["run"]): c for c in summary["comparisons"]["vs_dedicated"]}
    for mesh in meshes:
        g, d = described.get((mesh, "dual", "lbfgs", "random")), ded(mesh, "dual")
        c, v = dvp.get((mesh, "lbfgs:random")), vsd.get((mesh, "dual", "lbfgs:random"))
        if g is None or d is None or c is None or v is None:
            continue
        far = v["ci_diff"][0] > max(2.0, 0.25 * d) and c["ci_diff"][0] > 0
        cases.append(
            {
                "case": f"{mesh} dual",
                "numbers": f"random {g['mean']:.2f} vs dedicated {d} (excess {v['diff']:+.2f} [{v['ci_diff'][0]:+.2f}, {v['ci_diff'][1]:+.2f}]); "
                f"dual - primal {c['diff']:+.2f} [{c['ci_diff'][0]:+.2f}, {c['ci_diff'][1]:+.2f}]",
                "held": far,
            }
        )
    out.append(
        observation(
            "Dual graph: L-BFGS from random starts stays far from the dedicated topology (and worse than on the primal graph)",
            "the interval of (dual count - dedicated) lies above max(2, 25%), and the interval of dual - primal above 0",
            cases,
        )
    )
    # 3. worse on the finer mesh (duck fine vs coarse)
    cases = []
    pairs = [(m, m.replace("_coarse", "_fine")) for m in meshes if m.endswith("_coarse") and m.replace("_coarse", "_fine") in meshes]
    for coarse, fine in pairs:
        a, b = groups.get((fine, "dual", "lbfgs", "random")), groups.get((coarse, "dual", "lbfgs", "random"))
        da, db = ded(fine, "dual"), ded(coarse, "dual")
        if not a or not b or da is None or db is None:
            continue
        xa = np.array([r["n_singularities"] for r in a], float) - da
        xb = np.array([r["n_singularities"] for r in b], float) - db
        lo, hi = bootstrap_diff_ci(xa, xb, rng=np.random.default_rng(3))
        cases.append(
            {
                "case": f"{fine} vs {coarse} dual",
                "numbers": f"excess over dedicated {xa.mean():+.2f} (fine) vs {xb.mean():+.2f} (coarse); "
                f"difference {xa.mean() - xb.mean():+.2f} [{lo:+.2f}, {hi:+.2f}]",
                "held": lo > 0,
            }
        )
    out.append(
        observation(
            "Dual graph: the failure grows with resolution (more excess singularities on the fine duck)",
            "interval of (fine excess - coarse excess) above 0",
            cases,
        )
    )
    # 4. front start equal to dedicated
    cases = []
    for mesh in meshes:
        for kind in ("primal", "dual"):
            g, d = described.get((mesh, kind, "lbfgs", "front")), described.get((mesh, kind, "dedicated", ""))
            if g is None or d is None:
                continue
            same_twist = list(g["twist_histogram"]) == list(d["twist_histogram"])
            fr, de = _signed(groups[(mesh, kind, "lbfgs", "front")][0]), _signed(groups[(mesh, kind, "dedicated", "")][0])
            similar = "" if fr == de else (" (similar: within max(2, 25%))" if _close(g["mean"], int(d["mean"])) else " (not similar)")
            cases.append(
                {
                    "case": f"{mesh} {kind}",
                    "numbers": f"front {fr[0]} (+{fr[1]}/-{fr[2]}) vs dedicated {de[0]} (+{de[1]}/-{de[2]}) singularities{similar}; "
                    f"twist {list(g['twist_histogram'])[0] or '-'} vs {list(d['twist_histogram'])[0] or '-'}",
                    "held": fr == de and same_twist,
                }
            )
    out.append(
        observation(
            "L-BFGS from the advancing front gives the dedicated solver's topology",
            "the same singularities count, by sign, and the same twist as the dedicated solution (cases within max(2, 25%) are marked similar)",
            cases,
        )
    )
    # 5. ring: L-BFGS from zero keeps the wrong global topology
    cases = []
    for mesh in meshes:
        if "ring" not in mesh and "annulus" not in mesh:
            continue
        for kind in ("primal", "dual"):
            g, d = described.get((mesh, kind, "lbfgs", "zero")), described.get((mesh, kind, "dedicated", ""))
            if g is None or d is None:
                continue
            differs = int(g["mean"]) > int(d["mean"])
            cases.append(
                {
                    "case": f"{mesh} {kind}",
                    "numbers": f"zero start {int(g['mean'])} singularities, twist {list(g['twist_histogram'])[0] or '-'}; "
                    f"dedicated {int(d['mean'])}, twist {list(d['twist_histogram'])[0] or '-'}",
                    "held": differs,
                }
            )
    out.append(
        observation(
            "Ring: L-BFGS from the zero field cannot undo its global topology: the constant field's missing rotation "
            "around the hole stays as singularities near both boundaries (docs/topology.md section 5)",
            "the zero start ends with more singularities than the dedicated solution (the twist along the "
            "hole-to-outside path is reported too; it is the same for both starts)",
            cases,
        )
    )
    return out


def report_markdown(summary: dict, obs: list[dict], figures: dict, meta: dict) -> str:
    """``report.md``: header, observations table, figures, then the summary tables."""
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
        "| observation | criterion | held | measured |",
        "|---|---|---|---|",
    ]
    for o in obs:
        measured = "<br>".join(f"{'✔' if c['held'] else '✘'} {c['case']}: {c['numbers']}" for c in o["cases"]) or "(not measured)"
        lines.append(f"| {o['claim']} | {o['criterion']} | **{o['held'] or 'n/a'}** | {measured} |")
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
    from fftorch._io import atomic_text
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
    obs = observations(rows, summary)
    summary["observations"] = obs
    write_summary(out, summary)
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
    atomic_text(report, report_markdown(summary, obs, figures, meta) + "\n")
    log(f"wrote {report} ({seconds:.1f} s in all)")
    return report
