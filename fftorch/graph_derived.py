"""Data derived from a graph's fields: the free-node index, the adjacency matrix, the colouring
and update classes of the smoothing solver, and the edges between singularity sites.

The :class:`fftorch.graph.Graph` methods of the same names compute them here on first use and
memoise them on the graph (see the table in :mod:`fftorch.graph`). Every function reads a few of
the graph's tensors and returns new ones; none writes anything on a graph. The ``"sparse"`` energy
form uses the adjacency (``docs/conventions.md`` section 6), the distances between singularities
use the site edges (``docs/topology.md`` section 6).
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

__all__ = ["SMOOTH_MODES", "free_index", "adjacency_csr", "connection_csr", "free_colouring", "smoothing_classes", "site_edges"]

SMOOTH_MODES = ("jacobi", "gauss-seidel")


def free_index(boundary: torch.Tensor) -> torch.Tensor:
    """long ``[n_free]``: indices of the nodes not in ``boundary`` (bool ``[N]``), increasing."""
    return torch.nonzero(~boundary).reshape(-1)


def adjacency_csr(edge_index: torch.Tensor, n_nodes: int, dtype: torch.dtype) -> torch.Tensor:
    """The symmetric adjacency matrix of the edges ``edge_index [2, E]`` as a sparse CSR tensor
    ``[N, N]`` of ones in ``dtype``, on ``edge_index``'s device."""
    i, j = edge_index
    idx = torch.cat([torch.stack([i, j]), torch.stack([j, i])], dim=1)
    val = torch.ones(idx.shape[1], dtype=dtype, device=edge_index.device)
    coo = torch.sparse_coo_tensor(idx, val, (n_nodes, n_nodes), check_invariants=False).coalesce()
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        return coo.to_sparse_csr()


def connection_csr(edge_index: torch.Tensor, transport: torch.Tensor, n_nodes: int, dtype: torch.dtype) -> torch.Tensor:
    """The connection of a surface's graph as a real sparse CSR tensor ``[2N, 2N]`` in ``dtype``.

    It is the Hermitian matrix ``W`` with ``W_ij = exp(4i rho_ij)`` (``rho_ji = -rho_ij``,
    ``transport [E]`` on the edges ``i < j``) acting on ``z = c + i s``, as the real block matrix
    ``[[Wc, -Ws], [Ws, Wc]]`` on ``[c; s]`` (``Wc = Re W``, symmetric; ``Ws = Im W``,
    antisymmetric): ``[P; Q] = M [c; s]`` gives ``W z = P + i Q``. With ``rho = 0`` it is the
    adjacency twice over, and ``c P + s Q`` per node is ``c (A c) + s (A s)``.
    """
    i, j = edge_index
    n = n_nodes
    r4 = 4.0 * transport.detach().to(torch.float64)
    wc, ws = torch.cos(r4).to(dtype), torch.sin(r4).to(dtype)
    rows = torch.cat([i, j, i, j, n + i, n + j, n + i, n + j])
    cols = torch.cat([j, i, n + j, n + i, j, i, n + j, n + i])
    val = torch.cat([wc, wc, -ws, ws, ws, -ws, wc, wc])
    coo = torch.sparse_coo_tensor(torch.stack([rows, cols]), val, (2 * n, 2 * n), check_invariants=False).coalesce()
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        return coo.to_sparse_csr()


