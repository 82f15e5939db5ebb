"""The frame-field energy ``E(theta) = sum over edges 2 (1 - cos(4 theta_i - 4 theta_j))``.

Two vectorised forms (``docs/conventions.md`` section 6), both batched over seeds
(``theta [B, N] -> [B]``):

* ``"gather"`` (default): gather the two end angles of every edge, ``4 sin^2(2 (theta_i -
  theta_j))`` per edge (the same value as ``2 (1 - cos)``, without its cancellation near 0), and
  ``index_add`` the gradient ``8 sin(4 theta_i - 4 theta_j)`` back to the nodes.
* ``"sparse"``: one sparse adjacency product ``A @ [c | s]`` with ``c = cos 4 theta``,
  ``s = sin 4 theta``: ``E = 2|E| - (c.Ac + s.As)`` and ``dE/dtheta = 8 (s Ac - c As)``.

``scripts/bench_core.py`` measures both. ``"gather"`` is the default: 1.6 to 2.4 times faster
on the dual graph of that benchmark, within 20% of ``"sparse"`` on the primal one, more accurate
in float32, and the form whose rows are bitwise independent of each other (the batched L-BFGS
relies on that; a sparse product's kernel depends on the number of right-hand sides).

As a loss in a pipeline: :class:`FrameFieldEnergy` (an ``nn.Module`` with a ``reduction`` and a
``free_only`` mode that keeps the boundary fixed), and :func:`with_boundary`, the full field of
given free angles.

On a curved surface each edge compares the crosses through the graph's transport (``docs/surfaces.md``):
``E = sum 2 (1 - cos 4 (theta_i - theta_j - rho_ij))``, ``rho = graph.transport``. A planar graph has
no transport (``None``) and takes exactly the code it always took; the ``"sparse"`` form of a
surface multiplies by the connection matrix (:func:`fftorch.graph_derived.connection_csr`).
"""

from __future__ import annotations

import torch

from fftorch._rows import put_columns, rowsum, take_columns
from fftorch.graph import Graph
from fftorch.graph_derived import adjacency_csr, connection_csr, free_index

__all__ = [
    "energy",
    "energy_and_grad",
    "hessian_operator",
    "hessian_vector_product",
    "with_boundary",
    "FrameFieldEnergy",
    "ENERGY_FORMS",
    "REDUCTIONS",
]

ENERGY_FORMS = ("gather", "sparse")
REDUCTIONS = ("none", "sum", "mean")


def check_graph(graph, name: str = "graph") -> Graph:
    """``graph`` itself if it is a :class:`fftorch.Graph`; else a TypeError naming the parameter
    (a :class:`fftorch.Mesh` gets the call that builds its graph)."""
    if not isinstance(graph, Graph):
        hint = ' (build one with fftorch.build_graph(mesh, "primal") or "dual")' if type(graph).__name__ == "Mesh" else ""
        raise TypeError(f"{name} must be a fftorch.Graph, got {type(graph).__name__}{hint}")
    return graph


def _check_rows(x, n: int, device: torch.device, name: str, size: str, owner: str, fix: str) -> tuple[torch.Tensor, bool]:
    """``x`` as ``[B, n]`` (a ``[n]`` input becomes ``B = 1``) and whether it was 1-D."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating point tensor, got {x.dtype}")
    squeeze = x.dim() == 1
    t = x.unsqueeze(0) if squeeze else x
    if t.dim() != 2 or t.shape[1] != n:
        raise ValueError(f"{name} must be [{size}] or [B, {size}] with {size}={n}, got {list(x.shape)}")
    if t.device != device:
        raise ValueError(f"{name} is on {t.device} but the {owner} is on {device}: {fix}")
    return t, squeeze


def _check_theta(theta: torch.Tensor, graph: Graph) -> tuple[torch.Tensor, bool]:
    check_graph(graph)
    return _check_rows(theta, graph.n_nodes, graph.device, "theta", "N", "graph", "use graph.to(theta.device)")


def edge_difference(t: torch.Tensor, edge_index: torch.Tensor, transport: torch.Tensor | None = None) -> torch.Tensor:
    """``theta_i - theta_j`` per edge ``[B, E]``, less the edge's transport ``rho_ij`` on a surface."""
    i, j = edge_index
    d = take_columns(t, i) - take_columns(t, j)  # [B, E]
    return d if transport is None else d - transport.to(t.dtype)


