"""``fftorch study pairs``: does a planted +1/4, -1/4 pair cancel under L-BFGS, as a function of its
separation, on the primal and the dual graph?

The study's explanation says that singularities which could cancel are harder to remove on the
dual graph, where each spreads its curvature over about 6 cycle edges instead of 3. This study
tests it under control:

* **Domain.** The disk outline (:func:`fftorch.mesh.generate_mesh` ``"disk"``, radius 1) meshed at
  edge length ``edge_length`` (default 0.03: about 4.1k vertices, 8.1k triangles); ``h`` is the
  mean mesh edge length and distances ``d`` are in units of ``h`` on both graphs.
* **Reference.** On each graph the dedicated field ``theta_ded`` (smooth; on the disk only the 4
  boundary-forced +1/4 singularities) and ``ref``, L-BFGS from ``theta_ded`` (its local minimum).
* **Placements.** Placement ``k`` at distance ``d`` draws (NumPy generator seeded
  ``[seed, k, round(1000 d)]``, so a placement does not depend on the other distances) a
  midpoint uniform in the disk and a direction uniform in ``[0, 2 pi)``; ``p+`` and ``p-`` sit
  ``d h / 2`` either side. Draws are repeated (vectorised) until both points are at least
  ``BOUNDARY_MARGIN h`` inside the boundary and at least ``SINGULARITY_MARGIN h`` from every
  singularity of ``theta_ded`` and of ``ref`` on either graph. The same points are used on both
  graphs (paired).
* **Start.** ``theta0 = theta_ded + (arg(z - p+) - arg(z - p-)) / 4`` at the node positions
  (boundary nodes kept at their fixed angle). A start is *valid* when it has exactly the pair
  added to ``theta_ded``'s singularities: count ``+2``, a +1 quarter-turn cycle within
  ``PLANT_RADIUS h`` of ``p+`` and a -1 one within ``PLANT_RADIUS h`` of ``p-``. Invalid
  placements (at small ``d`` the two points can fall in one cycle) are kept in ``pairs.csv`` and
  left out of the probabilities, counted.
* **Outcome.** L-BFGS (``LBFGSOptions()`` defaults; the native backend where available) from
  ``theta0[:, free]``. The pair has *cancelled* when the final field has ``ref``'s count and
  number of negative singularities and no singularity within ``CANCEL_RADIUS h`` of ``p+`` or
  ``p-``; it is *kept* when a +1 within ``CANCEL_RADIUS h`` of ``p+`` and a -1 within
  ``CANCEL_RADIUS h`` of ``p-`` remain; else *other*.
* **Statistics.** Per graph and distance, the cancellation probability with a Wilson 95%
  interval. The distance ``d50`` where it crosses 0.5 comes from a logistic fit of the outcome on
  ``log d`` (a small ridge keeps it finite under perfect separation); ``NaN`` when the fitted curve
  does not fall through 0.5 within ``[d_min / 2, 2 d_max]``; a curve at or above 0.5 at every
  distance has its d50 beyond ``d_max``, which bounds the ratio on one side. The ratio ``d50(dual) / d50(primal)``
  has a percentile interval from a paired bootstrap (placements resampled within each distance,
  the same indices on both graphs); an interval is given only where the crossing is defined in at
  least 90% of the resamples.
"""

from __future__ import annotations

import csv
import io
import math
import time
from pathlib import Path

import numpy as np

from fftorch._io import atomic_json, atomic_text

__all__ = [
    "DISTANCES",
    "PLACEMENTS",
    "EDGE_LENGTH",
    "COLUMNS",
    "wilson",
    "disk_mesh",
    "place_pairs",
    "plant_pair",
    "near",
    "fit_d50",
    "run_pairs",
]

DISTANCES = (1, 2, 3, 4, 6, 8, 12, 16, 24)
PLACEMENTS = 48
EDGE_LENGTH = 0.03
BOOTSTRAP = 2000
BOUNDARY_MARGIN = 4.0
SINGULARITY_MARGIN = 5.0
PLANT_RADIUS = 1.5
CANCEL_RADIUS = 3.0
RIDGE = 1e-3
COLUMNS = ("graph", "d", "placement", "plus_x", "plus_y", "minus_x", "minus_y", "valid", "start_count",
           "count", "n_negative", "energy", "iterations", "converged", "outcome", "cancelled")