def free_colouring(edge_index: torch.Tensor, boundary: torch.Tensor) -> torch.Tensor:
    """Greedy colouring of the free nodes (no two adjacent free nodes share a colour).

    Long ``[N]`` on ``edge_index``'s device: the colour of each free node (0, 1, ...), -1 on fixed
    nodes. Greedy in a fixed pseudo-random node order (NumPy generator seeded 0), computed in
    parallel rounds (Jones-Plassmann): each round colours the uncoloured nodes that precede all
    their uncoloured neighbours in the order, each with the smallest colour its coloured neighbours
    do not use, which is the sequential greedy colouring in that order. Deterministic.
    """
    i, j = edge_index.cpu().numpy()
    free = ~boundary.cpu().numpy()
    n = int(boundary.shape[0])
    keep = free[i] & free[j]
    src, dst = np.concatenate([i[keep], j[keep]]), np.concatenate([j[keep], i[keep]])
    prio = np.random.default_rng(0).permutation(n)
    colour = np.where(free, -1, -2)
    width = int(np.bincount(src, minlength=n).max(initial=0)) + 1
    while (colour == -1).any():  # rounds (O(log n) for random priorities), vectorised over nodes
        unc = colour == -1
        beaten = np.zeros(n, dtype=bool)
        e = unc[src] & unc[dst] & (prio[src] > prio[dst])
        beaten[dst[e]] = True
        pick = unc & ~beaten
        used = np.zeros((n, width), dtype=bool)
        e = pick[dst] & (colour[src] >= 0)
        used[dst[e], colour[src[e]]] = True
        colour[pick] = np.argmin(used[pick], axis=1)  # the first unused colour
    return torch.from_numpy(np.where(colour >= 0, colour, -1)).to(edge_index.device)


def smoothing_classes(edge_index: torch.Tensor, boundary: torch.Tensor, mode: str, colouring=None) -> tuple:
    """The update classes of the smoothing solver (``fftorch.solvers``' ``smooth``).

    A tuple of ``(nodes [k], src [m], dst [m])`` long tensors: the free nodes updated together,
    and the directed edges ``src -> nodes[dst]`` into them (every neighbour, fixed ones included),
    sorted by ``dst``. ``"jacobi"``: one class, all free nodes; ``"gauss-seidel"``: one class per
    colour of :func:`free_colouring` (an independent set, so updating it at once is exact
    Gauss-Seidel in a colour-by-colour order). ``colouring`` is that colouring when already
    computed (only read for ``"gauss-seidel"``).
    """
    if mode not in SMOOTH_MODES:
        raise ValueError(f'Invalid smoothing mode "{mode}". Must be one of {set(SMOOTH_MODES)}')
    device = edge_index.device
    n = int(boundary.shape[0])
    if mode == "jacobi":
        label = torch.where(boundary, -1, 0)
    else:
        label = free_colouring(edge_index, boundary) if colouring is None else colouring
    i, j = edge_index
    src, dst = torch.cat([i, j]), torch.cat([j, i])  # [2E] both directions
    classes = []
    for c in range(int(label.max().item()) + 1):  # loop over colours (a handful)
        nodes = torch.nonzero(label == c).reshape(-1)
        local = torch.full((n,), -1, dtype=torch.int64, device=device)
        local[nodes] = torch.arange(nodes.numel(), device=device)
        into = local[dst] >= 0
        d, s = local[dst[into]], src[into]
        order = torch.argsort(d * n + s)
        classes.append((nodes, s[order], d[order]))
    return tuple(classes)


def site_edges(mesh, kind: str, device) -> torch.Tensor:
    """Edges ``[2, S]`` between the sites where a graph's singularities sit: on the primal graph
    the triangles (adjacent across a mesh edge), on the dual graph the mesh vertices (the mesh
    edges). ``mesh`` is the graph's :class:`fftorch.Mesh`; the edges go to ``device``."""
    if mesh is None:
        raise ValueError("site_edges needs a graph built by build_graph (it keeps its mesh)")
    f = mesh.faces
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    if kind == "dual":  # sites are vertices: the mesh edges
        pairs = np.unique(e, axis=0)
    else:  # sites are triangles: two faces sharing an edge
        face = np.tile(np.arange(len(f)), 3)
        order = np.lexsort((e[:, 1], e[:, 0]))
        e, face = e[order], face[order]
        same = np.all(e[1:] == e[:-1], axis=1)
        pairs = np.stack([face[:-1][same], face[1:][same]], axis=1)
    return torch.from_numpy(np.ascontiguousarray(pairs.T)).to(device)