def _gather_energy(t: torch.Tensor, edge_index: torch.Tensor, transport: torch.Tensor | None = None) -> torch.Tensor:
    d = edge_difference(t, edge_index, transport)  # [B, E]
    return 4.0 * rowsum(torch.sin(2.0 * d).square())  # [B]


def _sparse_parts(t: torch.Tensor, a: torch.Tensor, surface: bool):
    """``c, s`` and the neighbour sums ``P, Q`` (``A c, A s`` on a planar graph, ``W z`` on a surface)."""
    c, s = torch.cos(4.0 * t), torch.sin(4.0 * t)  # [B, N]
    if not surface:
        return (c, s, *_adjacency_matmul(a, c, s))
    if a.dtype != c.dtype:
        a = a.to(c.dtype)
    n = c.shape[1]
    out = (a @ torch.cat([c, s], dim=1).T).T  # [B, 2N]
    return c, s, out[:, :n], out[:, n:]


def _sparse_energy(t: torch.Tensor, a: torch.Tensor, n_edges: int, surface: bool = False) -> torch.Tensor:
    c, s, ac, as_ = _sparse_parts(t, a, surface)
    return 2.0 * n_edges - rowsum(c * ac + s * as_)


def _sparse_matrix(graph: Graph) -> torch.Tensor:
    """The matrix of the ``"sparse"`` form: the adjacency, or a surface's connection (memoised)."""
    return graph.connection() if graph.is_surface else graph.adjacency()


def _scatter_free(x: torch.Tensor, free: torch.Tensor, boundary_angle: torch.Tensor) -> torch.Tensor:
    """``theta [B, N]``: ``boundary_angle`` (in ``x``'s dtype) with the columns ``free`` set to ``x``."""
    full = boundary_angle.detach().to(x.dtype).expand(x.shape[0], -1).clone()  # [B, N]
    return put_columns(full, free, x)


def with_boundary(x: torch.Tensor, graph: Graph) -> torch.Tensor:
    """The full field of free angles: ``x [B, n_free]`` (or ``[n_free]``) to ``theta [B, N]`` (or
    ``[N]``), boundary nodes at ``graph.boundary_angle``, free nodes (``graph.free_index`` order)
    from ``x``, in ``x``'s dtype.

    Differentiable in ``x``: ``energy(with_boundary(x, graph), graph)`` is the energy with the
    boundary held fixed, and autograd gives gradients for the free angles only.
    """
    check_graph(graph)
    t, squeeze = _check_rows(x, graph.n_free, graph.device, "x", "n_free", "graph", "use graph.to(x.device)")
    full = _scatter_free(t, graph.free_index, graph.boundary_angle)
    return full[0] if squeeze else full


def energy(theta: torch.Tensor, graph: Graph, form: str = "gather") -> torch.Tensor:
    """Energy per seed.

    Args:
        theta: float ``[N]`` or ``[B, N]`` angles in radians (all nodes, boundary included).
        graph: the graph, on ``theta``'s device.
        form: ``"gather"`` or ``"sparse"`` (same value; see the module docstring).

    Returns:
        ``[B]`` energies (``[1]`` for a ``[N]`` input), differentiable by autograd, in ``theta``'s dtype.
    """
    t, _ = _check_theta(theta, graph)
    if form == "gather":
        return _gather_energy(t, graph.edge_index, graph.transport)
    if form == "sparse":
        return _sparse_energy(t, _sparse_matrix(graph), graph.n_edges, graph.is_surface)
    raise ValueError(f'Invalid energy form "{form}". Must be one of {set(ENERGY_FORMS)}')


