"""The study's four observations, judged per mesh and per graph on the rows of a sweep.

:func:`observations` turns the rows of the runs :data:`RUNS` into a flat list of verdicts, one per
observation, variant, mesh and graph::

    {"observation": 1, "variant": "front", "mesh": "duck_fine", "graph": "dual",
     "held": True, "numbers": {...}, "text": "front 9 (+9/-0) -> 9 ...", "criterion": "..."}

``observation`` is the study's number, in the study's order; ``held`` is ``True``, ``False`` or
``None`` (not applicable: the mesh has no hole, or a run the verdict needs is missing).
:func:`verdict_summary` counts them ("holds on 5 of 9"), so that a verdict never depends on which
meshes were chosen without saying so. ``docs/reproduce.md`` gives every criterion and why.

1. **Front start** (variants ``front``, the layer-synchronous front, and ``front-seq``, the
   sequential one): L-BFGS from the front ends with the topology (singularities by sign and the
   turning around every hole) of the dedicated field *or* of the dedicated field polished by
   L-BFGS (``lbfgs:dedicated``, a true local minimum). Exact comparisons: these runs have no seed.
   The numbers give the start's own count (``start:front``), the energies of all three, and say
   where the front reaches a lower energy than the polished dedicated field.
2. **Primal graph, random starts**: the mean count is within ``margin = max(2, 25%)`` of the
   yardstick (the polished dedicated count), shown by an equivalence test (TOST).
3. **Dual graph, random starts** (variant ``far``): the mean count exceeds the yardstick by more
   than the same margin (one-sided t test), and the dual graph's excess over its yardstick exceeds
   the primal graph's (Welch). Variant ``resolution``: on every coarse/fine pair of one shape the
   fine mesh's dual excess exceeds the coarse one's (Welch).
4. **Rotation around a hole** (variants ``zero``, ``front``, ``front-seq``): L-BFGS keeps the
   start's turning around every hole (:func:`fftorch.hole_turning`). Applicable where the start's
   turning differs from the yardstick's, i.e. where there is a wrong rotation to undo.

On a curved surface the turning around a hole is not defined (``docs/surfaces.md``): there the
twists (:func:`fftorch.twist`, one per hole, along fixed paths) stand for it in observations 1
and 4.

Observations 2 and 3 are statistical: all their tests form one family, Holm-adjusted
(:func:`fftorch.experiments.stats.holm`), and ``held`` is the adjusted p-value below 5%
(``False`` means "not shown at that level", the numbers give the interval). Random starts of two
graphs or two meshes share no draws, so those comparisons are unpaired (Welch); the intervals are
percentile bootstraps of the means (:mod:`fftorch.experiments.stats`).
"""

from __future__ import annotations

import numpy as np

from fftorch.experiments.stats import LEVEL, bootstrap_diff_ci, bootstrap_mean_ci, group_rows, holm, mean_test, tost, welch_test

__all__ = ["RUNS", "CLAIMS", "margin", "observations", "verdict_summary"]

#: The runs the observations read: the two yardsticks, the random starts, both fronts and the zero
#: start, each L-BFGS start beside its own field (``start:...``).
RUNS = (
    "dedicated",
    "lbfgs:dedicated",
    "lbfgs:random",
    "start:front",
    "lbfgs:front",
    "start:front-seq",
    "lbfgs:front-seq",
    "start:zero",
    "lbfgs:zero",
)

