"""Initial fields ``[B, N]`` with the boundary fixed: ``random``, ``front``, ``front-seq``, ``zero``,
``dedicated``.

* ``random``: free nodes uniform in ``[0, pi/2)``; seed ``s`` draws from its own
  ``torch.Generator`` seeded with ``s`` (float64, on the CPU), so seed ``s`` gives the same field
  whatever batch it is in and whatever device the field goes to.
* ``front``: a layer-synchronous advancing front, by breadth-first layers from the boundary: every
  node of a new layer gets the 4-fold average ``arg(sum exp(4i theta_j)) / 4`` of its neighbours
  set in earlier layers (the 4-fold average of ``docs/conventions.md`` section 5, unweighted); its
  neighbours in its own layer are not used.
* ``front-seq``: a sequential advancing front: the free nodes are set one at a time and each gets
  the 4-fold average of *all* its neighbours set before it (earlier layers and earlier nodes of its
  own layer). The order is deterministic: by breadth-first layer ``L`` (distance in edges from the
  boundary), then by colour ``c``, then by node index, where ``c`` is the greedy colouring of the
  edges inside each layer in node-index order (each node takes the smallest colour that none of
  its lower-index neighbours in its layer has). Nodes of one layer and colour are not adjacent, so
  each such class is set in one vectorised pass, exactly as if its nodes were set one by one: a
  node averages its neighbours with a smaller ``(L, c)``, which are precisely those set before it.
* ``zero``: free nodes at 0 (on a surface: along each node's reference direction, see
  ``docs/surfaces.md``; not a smooth field there).
* ``dedicated``: the dedicated solver's field (:func:`fftorch.solvers.dedicated.solve_dedicated`, ``docs/dedicated.md``).

Device and dtype conventions: ``docs/conventions.md`` section 7.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable

import torch

from fftorch.energy import check_graph
from fftorch.graph import Graph

__all__ = ["INITS", "initial_field", "front_field", "front_seq_field", "front_order"]

INITS = ("random", "front", "front-seq", "zero", "dedicated")


#: Largest seed: seeds are stored as int64 (``OptimizeResult`` rows, ``.npz`` files, ``runs.csv``).
SEED_MAX = 2**63 - 1


def _seeds_list(seeds) -> list[int]:
    """The seeds as Python ints, each in ``[0, SEED_MAX]`` (numpy integers accepted; bool, float and
    other types refused, never truncated). Duplicates are kept: each seed gives its own row."""
    if isinstance(seeds, torch.Tensor):
        if seeds.dtype == torch.bool or seeds.dtype.is_floating_point or seeds.dtype.is_complex:
            raise TypeError(f"seeds must be integers, got a {seeds.dtype} tensor")
        seeds = seeds.reshape(-1).tolist()
    elif isinstance(seeds, (numbers.Integral, str, bytes)) or not isinstance(seeds, Iterable):
        seeds = [seeds]
    out = []
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, numbers.Integral):
            raise TypeError(f"seeds must be integers, got {s!r} ({type(s).__name__})")
        s = int(s)
        if not 0 <= s <= SEED_MAX:
            raise ValueError(f"seeds must be non-negative integers <= 2**63-1 = {SEED_MAX}, got {s}")
        out.append(s)
    if not out:
        raise ValueError("seeds must not be empty")
    return out


def initial_field(graph: Graph, init: str, seeds: int | Iterable[int] = 0) -> torch.Tensor:
    """Initial angles ``[B, N]`` (``B = len(seeds)``) in the graph's dtype and device.

    Boundary nodes hold ``graph.boundary_angle``. Only ``random`` depends on the seeds. A request
    whose fields would not fit in the memory available is refused before anything is allocated
    (:class:`~fftorch.solvers.base.MemoryLimitError`).
    """
    check_graph(graph)
    if not isinstance(init, str):
        raise TypeError(f"init must be a string, one of {', '.join(INITS)}; got {type(init).__name__}")
    if init not in INITS:
        raise ValueError(f'Invalid init "{init}". Must be one of {set(INITS)}')
    seeds = _seeds_list(seeds)
    b = len(seeds)
    if init in ("front", "front-seq") and not bool(graph.boundary.any()):
        where = f"{graph.mesh.source}: " if graph.mesh is not None else ""
        raise ValueError(f"{where}init {init!r}: the {graph.kind} graph of a closed surface has no boundary to grow a front from (use random, zero or dedicated)")
    # imported here: fftorch.solvers imports this module
    from fftorch.solvers._common import check_memory, init_bytes, seeds_text

    check_memory(init_bytes(graph, b), f"initial_field {init!r}", f"{seeds_text(b)} x {graph.n_nodes} nodes", graph.device)
    if init == "random":
        free = graph.free_index.cpu()
        theta = graph.boundary_angle.detach().cpu().double().repeat(b, 1)  # [B, N]
        draws = []
        for s in seeds:  # one generator per seed: not a hot path (B draws of n_free numbers)
            gen = torch.Generator(device="cpu").manual_seed(s)
            draws.append(torch.rand(free.numel(), generator=gen, dtype=torch.float64))
        theta[:, free] = torch.stack(draws) * (math.pi / 2)
        return theta.to(dtype=graph.dtype, device=graph.device)
    if init == "zero":
        base = torch.where(graph.boundary, graph.boundary_angle, torch.zeros_like(graph.boundary_angle))
    elif init == "front":
        base = front_field(graph)
    elif init == "front-seq":
        base = front_seq_field(graph)
    else:
        # imported here: fftorch.solvers imports this module (solve builds its starts with it)
        from fftorch.solvers.dedicated import solve_dedicated

        base = solve_dedicated(graph).theta
    return base.unsqueeze(0).repeat(b, 1)


def front_field(graph: Graph) -> torch.Tensor:
    """Advancing-front field ``[N]`` (breadth-first layers from the boundary, vectorised per layer)."""
    i, j = check_graph(graph).edge_index
    theta = torch.where(graph.boundary, graph.boundary_angle, torch.zeros_like(graph.boundary_angle))
    done = graph.boundary.clone()
    src = torch.cat([i, j])  # both directions: [2E]
    dst = torch.cat([j, i])
    shift = _directed_transport(graph)
    while not bool(done.all()):  # one pass per breadth-first layer
        use = done[src] & ~done[dst]  # edges from a set node to an unset one
        if not bool(use.any()):
            raise ValueError(f"{graph.kind} graph: {int((~done).sum())} free nodes are not connected to the boundary")
        came = _carried(theta[src[use]], shift, use)
        c = torch.zeros_like(theta).index_add_(0, dst[use], torch.cos(4 * came))
        s = torch.zeros_like(theta).index_add_(0, dst[use], torch.sin(4 * came))
        layer = torch.zeros_like(done)
        layer[dst[use]] = True
        theta = torch.where(layer, torch.atan2(s, c) / 4, theta)
        done = done | layer
    return theta


def _directed_transport(graph: Graph) -> torch.Tensor | None:
    """On a surface, ``[2E]``: the angle a cross gains going along each directed edge of
    ``cat([i, j]) -> cat([j, i])`` (``theta_j = theta_i - rho_ij`` is smooth); None on a plane."""
    if graph.transport is None:
        return None
    return torch.cat([-graph.transport, graph.transport])


def _carried(theta_src: torch.Tensor, shift: torch.Tensor | None, use: torch.Tensor) -> torch.Tensor:
    """The sources' angles carried to their destinations along the directed edges ``use``."""
    return theta_src if shift is None else theta_src + shift[use]