def energy_and_grad(theta: torch.Tensor, graph: Graph, form: str = "gather") -> tuple[torch.Tensor, torch.Tensor]:
    """Energy ``[B]`` and its analytic gradient ``[B, N]`` (all nodes; no autograd involved).

    ``dE/dtheta_i = 8 sum_j sin(4 theta_i - 4 theta_j)`` (``- 4 rho_ij`` on a surface).
    Optimisers zero the fixed nodes' entries.
    """
    t, _ = _check_theta(theta, graph)
    t = t.detach()
    if form == "gather":
        i, j = graph.edge_index
        d4 = 4.0 * edge_difference(t, graph.edge_index, graph.transport)  # [B, E]
        e = 4.0 * rowsum(torch.sin(0.5 * d4).square())  # [B]
        g_edge = 8.0 * torch.sin(d4)  # [B, E]
        grad = torch.zeros_like(t)
        grad.index_add_(1, i, g_edge)
        grad.index_add_(1, j, -g_edge)
        return e, grad
    if form == "sparse":
        c, s, ac, as_ = _sparse_parts(t, _sparse_matrix(graph), graph.is_surface)
        e = 2.0 * graph.n_edges - rowsum(c * ac + s * as_)
        return e, 8.0 * (s * ac - c * as_)
    raise ValueError(f'Invalid energy form "{form}". Must be one of {set(ENERGY_FORMS)}')


def hessian_operator(theta: torch.Tensor, graph: Graph):
    """The exact Hessian of the energy at ``theta``, as a batched operator ``v [B, N] -> H v [B, N]``.

    Per edge ``e = (i, j)`` with ``d = theta_i - theta_j``: ``d^2 E_e / d d^2 = 32 cos(4 d)``, so
    ``(H v)_i += 32 cos(4 d) (v_i - v_j)`` and ``(H v)_j -= 32 cos(4 d) (v_i - v_j)``. The edge
    curvatures ``[B, E]`` are computed once here; each product costs one gather and two scatters
    over the edges. The Hessian is over all nodes; restrict to free nodes by zeroing the fixed
    entries of ``v`` and reading the free entries of ``H v``. Rows (seeds) are independent.

    Args:
        theta: ``[N]`` or ``[B, N]`` angles (detached; no autograd involved).
        graph: the graph, on ``theta``'s device.
    """
    t, _ = _check_theta(theta, graph)
    i, j = graph.edge_index
    curvature = edge_curvature(t, graph)  # [B, E]

    def apply(v: torch.Tensor) -> torch.Tensor:
        if not isinstance(v, torch.Tensor):
            raise TypeError(f"v must be a torch.Tensor, got {type(v).__name__}")
        if v.shape != t.shape:
            raise ValueError(f"v must be {list(t.shape)} like theta, got {list(v.shape)}")
        return curvature_product(curvature, v, graph)

    return apply


def edge_curvature(theta: torch.Tensor, graph: Graph) -> torch.Tensor:
    """``32 cos(4 (theta_i - theta_j - rho_ij))`` per edge, ``[B, N] -> [B, E]`` (:func:`hessian_operator`'s)."""
    return 32.0 * torch.cos(4.0 * edge_difference(theta, graph.edge_index, graph.transport).detach())


def curvature_product(curvature: torch.Tensor, v: torch.Tensor, graph: Graph) -> torch.Tensor:
    """``H v`` for the Hessian of the edge curvatures ``[B, E]`` (:func:`edge_curvature`), ``v [B, N]``."""
    i, j = graph.edge_index
    q = curvature * (take_columns(v, i) - take_columns(v, j))  # [B, E]
    out = torch.zeros_like(v)
    out.index_add_(1, i, q)
    out.index_add_(1, j, -q)
    return out


