"""The frame-field energy as an objective of the free angles (the boundary held fixed).

An *objective* maps free variables ``x [B, n]`` to ``(fun [B], grad [B, n])``, one row per seed,
with no coupling between rows; every solver of :mod:`fftorch.solvers` takes one.

Two forms compute the same function (up to rounding):

* ``"gather"``: the full field ``theta [B, N]`` (boundary inserted), the energy and gradient of
  :func:`fftorch.energy.energy_and_grad` over the edges (two trigonometric calls per edge, two
  scatters), then the free columns of the gradient.
* ``"free"``: on the free angles directly, with the trigonometric functions per *node*:
  ``c = cos 4x``, ``s = sin 4x``, the neighbour sums ``A c``, ``A s`` over the free-free adjacency
  ``A`` (one sparse CSR product for both), and the fixed neighbours' constant sums ``b_c, b_s``::

      E    = sum_i [k_i - c_i (Ac + 2 b_c)_i - s_i (As + 2 b_s)_i] + 2 sum_{fixed-fixed} (1 - cos 4(phi_i - phi_j))
      dE_i = 8 [s_i (Ac + b_c)_i - c_i (As + b_s)_i]

  with ``k_i`` = free neighbours + 2 fixed neighbours, since ``cos 4(x_i - x_j) = c_i c_j + s_i s_j``
  and ``sin 4(x_i - x_j) = s_i c_j - c_i s_j``. About three times fewer transcendental evaluations
  than edges on the primal graph, no scatter, no full-field copy (``scripts/bench_objective.py``
  measures both). Each node's term is a small difference of numbers of size ``k_i``, formed before
  the sum: the energy's rounding stays near the gather form's (summing ``2 |edges|`` first and
  subtracting once would lose a hundred times more: about ``|edges| * eps``, 3e-12 on 13k edges,
  enough to stop a Newton line search near ``max |grad|`` 1e-9).

The neighbour sums ``A c, A s`` are one sparse CSR product on ``[n, 2W]`` (the rows transposed
to it and back), or, on a graph whose free nodes have at most :data:`GATHER_DEGREE` free
neighbours each (the dual graph of a triangle mesh), ``GATHER_DEGREE`` column gathers of the rows
in place, from a table of each node's neighbours in the CSR's order, padded with a column of zeros:
the same sums in the same order, so the same bits, without the two transposes
(``scripts/bench_objective.py`` measures both on both graphs).

On a surface the neighbour sums are those of the connection, ``P + i Q = W z`` with ``W_ij =
exp(4i rho_ij)`` (:func:`fftorch.graph_derived.connection_csr`, one CSR product on ``[2n, W]``), and
the fixed neighbours' phases are ``4 (phi_j + rho_ij)``: the same formulas with ``P, Q`` for
``A c, A s``.

Rows are independent in both (the sparse product and :func:`fftorch._rows.rowsum` compute each
row alone: a seed gives bitwise the same values alone as inside a batch, tested).
"""

from __future__ import annotations

import torch

from fftorch._rows import put_columns, rowsum, take_columns
from fftorch.energy import check_graph, energy_and_grad
from fftorch.graph import Graph

__all__ = ["field_objective", "OBJECTIVE_FORMS", "SOLVER_FORM"]

OBJECTIVE_FORMS = ("gather", "free")
#: The form of the gradient-driven solvers of the torch path (L-BFGS, gradient descent, Adam):
#: fewer transcendental calls, no scatter, and so no atomic sums on a GPU. Newton keeps the edge
#: form, whose energy keeps its relative precision near a zero-energy minimum (its line search to
#: ``max |grad|`` 1e-9 needs it; ``tests/test_optimizers.py``).
SOLVER_FORM = "free"
#: Most free neighbours per free node for which the ``"free"`` form sums by column gathers rather
#: than the CSR product (module docstring): 1.12 to 1.17 times faster in the L-BFGS loop on the dual
#: graph (3 neighbours), twice the product's time on a primal one (up to 7 on duck_fine),
#: ``scripts/bench_objective.py``.
GATHER_DEGREE = 3


