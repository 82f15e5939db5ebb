"""Field topology: singularities (with their indices), the twist of the field around holes and its
turning around each hole.

Conventions (``docs/topology.md`` sections 1 to 5 and 7): ``wrap`` maps an angle difference into
``[-pi/4, pi/4)``; the index of an oriented cycle ``n_0 .. n_{k-1}`` is
``sum_t step(n_t -> n_{t+1}) / (2 pi)``, a multiple of 1/4, reported here as an integer number of
quarter turns. ``step`` is ``wrap`` of the angle difference made exactly antisymmetric at the tie
(see :func:`edge_step`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from fftorch._rows import take_columns
from fftorch.energy import _check_theta, check_graph
from fftorch.graph import Graph

__all__ = ["wrap", "TIE", "Singularities", "singularities", "twist", "hole_turning", "opposite_distances", "site_edges"]

QUARTER = math.pi / 2


def wrap(x: torch.Tensor) -> torch.Tensor:
    """Map angles to the representative in ``[-pi/4, pi/4)`` modulo ``pi/2``."""
    return x - QUARTER * torch.floor((x + math.pi / 4) / QUARTER)


#: A difference within TIE radians of the tie ``pi/4`` (mod ``pi/2``) is a tie (:func:`edge_step`).
TIE = 1e-6


@dataclass(frozen=True)
class Singularities:
    """Singularities of a batch of fields on one graph.

    Attributes:
        index: long ``[B, C]``, each cycle's index in quarter turns (+1 is a +1/4 singularity).
        count: long ``[B]``, number of singular cycles (index != 0).
        n_positive: long ``[B]``, cycles with index > 0.
        n_negative: long ``[B]``, cycles with index < 0.
        index_sum: long ``[B]``, sum of all indices in quarter turns.
        cycle_pos: float ``[C, 2]``, where each cycle's singularity sits (shared by all seeds).
    """

    index: torch.Tensor
    count: torch.Tensor
    n_positive: torch.Tensor
    n_negative: torch.Tensor
    index_sum: torch.Tensor
    cycle_pos: torch.Tensor

    def of_seed(self, b: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions ``[k, 2]`` and indices ``[k]`` (quarter turns) of seed ``b``'s singularities."""
        sel = self.index[b] != 0
        return self.cycle_pos[sel], self.index[b][sel]


def edge_step(
    theta: torch.Tensor,
    src: torch.Tensor,
    dst: torch.Tensor,
    pos: torch.Tensor | None = None,
    transport: torch.Tensor | None = None,
    direction: torch.Tensor | None = None,
) -> torch.Tensor:
    """``wrap(theta[dst] - theta[src])`` per directed edge ``[B, M]``, exactly antisymmetric, with
    a geometric rule at the tie.

    The step is computed on the edge's canonical direction (lower node index first) and negated
    for the other one, so ``step(a -> b) == -step(b -> a)`` holds bit for bit; with it the
    index-sum identity of ``docs/topology.md`` section 4 is exact for every field.

    At the tie (a difference within :data:`TIE` of ``pi/4`` mod ``pi/2``) the cross turns by
    ``+pi/4`` or ``-pi/4`` with equal right. Ties are made by symmetry, not by chance: on a regular
    octagon with one edge per side the boundary angles of consecutive corners differ by exactly
    45 degrees, and rounding puts the computed difference a few ulps on either side, so a shifted,
    rotated or mirrored copy of a mesh got other singularities. Given the node positions ``pos``
    ``[N, 2]``, the tie takes the turn whose halfway cross is nearer to the edge's direction (for
    a boundary edge: the turn through the edge's own normal, as the boundary turns), a rule that
    commutes with rotations, mirrors and scalings. Where both are equally near (the edge lies
    along one end's cross), and without ``pos``, a tie gives ``-pi/4`` on the canonical direction.

    On a surface the crosses of the two ends are compared through the edge's transport:
    ``transport`` ``[M]`` holds ``rho`` of each item's undirected edge (``graph.transport``, whose
    energy term is ``cos 4 (theta_lo - theta_hi - rho)``), and the canonical step is
    ``wrap(theta_hi - theta_lo + rho)``; ``direction`` ``[M]`` (``graph.edge_angle``: the edge's
    direction in the low end's frame) replaces the direction from ``pos`` in the tie rule.
    """
    sign = torch.where(src < dst, 1.0, -1.0).to(theta.dtype)  # [M]
    x = sign * (take_columns(theta, dst) - take_columns(theta, src))  # the canonical direction, low -> high
    if transport is not None:
        x = x + transport.to(theta.dtype)
    step = wrap(x + TIE) - TIE  # [-pi/4 - TIE, pi/4 - TIE): every near tie at -pi/4
    if pos is not None or direction is not None:
        lo, hi = torch.minimum(src, dst), torch.maximum(src, dst)
        if direction is not None:
            psi = direction.to(theta.dtype)
        else:
            d = pos[hi] - pos[lo]
            psi = torch.atan2(d[:, 1], d[:, 0]).to(theta.dtype)  # [M], the edge's direction
        base = take_columns(theta, lo) - psi
        up = wrap(base + math.pi / 8).abs()  # the halfway cross of +pi/4, from the edge's direction
        down = wrap(base - math.pi / 8).abs()
        turn = torch.where(up + TIE < down, math.pi / 4, torch.where(down + TIE < up, -math.pi / 4, step))
        step = torch.where(wrap(x - math.pi / 4).abs() <= TIE, turn, step)
    return sign * step