#: (observation, variant) -> (the study's claim, the criterion of ``held``).
CLAIMS = {
    (1, "front"): (
        "L-BFGS from the advancing front (layer by layer) gives the dedicated solver's topology",
        "the same singularities by sign and the same turning around every hole as the dedicated field or the polished one",
    ),
    (1, "front-seq"): (
        "L-BFGS from the sequential advancing front gives the dedicated solver's topology",
        "the same singularities by sign and the same turning around every hole as the dedicated field or the polished one",
    ),
    (2, "random"): (
        "Primal graph: L-BFGS from random starts finds a topology close to the dedicated one",
        "mean count within max(2, 25%) of the polished dedicated count (TOST, Holm-adjusted p < 0.05)",
    ),
    (3, "far"): (
        "Dual graph: L-BFGS from random starts stays far from the dedicated topology, worse than on the primal graph",
        "mean count above the polished dedicated count by more than max(2, 25%), and dual excess above primal excess "
        "(one-sided t and Welch tests, both Holm-adjusted p < 0.05)",
    ),
    (3, "resolution"): (
        "Dual graph: the failure grows with resolution",
        "the fine mesh's dual excess over its polished dedicated count above the coarse mesh's (Welch, Holm-adjusted p < 0.05)",
    ),
    (4, "zero"): (
        "L-BFGS cannot change the rotation of the field around a hole (zero start)",
        "the final turning around every hole equals the start's; applicable where the start's differs from the polished dedicated field's",
    ),
    (4, "front"): (
        "L-BFGS cannot change the rotation of the field around a hole (layer front)",
        "the final turning around every hole equals the start's; applicable where the start's differs from the polished dedicated field's",
    ),
    (4, "front-seq"): (
        "L-BFGS cannot change the rotation of the field around a hole (sequential front)",
        "the final turning around every hole equals the start's; applicable where the start's differs from the polished dedicated field's",
    ),
}

#: Significance level of the Holm family of observations 2 and 3.
ALPHA = 1 - LEVEL


def margin(count: int) -> float:
    """How far (in singularities) a mean count may lie from a yardstick of ``count`` and still be
    called close: ``max(2, 0.25 count)``."""
    return max(2.0, 0.25 * count)


def _around_holes(row):
    """The topology around the holes a row records: its turning around every hole, or on a curved
    surface, where the turning is not defined (the cell is empty but the mesh has holes), its
    twists; None where the file did not record the turning."""
    turning = row.get("hole_turning")
    if turning is None:
        return None
    return list(turning) if turning or not row.get("twist") else list(row["twist"])


def _field(row) -> dict:
    """The topology and energy of one seedless row."""
    return {
        "count": int(row["n_singularities"]),
        "positive": int(row["n_positive"]),
        "negative": int(row["n_negative"]),
        "hole_turning": _around_holes(row),
        "energy": float(row["energy"]),
    }


def _same_topology(a: dict, b: dict) -> bool:
    return (a["count"], a["positive"], a["negative"], a["hole_turning"]) == (b["count"], b["positive"], b["negative"], b["hole_turning"])


def _signed(f: dict) -> str:
    return f"{f['count']} (+{f['positive']}/-{f['negative']})"


def _turning(t) -> str:
    return "-" if not t else ";".join(f"{v:+d}" for v in t)


def _counts(rows) -> np.ndarray:
    return np.sort(np.array([r["n_singularities"] for r in rows], dtype=np.float64))