def field_objective(graph: Graph, form: str = "gather"):
    """The energy as a function of the free angles, with the boundary at ``graph.boundary_angle``.

    Args:
        form: ``"gather"`` or ``"free"`` (module docstring); the same function up to rounding.

    Returns:
        ``(objective, to_full)``: ``objective(x [B, n_free]) -> (energy [B], grad [B, n_free])``
        and ``to_full(x [B, n_free]) -> theta [B, N]``. Rows are independent: any subset of seeds
        may be evaluated.
    """
    if form not in OBJECTIVE_FORMS:
        raise ValueError(f'Invalid objective form "{form}". Must be one of {set(OBJECTIVE_FORMS)}')
    free = check_graph(graph).free_index
    base = graph.boundary_angle.detach()  # [N], free entries overwritten

    def to_full(x: torch.Tensor) -> torch.Tensor:
        full = base.to(x.dtype).expand(x.shape[0], -1).clone()  # [B, N]
        return put_columns(full, free, x)

    if form == "free":
        return _FreeObjective(graph), to_full

    def objective(x: torch.Tensor):
        e, g = energy_and_grad(to_full(x), graph, form)
        return e, take_columns(g, free)

    return objective, to_full


class _FreeObjective:
    """The ``"free"`` form: its constants are built once per dtype, on the graph's device.
    ``gather_degree``: the most free neighbours per node for column-gather sums (0: the CSR
    product on every graph, as the tests and ``scripts/bench_objective.py`` compare)."""

    def __init__(self, graph: Graph, gather_degree: int = GATHER_DEGREE):
        self.graph = graph
        self.gather_degree = gather_degree
        self._parts = {}

    def _build(self, dtype: torch.dtype):
        from fftorch.graph_derived import adjacency_csr, connection_csr

        g = self.graph
        i, j = g.edge_index
        free = g.free_index
        n = free.numel()
        phi = g.boundary_angle.detach().to(torch.float64)
        local = torch.full((g.n_nodes,), -1, dtype=torch.int64, device=i.device)
        local[free] = torch.arange(n, device=i.device)
        fi, fj = local[i] >= 0, local[j] >= 0
        ff, fb, bf, bb = fi & fj, fi & ~fj, ~fi & fj, ~fi & ~fj
        ff_edges = torch.stack([local[i[ff]], local[j[ff]]])
        if g.is_surface:  # the connection W on the free-free edges: P + iQ = W z
            rho = g.transport.detach().to(torch.float64)
            adjacency = connection_csr(ff_edges, rho[ff], n, dtype)
            # (free end, fixed end, the fixed end's phase seen from the free one: phi_b + rho_ab)
            ends = ((i[fb], phi[j[fb]] + rho[fb]), (j[bf], phi[i[bf]] - rho[bf]))
            fixed_pairs = phi[i[bb]] - phi[j[bb]] - rho[bb]
            neighbours = None
        else:
            adjacency = adjacency_csr(ff_edges, n, dtype)
            neighbours = _neighbour_table(adjacency, self.gather_degree)
            ends = ((i[fb], phi[j[fb]]), (j[bf], phi[i[bf]]))
            fixed_pairs = phi[i[bb]] - phi[j[bb]]
        # sums over each free node's fixed neighbours, in float64, then in the field's dtype. They
        # are made on the CPU, in edge order (both edge sets, one after the other): index_add_ adds
        # atomically on CUDA, in an order that could change from one build to the next, and with
        # it the last bits of a run. Off the CPU that is two copies to the host, at set-up.
        index = torch.cat([local[a] for a, _ in ends])  # (free end, fixed end): two edge sets
        phase = torch.cat([p for _, p in ends])
        trig = torch.stack([torch.cos(4.0 * phase), torch.sin(4.0 * phase)])
        if index.device.type != "cpu":
            index, trig = index.cpu(), trig.cpu()
        bc = torch.zeros(n, dtype=torch.float64).index_add_(0, index, trig[0]).to(i.device)
        bs = torch.zeros(n, dtype=torch.float64).index_add_(0, index, trig[1]).to(i.device)
        const = float(2.0 * (1.0 - torch.cos(4.0 * fixed_pairs)).sum())  # 0.0 without fixed-fixed edges
        k = torch.zeros(n, dtype=torch.float64, device=i.device)  # free neighbours + 2 fixed ones
        for ends, weight in ((local[i[ff]], 1.0), (local[j[ff]], 1.0), (local[i[fb]], 2.0), (local[j[bf]], 2.0)):
            k.index_add_(0, ends, torch.full(ends.shape, weight, dtype=torch.float64, device=i.device))
        return adjacency, bc.to(dtype), bs.to(dtype), k.to(dtype), const, neighbours

    def _constants(self, dtype: torch.dtype):
        """``(adjacency, b_c, b_s, k, const, neighbours)`` in ``dtype``, built on first use
        (``neighbours``: :func:`_neighbour_table`, or None where the sums are the CSR product)."""
        parts = self._parts.get(dtype)
        if parts is None:
            parts = self._parts[dtype] = self._build(dtype)
        return parts

    def _node_sums(self, x: torch.Tensor):
        """``(parts, c, s, A c, A s)`` at ``x [W, n]`` (a surface: the connection's ``P, Q``)."""
        parts = self._constants(x.dtype)
        adjacency, neighbours = parts[0], parts[5]
        w, n = x.shape
        x4 = 4.0 * x
        if neighbours is not None:  # [2W, n + 1]: c over s, a zero column for the table's padding
            z = torch.empty(2 * w, n + 1, dtype=x.dtype, device=x.device)
            z[:, n] = 0.0
            c, s = torch.cos(x4, out=z[:w, :n]), torch.sin(x4, out=z[w:, :n])
            sums = take_columns(z, neighbours[0])
            for column in neighbours[1:]:  # in the CSR's order: the product's sums, bit for bit
                sums += take_columns(z, column)
            return parts, c, s, sums[:w], sums[w:]
        c, s = torch.cos(x4), torch.sin(x4)
        if self.graph.is_surface:  # [W, 2n]: P and Q per row
            sums = (adjacency @ torch.cat([c, s], dim=1).T.contiguous()).T
            return parts, c, s, sums[:, : x.shape[1]], sums[:, x.shape[1] :]
        sums = (adjacency @ torch.cat([c, s]).T.contiguous()).T  # [2W, n]: A c and A s per row
        return parts, c, s, sums[:w], sums[w:]

    def __call__(self, x: torch.Tensor):
        (_, bc, bs, k, const, _), c, s, ac, as_ = self._node_sums(x)
        e = rowsum(k - c * (ac + 2.0 * bc) - s * (as_ + 2.0 * bs)) + const
        grad = 8.0 * (s * (ac + bc) - c * (as_ + bs))
        return e, grad

    def gradient(self, x: torch.Tensor) -> torch.Tensor:
        """The gradient alone, bit for bit ``self(x)[1]``, for a solver that steps without the
        energy."""
        (_, bc, bs, _, _, _), c, s, ac, as_ = self._node_sums(x)
        return 8.0 * (s * (ac + bc) - c * (as_ + bs))

    def gradient_t(self, xt: torch.Tensor) -> torch.Tensor:
        """The gradient in the node-major layout: ``xt [n, W]`` (column ``b`` is seed ``b``'s free
        angles) to ``[n, W]``, bit for bit ``self.gradient(xt.T).T``.

        For a solver that keeps its state node-major (Adam): the sparse product reads and writes
        that layout, so no transposed copy is made, where :meth:`gradient` transposes ``[2W, n]``
        to the product's ``[n, 2W]`` and back. The product's operand is the same matrix in both,
        and everything else is entry by entry, hence the same bits.
        """
        adjacency, bc, bs = self._constants(xt.dtype)[:3]
        n, w = xt.shape
        x4 = 4.0 * xt
        c, s = torch.cos(x4), torch.sin(x4)
        if self.graph.is_surface:  # [2n, W]: P over Q
            sums = adjacency @ torch.cat([c, s], dim=0)
            ac, as_ = sums[:n], sums[n:]
        else:  # [n, 2W]: A c beside A s
            sums = adjacency @ torch.cat([c, s], dim=1)
            ac, as_ = sums[:, :w], sums[:, w:]
        return 8.0 * (s * (ac + bc[:, None]) - c * (as_ + bs[:, None]))


def _neighbour_table(adjacency: torch.Tensor, max_degree: int) -> torch.Tensor | None:
    """long ``[K, n]``: row ``k`` holds each node's ``k``-th neighbour in the CSR's column order,
    ``n`` (a zero column) past its degree; ``K`` the largest degree. None where ``K`` exceeds
    ``max_degree``, or is 0."""
    crow, col = adjacency.crow_indices(), adjacency.col_indices()
    n = crow.numel() - 1
    degree = crow[1:] - crow[:-1]
    most = int(degree.max()) if n else 0
    if not 0 < most <= max_degree:
        return None
    node = torch.repeat_interleave(torch.arange(n, device=col.device), degree)
    table = torch.full((most, n), n, dtype=torch.int64, device=col.device)
    table[torch.arange(col.numel(), device=col.device) - crow[node], node] = col
    return table