def front_order(graph: Graph) -> tuple[torch.Tensor, torch.Tensor]:
    """The order of the ``front-seq`` start: long ``[N]`` breadth-first layers (0 on the boundary)
    and long ``[N]`` colours (the greedy colouring of each layer's edges in node-index order; -1 on
    the boundary), both on the CPU. A node is set after every node with a smaller ``(layer,
    colour)``; ValueError if some free node is not connected to the boundary."""
    import numpy as np

    i, j = (t.cpu().numpy() for t in check_graph(graph).edge_index)
    n = graph.n_nodes
    src, dst = np.concatenate([i, j]), np.concatenate([j, i])
    boundary = graph.boundary.cpu().numpy()
    layer = np.where(boundary, 0, -1)
    k = 0
    while (layer < 0).any():  # one vectorised pass per breadth-first layer
        reach = dst[(layer[src] == k) & (layer[dst] < 0)]
        if reach.size == 0:
            raise ValueError(f"{graph.kind} graph: {int((layer < 0).sum())} free nodes are not connected to the boundary")
        k += 1
        layer[reach] = k
    # greedy colouring in index order of the edges inside a layer, in parallel rounds: a node is
    # coloured once all its lower-index neighbours in its layer are (the sequential greedy result)
    same = (layer[src] == layer[dst]) & (layer[src] > 0)
    s, d = src[same], dst[same]
    lower = s < d  # s precedes d
    colour = np.where(boundary, -2, -1)
    width = int(np.bincount(d, minlength=n).max(initial=0)) + 1
    while (colour == -1).any():  # rounds: the longest index-increasing path inside a layer
        unc = colour == -1
        waiting = np.zeros(n, dtype=bool)
        waiting[d[lower & unc[s]]] = True
        pick = unc & ~waiting
        used = np.zeros((n, width), dtype=bool)
        e = pick[d] & lower
        used[d[e], colour[s[e]]] = True
        colour[pick] = np.argmin(used[pick], axis=1)  # the first colour no lower neighbour has
    colour[boundary] = -1
    return torch.from_numpy(layer), torch.from_numpy(colour)


def front_seq_field(graph: Graph) -> torch.Tensor:
    """Sequential advancing-front field ``[N]`` (the ``front-seq`` start; order: :func:`front_order`),
    in the graph's dtype and device, one vectorised pass per (layer, colour) class."""
    layer, colour = front_order(graph)
    i, j = graph.edge_index
    src = torch.cat([i, j])  # both directions: [2E]
    dst = torch.cat([j, i])
    key = torch.where(layer > 0, layer * (int(colour.max()) + 1) + colour, -1).to(graph.device)  # [N]
    theta = torch.where(graph.boundary, graph.boundary_angle, torch.zeros_like(graph.boundary_angle))
    ks = key[dst]
    into = (key[src] < ks) & (ks >= 0)  # directed edges from a node set earlier into a free node
    src, dst, ks = src[into], dst[into], ks[into]
    order = torch.argsort(ks, stable=True)
    src, dst, ks = src[order], dst[order], ks[order]
    shift = _directed_transport(graph)
    if shift is not None:
        shift = shift[into][order]
    classes, counts = torch.unique_consecutive(ks, return_counts=True)
    start = 0
    for n_in in counts.tolist():  # one pass per (layer, colour) class, in increasing order
        s, d = src[start : start + n_in], dst[start : start + n_in]
        came = theta[s] if shift is None else theta[s] + shift[start : start + n_in]
        start += n_in
        c = torch.zeros_like(theta).index_add_(0, d, torch.cos(4 * came))
        sn = torch.zeros_like(theta).index_add_(0, d, torch.sin(4 * came))
        nodes = torch.unique(d)
        theta[nodes] = torch.atan2(sn[nodes], c[nodes]) / 4
    return theta