def wilson(k, n, z: float = 1.959963984540054):
    """Wilson score interval ``(lo, hi)`` of a binomial proportion ``k / n`` (arrays broadcast;
    ``(nan, nan)`` where ``n == 0``)."""
    k = np.asarray(k, dtype=float)
    n = np.asarray(n, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        p = k / n
        den = 1 + z * z / n
        mid = (p + z * z / (2 * n)) / den
        half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return mid - half, mid + half


def disk_mesh(edge_length: float = EDGE_LENGTH):
    """The disk outline meshed at ``edge_length`` (a :class:`fftorch.Mesh`)."""
    from fftorch.mesh import generate_mesh, mesh_from_arrays

    v, f = generate_mesh("disk", edge_length)
    return mesh_from_arrays(v, f, source=f"disk (h={edge_length})")


def mean_edge_length(mesh) -> float:
    f = mesh.faces
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    return float(np.linalg.norm(mesh.vertices[e[:, 0]] - mesh.vertices[e[:, 1]], axis=1).mean())


def place_pairs(separation: float, keys, *, centre, radius: float, inner: float, avoid: np.ndarray, margin: float, seed: int = 0):
    """Points ``p+`` and ``p-`` ``[K, 2]`` (one pair per key ``k``, see the module docstring):
    ``separation`` apart, both within ``inner`` of ``centre`` and at least ``margin`` from every
    point of ``avoid [A, 2]``. ``radius`` is the disk's (midpoints are drawn in it)."""
    plus, minus = [], []
    for k in keys:  # one generator per placement (a few dozen): not a hot path
        rng = np.random.default_rng([seed, int(k), int(round(1000 * separation))])
        for _ in range(100):  # 256 candidates per round, the first valid one kept
            r = radius * np.sqrt(rng.random(256))
            a = 2 * math.pi * rng.random(256)
            phi = 2 * math.pi * rng.random(256)
            mid = centre + np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
            u = 0.5 * separation * np.stack([np.cos(phi), np.sin(phi)], axis=1)
            pp, pm = mid + u, mid - u
            ok = (np.linalg.norm(pp - centre, axis=1) <= inner) & (np.linalg.norm(pm - centre, axis=1) <= inner)
            if len(avoid):
                for p in (pp, pm):
                    ok &= np.linalg.norm(p[:, None, :] - avoid[None], axis=2).min(axis=1) >= margin
            if ok.any():
                i = int(np.argmax(ok))
                plus.append(pp[i])
                minus.append(pm[i])
                break
        else:
            raise ValueError(f"pairs: no placement {separation:.3g} apart fits inside radius {inner:.3g} away from the singularities")
    return np.array(plus), np.array(minus)


def plant_pair(graph, base, p_plus, p_minus):
    """``base [N]`` with a +1/4 vortex at each ``p_plus [B, 2]`` and a -1/4 one at ``p_minus``
    (``[B, N]``, the graph's dtype and device; boundary nodes at their fixed angle)."""
    import torch

    pos = graph.pos.double().cpu()
    pp = torch.as_tensor(np.asarray(p_plus), dtype=torch.float64)
    pm = torch.as_tensor(np.asarray(p_minus), dtype=torch.float64)

    def arg(p):  # [B, N]
        d = pos[None] - p[:, None]
        return torch.atan2(d[..., 1], d[..., 0])

    theta = base.double().cpu()[None] + (arg(pp) - arg(pm)) / 4
    theta = theta.to(dtype=graph.dtype, device=graph.device)
    return torch.where(graph.boundary, graph.boundary_angle, theta)


def near(sing, points, radius: float, sign: int = 0):
    """bool ``[B]``: field ``b`` of ``sing`` has a singularity (of index sign ``sign``; 0: any)
    within ``radius`` of ``points[b]`` (``[B, 2]``)."""
    import torch

    cp = sing.cycle_pos.double().cpu()
    pts = torch.as_tensor(np.asarray(points), dtype=torch.float64)
    close = torch.cdist(pts, cp) <= radius  # [B, C]
    idx = sing.index.cpu()
    hit = (idx > 0) if sign > 0 else (idx < 0) if sign < 0 else (idx != 0)
    return (close & hit).any(dim=1).numpy()


def _lbfgs(graph, theta0):
    """L-BFGS from the full fields ``theta0 [B, N]``: (final fields, OptimizeResult)."""
    from fftorch.solvers.dispatch import lbfgs_from

    return lbfgs_from(graph, theta0)


def fit_d50(d, k, n, d_range):
    """Logistic fits ``p = 1 / (1 + exp(-(a + b log d)))`` to counts ``k``, ``n`` (``[R, D]`` or
    ``[D]``, vectorised over rows R) and the distances where they cross 0.5, ``exp(-a / b)`` (NaN
    where ``b >= 0`` or the crossing is outside ``d_range``)."""
    k = np.atleast_2d(np.asarray(k, dtype=float))
    n = np.atleast_2d(np.asarray(n, dtype=float))
    x = np.log(np.asarray(d, dtype=float))[None].repeat(k.shape[0], 0)
    beta = np.zeros((k.shape[0], 2))
    X = np.stack([np.ones_like(x), x], axis=2)  # [R, D, 2]
    for _ in range(60):  # Newton steps with a ridge, vectorised over rows
        eta = beta[:, 0:1] + beta[:, 1:2] * x
        p = 1 / (1 + np.exp(-eta))
        w = n * p * (1 - p)
        g = np.einsum("rdi,rd->ri", X, k - n * p) - RIDGE * beta
        H = np.einsum("rdi,rd,rdj->rij", X, w, X) + RIDGE * np.eye(2)
        step = np.linalg.solve(H, g[..., None])[..., 0]
        beta = beta + np.clip(step, -5, 5)
    a, b = beta[:, 0], beta[:, 1]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        d50 = np.exp(-a / b)
    lo, hi = d_range
    return np.where((b < 0) & (d50 >= lo) & (d50 <= hi), d50, np.nan)


def _csv_text(rows) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def _ci_text(x, lo, hi, digits=2) -> str:
    if not np.isfinite(x):
        return "no crossing in range"
    f = lambda v: f"{v:.{digits}f}" if np.isfinite(v) else "?"
    return f"{f(x)} [{f(lo)}, {f(hi)}]"


def run_pairs(
    out,
    *,
    distances=DISTANCES,
    placements: int = PLACEMENTS,
    edge_length: float = EDGE_LENGTH,
    seed: int = 0,
    bootstrap: int = BOOTSTRAP,
    log=print,
) -> Path:
    """Run the pairs study into ``out`` (``pairs.csv``, ``pairs.json``, ``pairs.md``); returns the
    path of ``pairs.md``. Float64 graphs on the CPU; see the module docstring for every definition."""
    import fftorch

    distances = tuple(sorted({float(d) for d in distances}))
    if not distances or any(not (0 < d < math.inf) for d in distances):
        raise ValueError(f"pairs: distances must be positive numbers, got {distances}")
    if placements < 1:
        raise ValueError(f"pairs: placements must be >= 1, got {placements}")
    if bootstrap < 1:
        raise ValueError(f"pairs: bootstrap must be >= 1, got {bootstrap}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    mesh = disk_mesh(edge_length)
    h = mean_edge_length(mesh)
    graphs, ref = {}, {}
    for kind in ("primal", "dual"):
        g = fftorch.build_graph(mesh, kind)
        ded = fftorch.solve(g, "dedicated").theta[0]
        theta_ref, _ = _lbfgs(g, ded[None])
        s_ded, s_ref = fftorch.singularities(ded, g), fftorch.singularities(theta_ref, g)
        graphs[kind] = g
        ref[kind] = dict(theta=ded, ded=s_ded, ref=s_ref, count=int(s_ref.count[0]), n_negative=int(s_ref.n_negative[0]),
                         ded_count=int(s_ded.count[0]))
    bverts = mesh.vertices[graphs["primal"].boundary.cpu().numpy()]  # the primal boundary nodes are the mesh's
    centre = bverts.mean(axis=0)
    radius = float(np.linalg.norm(bverts - centre, axis=1).mean())
    avoid = np.concatenate([r[s].of_seed(0)[0].double().cpu().numpy() for r in ref.values() for s in ("ded", "ref")])
    log(f"pairs: disk h={h:.4f} ({mesh.n_vertices} vertices, {mesh.n_faces} triangles); reference counts "
        + ", ".join(f"{k} dedicated {r['ded_count']} polished {r['count']}" for k, r in ref.items()))
    keys = np.arange(placements)
    pts = [place_pairs(d * h, keys, centre=centre, radius=radius, inner=radius - BOUNDARY_MARGIN * h, avoid=avoid,
                       margin=SINGULARITY_MARGIN * h, seed=seed) for d in distances]
    p_plus = np.concatenate([p for p, _ in pts])  # [D * K, 2], distance-major
    p_minus = np.concatenate([m for _, m in pts])
    d_col = np.repeat(distances, placements)
    k_col = np.tile(keys, len(distances))
    rows, outcome = [], {}
    for kind, g in graphs.items():
        r = ref[kind]
        theta0 = plant_pair(g, r["theta"], p_plus, p_minus)
        s0 = fftorch.singularities(theta0, g)
        valid = ((s0.count.cpu().numpy() == r["ded_count"] + 2) & near(s0, p_plus, PLANT_RADIUS * h, +1)
                 & near(s0, p_minus, PLANT_RADIUS * h, -1))
        t1 = time.perf_counter()
        theta, res = _lbfgs(g, theta0)
        s = fftorch.singularities(theta, g)
        e = fftorch.energy(theta, g).double().cpu().numpy()
        count, neg = s.count.cpu().numpy(), s.n_negative.cpu().numpy()
        any_near = near(s, p_plus, CANCEL_RADIUS * h) | near(s, p_minus, CANCEL_RADIUS * h)
        cancelled = (count == r["count"]) & (neg == r["n_negative"]) & ~any_near
        kept = near(s, p_plus, CANCEL_RADIUS * h, +1) & near(s, p_minus, CANCEL_RADIUS * h, -1)
        label = np.where(cancelled, "cancelled", np.where(kept, "kept", "other"))
        outcome[kind] = (valid, cancelled)
        log(f"pairs: {kind}: {len(valid)} starts ({int(valid.sum())} valid), L-BFGS {time.perf_counter() - t1:.1f} s")
        for b in range(len(valid)):  # writing rows
            rows.append(dict(graph=kind, d=f"{d_col[b]:g}", placement=int(k_col[b]), plus_x=f"{p_plus[b, 0]:.6f}",
                             plus_y=f"{p_plus[b, 1]:.6f}", minus_x=f"{p_minus[b, 0]:.6f}", minus_y=f"{p_minus[b, 1]:.6f}",
                             valid=bool(valid[b]), start_count=int(s0.count[b]), count=int(count[b]),
                             n_negative=int(neg[b]), energy=f"{e[b]:.10g}", iterations=int(res.nit[b]),
                             converged=bool(res.converged[b]), outcome=str(label[b]), cancelled=bool(cancelled[b] & valid[b])))
    # statistics
    D, K = len(distances), placements
    d_range = (distances[0] / 2, distances[-1] * 2)
    rng = np.random.default_rng([seed, 1])
    boot = rng.integers(0, K, size=(bootstrap, D, K))  # paired: the same indices on both graphs
    curves, d50, d50_boot = {}, {}, {}
    for kind, (valid, cancelled) in outcome.items():
        v = valid.reshape(D, K)
        c = (cancelled & valid).reshape(D, K)
        n, k = v.sum(axis=1), c.sum(axis=1)
        lo, hi = wilson(k, n)
        curves[kind] = [dict(d=d, n=int(nn), invalid=int(K - nn), cancelled=int(kk), p=(kk / nn if nn else None),
                             lo=(float(a) if nn else None), hi=(float(bb) if nn else None))
                        for d, nn, kk, a, bb in zip(distances, n, k, lo, hi)]
        d50[kind] = float(fit_d50(distances, k, n, d_range)[0])
        vb = np.take_along_axis(np.broadcast_to(v, (bootstrap, D, K)), boot, axis=2)
        cb = np.take_along_axis(np.broadcast_to(c, (bootstrap, D, K)), boot, axis=2)
        d50_boot[kind] = fit_d50(distances, cb.sum(axis=2), vb.sum(axis=2), d_range)
    # a percentile interval only where the crossing is defined in at least 90% of the resamples
    ci = {kind: [float(x) for x in np.nanpercentile(b, [2.5, 97.5])] if np.isfinite(b).mean() >= 0.9 else [None, None]
          for kind, b in d50_boot.items()}
    ratio = d50["dual"] / d50["primal"] if np.isfinite(d50["dual"]) and np.isfinite(d50["primal"]) else float("nan")
    rb = d50_boot["dual"] / d50_boot["primal"]
    finite = np.isfinite(rb)
    ratio_ci = [float(x) for x in np.percentile(rb[finite], [2.5, 97.5])] if finite.mean() >= 0.9 else [None, None]
    side = {k: _side(curves[k]) if not np.isfinite(d50[k]) else None for k in d50}
    bound = _ratio_bound(side, ci, distances)
    verdict = _verdict(ratio, ratio_ci, d50, float(finite.mean()), side, bound, distances)
    seconds = time.perf_counter() - t0
    summary = dict(
        mesh=dict(shape="disk", edge_length=edge_length, mean_edge=h, vertices=mesh.n_vertices, triangles=mesh.n_faces),
        reference={k: dict(dedicated_count=r["ded_count"], polished_count=r["count"], polished_negative=r["n_negative"]) for k, r in ref.items()},
        definitions=dict(boundary_margin=BOUNDARY_MARGIN, singularity_margin=SINGULARITY_MARGIN, plant_radius=PLANT_RADIUS,
                         cancel_radius=CANCEL_RADIUS, units="mean mesh edge length h", bootstrap=bootstrap, seed=seed),
        distances=list(distances), placements=placements,
        curves=curves,
        d50={k: dict(value=(d50[k] if np.isfinite(d50[k]) else None), ci=ci[k], beyond=side[k],
                     finite_fraction=float(np.isfinite(d50_boot[k]).mean())) for k in d50},
        ratio=dict(value=(ratio if np.isfinite(ratio) else None), ci=ratio_ci, finite_fraction=float(finite.mean()), bound=bound),
        verdict=verdict,
        seconds=seconds,
    )
    atomic_text(out / "pairs.csv", _csv_text(rows))
    atomic_json(out / "pairs.json", summary)
    md = out / "pairs.md"
    atomic_text(md, _markdown(summary))
    log(f"pairs: wrote {md} ({seconds:.1f} s); {verdict}")
    return md


def _side(curve) -> str | None:
    """Where a curve without a fitted crossing lies: ``"above"`` (p >= 0.5 at every distance run:
    d50 is beyond the largest), ``"below"`` (p < 0.5 everywhere: below the smallest), else None."""
    ps = [c["p"] for c in curve if c["p"] is not None]
    if ps and min(ps) >= 0.5:
        return "above"
    if ps and max(ps) < 0.5:
        return "below"
    return None


def _ratio_bound(side, ci, distances):
    """A one-sided bound on ``d50(dual) / d50(primal)`` where one curve has a crossing and the other
    stays on one side of 0.5 over all distances run: ``{"op": "<" or ">", "value"}``, else None."""
    lo_d, hi_d = distances[0], distances[-1]
    if side["primal"] == "above" and ci["dual"][1] is not None and side["dual"] is None:
        return dict(op="<", value=ci["dual"][1] / hi_d)  # d50(primal) > d_max
    if side["dual"] == "above" and ci["primal"][0] is not None and side["primal"] is None:
        return dict(op=">", value=hi_d / ci["primal"][0])
    return None


def _verdict(ratio, ci, d50, finite_fraction, side, bound, distances) -> str:
    if bound is not None:
        stuck = "primal" if bound["op"] == "<" else "dual"
        other = "dual" if stuck == "primal" else "primal"
        text = (f"On the {stuck} graph the pair cancels with probability >= 0.5 at every distance run (up to "
                f"d = {distances[-1]:g}), so its d50 is beyond {distances[-1]:g}; the {other} curve crosses 0.5 at "
                f"d50 = {d50[other]:.2f}. d50(dual) / d50(primal) {bound['op']} {bound['value']:.2f}")
        if bound["op"] == "<" and bound["value"] < 0.5:
            return text + ": something else, not a stretch by 2 (nor a compression by 2): dual pairs cancel only when a few edges apart, primal pairs at any distance tried."
        if bound["op"] == ">" and bound["value"] > 2:
            return text + ": the dual curve is stretched by more than 2; a stretch of about 2 is not resolved."
        return text + ": the distances run do not decide whether the factor is about 2; widen --distances."
    if not np.isfinite(ratio) or ci[0] is None:
        missing = [k for k, v in d50.items() if not np.isfinite(v)]
        why = f"no 0.5 crossing on the {' and '.join(missing)} graph" if missing else f"the crossing is undefined in {1 - finite_fraction:.0%} of the bootstrap samples"
        return f"Undecided: {why} within the distances run; widen --distances."
    lo, hi = ci
    text = f"d50(dual) / d50(primal) = {ratio:.2f} [{lo:.2f}, {hi:.2f}]. "
    if lo <= 2 <= hi:
        return text + "The dual curve is the primal one stretched by about 2 in d, as the explanation predicts."
    if lo <= 0.5 <= hi:
        return text + "The dual curve is the primal one compressed by about 2 in d (pairs cancel only when twice as close): not a stretch by 2."
    if lo <= 1 <= hi:
        return text + "No difference in d between the graphs is excluded: not the stretch by 2 the explanation predicts."
    return text + "Something else: neither 2, 1/2 nor 1 is inside the interval."


def _markdown(s: dict) -> str:
    m = s["mesh"]
    lines = [
        "# fftorch study pairs",
        "",
        f"A +1/4, -1/4 pair planted at distance d (in mean edge lengths h = {m['mean_edge']:.4f}) into the dedicated field "
        f"of a disk ({m['vertices']} vertices, {m['triangles']} triangles), then L-BFGS on each graph; "
        f"{s['placements']} placements per distance, the same on both graphs. Definitions: `fftorch.experiments.pairs`.",
        "",
        "Reference counts: " + "; ".join(f"{k} dedicated {r['dedicated_count']}, polished {r['polished_count']}" for k, r in s["reference"].items()) + ".",
        "",
        "| d | primal: cancelled / valid | p [95% Wilson] | dual: cancelled / valid | p [95% Wilson] |",
        "|---|---|---|---|---|",
    ]
    fmt = lambda c: "-" if c["p"] is None else f"{c['p']:.2f} [{c['lo']:.2f}, {c['hi']:.2f}]"
    for a, b in zip(s["curves"]["primal"], s["curves"]["dual"]):
        lines.append(f"| {a['d']:g} | {a['cancelled']} / {a['n']} | {fmt(a)} | {b['cancelled']} / {b['n']} | {fmt(b)} |")
    lines.append("")
    for k, v in s["d50"].items():
        val = float("nan") if v["value"] is None else v["value"]
        lo, hi = (float("nan") if x is None else x for x in v["ci"])
        if v["beyond"] == "above":
            lines.append(f"- d50 ({k}): > {s['distances'][-1]:g} edges (p >= 0.5 at every distance run)")
        elif v["beyond"] == "below":
            lines.append(f"- d50 ({k}): < {s['distances'][0]:g} edges (p < 0.5 at every distance run)")
        else:
            lines.append(f"- d50 ({k}): {_ci_text(val, lo, hi)} edges")
    lines += ["", s["verdict"], "", f"Run time {s['seconds']:.1f} s.", ""]
    return "\n".join(lines)