def observations(rows) -> list[dict]:
    """The verdicts of the four observations on sweep ``rows`` (see the module docstring), in the
    order observation, variant, mesh (first seen), graph."""
    groups = group_rows(rows)
    meshes = list(dict.fromkeys(r["mesh"] for r in rows))

    def one(mesh, graph, run):
        method, _, init = run.partition(":")
        g = groups.get((mesh, graph, method, init))
        return None if not g else _field(g[0])

    def yardstick(mesh, graph):
        """The polished dedicated field where it was run, else the raw one (or None), with its
        ``name``."""
        polished = one(mesh, graph, "lbfgs:dedicated")
        if polished is not None:
            return {**polished, "name": "polished dedicated"}
        raw = one(mesh, graph, "dedicated")
        return None if raw is None else {**raw, "name": "dedicated"}

    out = []

    def entry(obs, variant, mesh, graph, held, numbers, text):
        out.append({"observation": obs, "variant": variant, "mesh": mesh, "graph": graph, "held": held, "numbers": numbers, "text": text})

    # 1. the front start against both yardsticks
    for variant in ("front", "front-seq"):
        for mesh in meshes:
            for graph in ("primal", "dual"):
                start, final = one(mesh, graph, f"start:{variant}"), one(mesh, graph, f"lbfgs:{variant}")
                raw, polished = one(mesh, graph, "dedicated"), one(mesh, graph, "lbfgs:dedicated")
                if final is None or (raw is None and polished is None):
                    continue
                matches = [name for name, f in (("dedicated", raw), ("polished", polished)) if f is not None and _same_topology(final, f)]
                ref = polished or raw
                lower = final["energy"] < ref["energy"] * (1 - 1e-9)
                numbers = {"start": start, "final": final, "dedicated": raw, "polished": polished, "matches": matches, "lower_energy_than_polished": lower}
                text = (
                    (f"start {_signed(start)} -> " if start else "")
                    + f"{variant} {_signed(final)}, E {final['energy']:.1f}, turning {_turning(final['hole_turning'])}; "
                    + (f"dedicated {_signed(raw)}, E {raw['energy']:.1f}" if raw else "")
                    + (f"; polished {_signed(polished)}, E {polished['energy']:.1f}" if polished else "")
                    + (f"; matches {' and '.join(matches)}" if matches else "; matches neither")
                    + ("; the front reaches a LOWER energy than the polished dedicated field" if lower else "")
                )
                entry(1, variant, mesh, graph, bool(matches), numbers, text)

    # 2. and 3. random starts: one Holm family of tests
    tests = []  # (entry index, key in numbers of its raw p)

    def excess(mesh, graph):
        """The random starts' counts minus the yardstick's, and the yardstick."""
        g, y = groups.get((mesh, graph, "lbfgs", "random")), yardstick(mesh, graph)
        if not g or y is None:
            return None, None
        return _counts(g) - y["count"], y

    def random_case(mesh, graph, x, y, seed):
        """The numbers and text that observations 2 and 3 share for one mesh and graph."""
        m = margin(y["count"])
        lo, hi = bootstrap_mean_ci(x, rng=np.random.default_rng(seed))
        numbers = {
            "yardstick": y["count"],
            "yardstick_run": y["name"],
            "dedicated": (one(mesh, graph, "dedicated") or {}).get("count"),
            "seeds": int(x.size),
            "mean_excess": float(x.mean()),
            "ci_excess": [lo, hi],
            "margin": m,
        }
        text = f"random {x.mean() + y['count']:.2f} vs {y['name']} {y['count']} (excess {x.mean():+.2f} [{lo:+.2f}, {hi:+.2f}], margin {m:g})"
        return numbers, text

    for mesh in meshes:
        x, y = excess(mesh, "primal")
        if x is None:
            continue
        numbers, text = random_case(mesh, "primal", x, y, 2)
        numbers["share_reaching"] = float(np.mean(x <= 0))
        numbers["p_close"] = tost(x, np.zeros_like(x), margin=numbers["margin"])["p"]
        text += f"; {100 * numbers['share_reaching']:.0f}% of {x.size} seeds reach it"
        entry(2, "random", mesh, "primal", None, numbers, text)
        tests.append((len(out) - 1, "p_close"))

    for mesh in meshes:
        x, y = excess(mesh, "dual")
        if x is None:
            continue
        numbers, text = random_case(mesh, "dual", x, y, 3)
        numbers["p_far"] = mean_test(x, numbers["margin"], alternative="greater")
        xp, _ = excess(mesh, "primal")
        if xp is not None:
            dlo, dhi = bootstrap_diff_ci(x, xp, rng=np.random.default_rng(4))
            numbers.update(primal_mean_excess=float(xp.mean()), dual_minus_primal=float(x.mean() - xp.mean()), ci_dual_minus_primal=[dlo, dhi])
            numbers["p_worse_than_primal"] = welch_test(x, xp, alternative="greater")
            text += f"; excess dual - primal {x.mean() - xp.mean():+.2f} [{dlo:+.2f}, {dhi:+.2f}]"
        entry(3, "far", mesh, "dual", None, numbers, text)
        tests.append((len(out) - 1, "p_far"))
        if "p_worse_than_primal" in numbers:
            tests.append((len(out) - 1, "p_worse_than_primal"))

    for fine in meshes:
        if not fine.endswith("_fine") or fine.replace("_fine", "_coarse") not in meshes:
            continue
        coarse = fine.replace("_fine", "_coarse")
        xf, _ = excess(fine, "dual")
        xc, _ = excess(coarse, "dual")
        if xf is None or xc is None:
            continue
        lo, hi = bootstrap_diff_ci(xf, xc, rng=np.random.default_rng(5))
        numbers = {
            "coarse": coarse,
            "fine_mean_excess": float(xf.mean()),
            "coarse_mean_excess": float(xc.mean()),
            "fine_minus_coarse": float(xf.mean() - xc.mean()),
            "ci_fine_minus_coarse": [lo, hi],
            "p_grows": welch_test(xf, xc, alternative="greater"),
        }
        text = f"dual excess {xf.mean():+.2f} ({fine}) vs {xc.mean():+.2f} ({coarse}); difference {xf.mean() - xc.mean():+.2f} [{lo:+.2f}, {hi:+.2f}]"
        entry(3, "resolution", fine, "dual", None, numbers, text)
        tests.append((len(out) - 1, "p_grows"))

    if tests:  # an entry holds when every test it made survives Holm over the whole family
        adjusted = holm([out[i]["numbers"][k] for i, k in tests])
        for (i, k), p in zip(tests, adjusted):
            out[i]["numbers"][k + "_holm"] = float(p)
        for i in dict.fromkeys(i for i, _ in tests):
            keys = [k + "_holm" for j, k in tests if j == i]
            n = out[i]["numbers"]
            out[i]["held"] = all(n[k] < ALPHA for k in keys)
            out[i]["text"] += "; Holm p " + ", ".join(f"{n[k]:.2g}" for k in keys)

    # 4. the rotation around each hole
    for variant in ("zero", "front", "front-seq"):
        for mesh in meshes:
            for graph in ("primal", "dual"):
                start, final, y = one(mesh, graph, f"start:{variant}"), one(mesh, graph, f"lbfgs:{variant}"), yardstick(mesh, graph)
                if start is None or final is None or y is None:
                    continue
                holes = len(final["hole_turning"] or [])
                kept = start["hole_turning"] == final["hole_turning"]
                wrong = start["hole_turning"] != y["hole_turning"]
                held = kept if holes and wrong else None
                numbers = {"holes": holes, "start": start["hole_turning"], "final": final["hole_turning"], "yardstick": y["hole_turning"], "kept": kept}
                if not holes:
                    text = "no hole"
                else:
                    text = (
                        f"turning {_turning(start['hole_turning'])} (start) -> {_turning(final['hole_turning'])}; "
                        f"{y['name']} {_turning(y['hole_turning'])}; singularities {start['count']} -> {final['count']}"
                        + ("" if wrong else " (the start already turns as the dedicated field: nothing to undo)")
                    )
                entry(4, variant, mesh, graph, held, numbers, text)
    return out


def verdict_summary(entries) -> list[dict]:
    """One line per (observation, variant) of :func:`observations`: ``claim``, ``criterion``,
    ``held`` / ``cases`` (applicable cases) / ``not_applicable``, in :data:`CLAIMS` order."""
    out = []
    for (obs, variant), (claim, criterion) in CLAIMS.items():
        mine = [e for e in entries if e["observation"] == obs and e["variant"] == variant]
        applicable = [e for e in mine if e["held"] is not None]
        out.append(
            {
                "observation": obs,
                "variant": variant,
                "claim": claim,
                "criterion": criterion,
                "held": sum(bool(e["held"]) for e in applicable),
                "cases": len(applicable),
                "not_applicable": len(mine) - len(applicable),
            }
        )
    return out