def _finite_theta(theta: torch.Tensor, graph: Graph) -> torch.Tensor:
    """``theta`` as ``[B, N]`` (:func:`fftorch.energy._check_theta`), refused with a ValueError when
    it holds NaN or inf: wrapping such an angle gives no quarter turn, so a count would be noise."""
    t, _ = _check_theta(theta, graph)
    non_finite = ~torch.isfinite(t)
    bad = int(non_finite.sum())  # one host sync
    if bad:
        rows = int(non_finite.any(dim=1).sum())
        raise ValueError(f"theta has {bad} non-finite values (NaN or inf, in {rows} of {t.shape[0]} fields): its topology is undefined")
    return t


def graph_step(theta: torch.Tensor, graph: Graph, src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """:func:`edge_step` along the graph's directed edges ``src -> dst`` ``[M]``: with the node
    positions on a planar mesh, with the edges' transport and directions on a surface."""
    if not graph.is_surface:
        return edge_step(theta, src, dst, graph.pos)
    e = graph.edge_ids(src, dst)
    return edge_step(theta, src, dst, transport=graph.transport[e], direction=graph.edge_angle[e])


def cycle_rotation(theta: torch.Tensor, graph: Graph) -> torch.Tensor:
    """Rotation of the field around every cycle, float ``[B, C]`` (radians, a multiple of pi/2).
    A ``theta`` with NaN or inf values is refused (ValueError).

    On a surface the rotation is measured against parallel transport and the cycle's curvature is
    added (``graph.cycle_curvature``): ``sum step + K``, still a multiple of ``pi / 2``, and over
    a closed surface the indices sum to its Euler characteristic (``docs/surfaces.md``)."""
    t = _finite_theta(theta, graph)
    d = graph_step(t, graph, graph.cycle_src, graph.cycle_dst)  # [B, M]
    out = torch.zeros(t.shape[0], graph.n_cycles, dtype=t.dtype, device=t.device)
    out.index_add_(1, graph.cycle_of, d)
    if graph.is_surface:
        out = out + graph.cycle_curvature.to(t.dtype)
    return out


def singularities(theta: torch.Tensor, graph: Graph) -> Singularities:
    """Singularities of fields ``theta`` (``[N]`` or ``[B, N]``), vectorised over seeds and cycles.
    A ``theta`` with NaN or inf values is refused (ValueError)."""
    with torch.no_grad():
        rot = cycle_rotation(theta, graph)  # [B, C]
        index = torch.round(rot / QUARTER).to(torch.int64)  # [B, C]
    return Singularities(
        index=index,
        count=(index != 0).sum(dim=1),
        n_positive=(index > 0).sum(dim=1),
        n_negative=(index < 0).sum(dim=1),
        index_sum=index.sum(dim=1),
        cycle_pos=graph.cycle_pos,
    )


def twist(theta: torch.Tensor, graph: Graph) -> torch.Tensor:
    """Per-hole twist, long ``[B, H]`` (integers; ``H = graph.n_holes``, possibly 0).

    Along the graph's fixed path ``n_0 .. n_k`` for hole ``h`` (``graph.twist_paths[h]``, a shortest
    Euclidean path through free nodes from the hole to the outer boundary, built deterministically),
    ``R = sum_t wrap(theta[n_{t+1}] - theta[n_t])`` and ``twist = (R - wrap(theta[n_k] - theta[n_0]))
    / (pi/2)``. Both ends are fixed nodes, so two fields with equal twists and equal singularities
    between the loops have the same global topology there; a different twist is a different topology.
    A ``theta`` with NaN or inf values is refused (ValueError).

    On a surface the steps go through the transport, and the end-to-end difference is taken with
    the transport summed along the path (``wrap(theta[n_k] - theta[n_0] + sum of the path's
    rho)``): the twist is still an integer that two fields on the same graph share exactly when
    their topology along the path agrees, but it is not a property of the surface alone (another
    path between the same loops can differ by the curvature between them; ``docs/surfaces.md``).
    """
    t = _finite_theta(theta, graph)
    with torch.no_grad():
        cols = []
        for path in graph.twist_paths:  # loop over holes (a handful)
            src, dst = path[:-1], path[1:]
            d = graph_step(t, graph, src, dst).sum(dim=1)  # [B]
            if graph.is_surface:
                rho = graph.transport[graph.edge_ids(src, dst)]
                carried = torch.where(src < dst, rho, -rho).sum().to(t.dtype)
                ends = wrap(t[:, path[-1]] - t[:, path[0]] + carried + TIE) - TIE
            else:
                ends = edge_step(t, path[:1], path[-1:], graph.pos)[:, 0]  # [B]
            cols.append(torch.round((d - ends) / QUARTER).to(torch.int64))
        if not cols:
            return torch.zeros(t.shape[0], 0, dtype=torch.int64, device=t.device)
        return torch.stack(cols, dim=1)


def hole_turning(theta: torch.Tensor, graph: Graph) -> torch.Tensor:
    """Per-hole turning, long ``[B, H]`` in quarter turns (``H = graph.n_holes``, possibly 0).

    The field's turning along the canonical closed loop around hole ``h``, walked
    counter-clockwise (the hole on the left): ``round(sum step / (pi/2))`` over the directed edges
    ``graph.hole_src -> graph.hole_dst`` with ``graph.hole_of == h``, the boundary of the union of
    the cycles assigned to hole ``h`` (``graph.cycle_loop``) apart from its part along the mesh
    boundary (``docs/topology.md`` section 7). It is the hole's own turning (the rest of that
    boundary, walked around the hole) plus the indices of the singularities assigned to it: +4
    for a field that turns with a round hole, 0 for one that does not turn along the loop.
    Vectorised over seeds and holes. A ``theta`` with NaN or inf values is refused (ValueError).
    """
    t = _finite_theta(theta, graph)
    if graph.is_surface:
        raise ValueError(
            "hole_turning is defined on planar meshes only: on a curved surface a loop's turning depends on the "
            "curvature it encloses, which a hole does not bound (docs/surfaces.md); use twist"
        )
    if graph.hole_of is None:
        raise ValueError("graph has no canonical loops around its holes (hole_src, hole_dst, hole_of): build it with fftorch.build_graph")
    with torch.no_grad():
        d = edge_step(t, graph.hole_src, graph.hole_dst, graph.pos)  # [B, L]
        out = torch.zeros(t.shape[0], graph.n_holes, dtype=t.dtype, device=t.device)
        out.index_add_(1, graph.hole_of, d)
        return torch.round(out / QUARTER).to(torch.int64)


def site_edges(graph: Graph) -> torch.Tensor:
    """Edges ``[2, S]`` between the sites where the graph's singularities sit: on the primal graph
    the triangles (adjacent across a mesh edge), on the dual graph the mesh vertices (the mesh
    edges). Distances between singularities are counted in these edges (``docs/topology.md``
    section 6). The same as ``graph.site_edges()``, memoised on the graph."""
    return check_graph(graph).site_edges()


def opposite_distances(index: torch.Tensor, graph: Graph) -> list[torch.Tensor]:
    """For each seed, the distance (in :func:`site_edges` edges) from every singularity to the
    nearest singularity of the opposite sign; ``inf`` when there is none.

    Args:
        index: long ``[B, C]`` cycle indices (:attr:`Singularities.index`).
    Returns:
        ``B`` float tensors, one value per singular cycle of that seed, in cycle order.

    Multi-source breadth-first search from all positive (and from all negative) sites of every seed
    at once: one sparse product over the site graph per layer, stopping when every singularity has
    found its nearest opposite or no frontier is left.
    """
    check_graph(graph)
    if not isinstance(index, torch.Tensor):
        raise TypeError(f"index must be a torch.Tensor (Singularities.index), got {type(index).__name__}")
    if index.dtype.is_floating_point or index.dtype.is_complex or index.dtype == torch.bool or index.dim() != 2 or index.shape[1] != graph.n_cycles:
        raise ValueError(f"index must be an integer tensor [B, C] with C={graph.n_cycles} (Singularities.index), got {index.dtype} {list(index.shape)}")
    b, c = index.shape
    sites = graph.cycle_site.to(index.device)
    n_sites = graph.mesh.n_vertices if graph.kind == "dual" else graph.mesh.n_faces
    e = site_edges(graph).to(index.device)
    both = torch.cat([e, e.flip(0)], dim=1)
    adj = torch.sparse_coo_tensor(both, torch.ones(both.shape[1], device=index.device), (n_sites, n_sites), check_invariants=False).coalesce()
    out = torch.full((b, c), float("inf"), device=index.device)
    for sign in (1, -1):  # distances from the sites of one sign to those of the other
        src = torch.zeros(n_sites, b, dtype=torch.bool, device=index.device)
        tgt = torch.zeros_like(src)
        cyc, seed = torch.nonzero((index.T * sign) > 0, as_tuple=True)
        src[sites[cyc], seed] = True
        want = (index.T * sign) < 0  # [C, B]: cycles whose distance this pass measures
        cyc, seed = torch.nonzero(want, as_tuple=True)
        tgt[sites[cyc], seed] = True
        dist = torch.full((n_sites, b), float("inf"), device=index.device)
        dist[src] = 0
        seen, frontier, step = src.clone(), src.clone(), 0
        active = src.any(0) & tgt.any(0)
        while bool(active.any()) and bool((tgt & ~seen)[:, active].any()):
            step += 1
            reach = torch.sparse.mm(adj, frontier.float()) > 0
            frontier = reach & ~seen
            if not bool(frontier.any()):
                break
            dist[frontier] = step
            seen |= frontier
        measured = dist[sites]  # [C, B]
        out = torch.where(want.T, measured.T, out)
    return [out[k][index[k] != 0] for k in range(b)]