def hessian_vector_product(theta: torch.Tensor, v: torch.Tensor, graph: Graph) -> torch.Tensor:
    """``H(theta) v`` for ``theta, v [B, N]`` (see :func:`hessian_operator`)."""
    t, squeeze = _check_theta(theta, graph)
    if not isinstance(v, torch.Tensor):
        raise TypeError(f"v must be a torch.Tensor, got {type(v).__name__}")
    out = hessian_operator(t, graph)(v.unsqueeze(0) if squeeze else v)
    return out[0] if squeeze else out


def _adjacency_matmul(a: torch.Tensor, c: torch.Tensor, s: torch.Tensor):
    """``(A c^T)^T, (A s^T)^T`` for ``c, s [B, N]`` with one sparse product on ``[N, 2B]``."""
    if a.dtype != c.dtype:
        a = a.to(c.dtype)
    b = c.shape[0]
    rhs = torch.cat([c, s], dim=0).T  # [N, 2B]
    out = (a @ rhs).T  # [2B, N]
    return out[:b], out[b:]


def _version(t: torch.Tensor):
    """The tensor's in-place version counter (None for inference tensors, which have none)."""
    try:
        return t._version
    except RuntimeError:
        return None


class FrameFieldEnergy(torch.nn.Module):
    """The energy as a loss module: ``FrameFieldEnergy(graph)(theta)`` -> ``[B]``.

    Args:
        graph: the graph whose tensors the module copies into its buffers.
        form: ``"gather"`` (default) or ``"sparse"`` (see :func:`energy`).
        reduction: ``"none"`` (default: one energy per seed, ``[B]``), ``"sum"`` or ``"mean"``
            over the seeds (a scalar).
        free_only: when True, ``forward`` takes the free angles ``x [B, n_free]`` (or
            ``[n_free]``; columns in ``graph.free_index`` order) and puts the boundary at the
            ``boundary_angle`` buffer (:meth:`full_field`): the boundary stays fixed and autograd
            gives gradients for the free angles only. When False, ``forward`` takes every angle,
            ``theta [B, N]``, and boundary nodes receive gradients like the others.

    Buffers (what ``forward`` reads, so ``module.to(device, dtype)``, ``load_state_dict`` and
    in-place edits of them take effect; ``state_dict`` holds them):

    * ``edge_index`` long ``[2, E]``: the edges of the energy.
    * ``boundary`` bool ``[N]``: the fixed nodes; the free angles of ``free_only`` are the other
      nodes, in increasing order.
    * ``boundary_angle`` float ``[N]``: the fixed angles (read by ``free_only`` and
      :meth:`full_field`; follows ``module.to(dtype)``).
    * ``transport`` float ``[E]`` on a surface's graph (``rho_ij`` of each edge), None on a planar one.

    What the module derives from its buffers (the free-node index, the sparse adjacency) is
    recomputed whenever a buffer is replaced or edited in place (its version counter moves;
    edits through ``.data`` bypass the counter and are not seen). To keep the boundary fixed
    while optimising every angle instead, zero the gradient's boundary entries, or use
    :func:`with_boundary` on a free-angle parameter.

    Example (``docs/conventions.md`` section 6)::

        loss = FrameFieldEnergy(graph, free_only=True, reduction="sum")
        x = loss.free_angles(initial_field(graph, "random", range(8))).requires_grad_(True)
        loss(x).backward()                      # x.grad: [8, n_free]
        theta = loss.full_field(x.detach())     # [8, N], boundary at graph.boundary_angle
    """

    def __init__(self, graph: Graph, form: str = "gather", *, reduction: str = "none", free_only: bool = False):
        super().__init__()
        check_graph(graph)
        if form not in ENERGY_FORMS:
            raise ValueError(f'Invalid energy form "{form}". Must be one of {set(ENERGY_FORMS)}')
        if reduction not in REDUCTIONS:
            raise ValueError(f'Invalid reduction "{reduction}". Must be one of {set(REDUCTIONS)}')
        self.form = form
        self.reduction = reduction
        self.free_only = bool(free_only)
        self.kind = graph.kind
        self.register_buffer("edge_index", graph.edge_index.clone())
        self.register_buffer("boundary", graph.boundary.clone())
        self.register_buffer("boundary_angle", graph.boundary_angle.clone())
        # a surface's transport (None on a planar graph: no buffer in the state dict)
        self.register_buffer("transport", None if graph.transport is None else graph.transport.clone())
        self._memo = {}  # name -> (source buffer, its version, value derived from it)

    @property
    def n_nodes(self) -> int:
        return int(self.boundary.shape[0])

    def _derived(self, key, source, make):
        """``make(source)``, memoised while ``source`` (a tensor, or a tuple of tensors) is the same
        tensor(s) at the same version(s)."""
        sources = source if isinstance(source, tuple) else (source,)
        versions = tuple(_version(t) for t in sources)
        hit = self._memo.get(key)
        if hit is not None and all(a is b for a, b in zip(hit[0], sources)) and None not in versions and hit[1] == versions:
            return hit[2]
        value = make(source)
        self._memo[key] = (sources, versions, value)
        return value

    def free_index(self) -> torch.Tensor:
        """long ``[n_free]``: the nodes not in the ``boundary`` buffer, increasing."""
        return self._derived("free_index", self.boundary, free_index)

    def _check(self, x: torch.Tensor, free_angles: bool) -> tuple[torch.Tensor, bool]:
        device = self.edge_index.device
        if free_angles:
            return _check_rows(x, int(self.free_index().shape[0]), device, "x", "n_free", "module", "use module.to(x.device)")
        return _check_rows(x, self.n_nodes, device, "theta", "N", "module", "use module.to(theta.device)")

    def full_field(self, x: torch.Tensor) -> torch.Tensor:
        """Free angles ``x [B, n_free]`` (or ``[n_free]``) to the full field ``[B, N]`` (or
        ``[N]``), boundary at the ``boundary_angle`` buffer, in ``x``'s dtype; differentiable."""
        t, squeeze = self._check(x, True)
        full = _scatter_free(t, self.free_index(), self.boundary_angle)
        return full[0] if squeeze else full

    def free_angles(self, theta: torch.Tensor) -> torch.Tensor:
        """The free columns ``[B, n_free]`` (or ``[n_free]``) of a full field ``[B, N]`` (or ``[N]``)."""
        t, squeeze = self._check(theta, False)
        x = t[:, self.free_index()]
        return x[0] if squeeze else x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Energies ``[B]`` (``[1]`` for a 1-D input) or their sum/mean, per ``reduction``; ``x``
        is ``theta [B, N]``, or the free angles ``[B, n_free]`` when ``free_only``."""
        t, _ = self._check(x, self.free_only)
        if self.free_only:
            t = _scatter_free(t, self.free_index(), self.boundary_angle)
        if self.form == "gather":
            e = _gather_energy(t, self.edge_index, self.transport)
        elif self.transport is None:
            a = self._derived(("adjacency", t.dtype), self.edge_index, lambda ei: adjacency_csr(ei, self.n_nodes, t.dtype))
            e = _sparse_energy(t, a, int(self.edge_index.shape[1]))
        else:
            a = self._derived(("connection", t.dtype), (self.edge_index, self.transport), lambda src: connection_csr(src[0], src[1], self.n_nodes, t.dtype))
            e = _sparse_energy(t, a, int(self.edge_index.shape[1]), True)
        if self.reduction == "sum":
            return e.sum()
        if self.reduction == "mean":
            return e.mean()
        return e

    def extra_repr(self) -> str:
        return (
            f"kind={self.kind!r}, nodes={self.n_nodes}, edges={self.edge_index.shape[1]}, form={self.form!r}, "
            f"reduction={self.reduction!r}, free_only={self.free_only}"
        )
