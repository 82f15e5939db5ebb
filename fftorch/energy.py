"""The frame-field energy ``E(theta) = sum over edges 2 (1 - cos(4 theta_i - 4 theta_j))``.

Two vectorised forms (MATH.md section 2), both batched over seeds (``theta [B, N] -> [B]``):

* ``"gather"`` (default): gather the two end angles of every edge, ``4 sin^2(2 (theta_i -
  theta_j))`` per edge (the same value as ``2 (1 - cos)``, without its cancellation near 0), and
  ``index_add`` the gradient ``8 sin(4 theta_i - 4 theta_j)`` back to the nodes.
* ``"sparse"``: one sparse adjacency product ``A @ [c | s]`` with ``c = cos 4 theta``,
  ``s = sin 4 theta``: ``E = 2|E| - (c.Ac + s.As)`` and ``dE/dtheta = 8 (s Ac - c As)``.

``scripts/bench_core.py`` measures both. ``"gather"`` is the default: 1.6 to 2.4 times faster
on the dual graph of that benchmark, within 20% of ``"sparse"`` on the primal one, more accurate
in float32, and the form whose rows are bitwise independent of each other (the batched L-BFGS
relies on that; a sparse product's kernel depends on the number of right-hand sides).
"""

from __future__ import annotations

import warnings

import torch

from fftorch._rows import rowsum
from fftorch.graph import Graph

__all__ = ["energy", "energy_and_grad", "hessian_operator", "hessian_vector_product", "FrameFieldEnergy", "ENERGY_FORMS"]

ENERGY_FORMS = ("gather", "sparse")


def _check_theta(theta: torch.Tensor, graph: Graph) -> tuple[torch.Tensor, bool]:
    if not isinstance(theta, torch.Tensor):
        raise TypeError(f"theta must be a torch.Tensor, got {type(theta).__name__}")
    if not theta.is_floating_point():
        raise TypeError(f"theta must be a floating point tensor, got {theta.dtype}")
    squeeze = theta.dim() == 1
    t = theta.unsqueeze(0) if squeeze else theta
    if t.dim() != 2 or t.shape[1] != graph.n_nodes:
        raise ValueError(f"theta must be [N] or [B, N] with N={graph.n_nodes}, got {list(theta.shape)}")
    if t.device != graph.device:
        raise ValueError(f"theta is on {t.device} but the graph is on {graph.device}: use graph.to(theta.device)")
    return t, squeeze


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
        i, j = graph.edge_index
        d = t[:, i] - t[:, j]  # [B, E]
        return 4.0 * rowsum(torch.sin(2.0 * d).square())  # [B]
    if form == "sparse":
        c, s = torch.cos(4.0 * t), torch.sin(4.0 * t)  # [B, N]
        ac, as_ = _adjacency_matmul(graph, c, s)
        return 2.0 * graph.n_edges - rowsum(c * ac + s * as_)
    raise ValueError(f'Invalid energy form "{form}". Must be one of {set(ENERGY_FORMS)}')


def energy_and_grad(theta: torch.Tensor, graph: Graph, form: str = "gather") -> tuple[torch.Tensor, torch.Tensor]:
    """Energy ``[B]`` and its analytic gradient ``[B, N]`` (all nodes; no autograd involved).

    ``dE/dtheta_i = 8 sum_j sin(4 theta_i - 4 theta_j)``. Optimisers zero the fixed nodes' entries.
    """
    t, _ = _check_theta(theta, graph)
    t = t.detach()
    if form == "gather":
        i, j = graph.edge_index
        d4 = 4.0 * (t[:, i] - t[:, j])  # [B, E]
        e = 4.0 * rowsum(torch.sin(0.5 * d4).square())  # [B]
        g_edge = 8.0 * torch.sin(d4)  # [B, E]
        grad = torch.zeros_like(t)
        grad.index_add_(1, i, g_edge)
        grad.index_add_(1, j, -g_edge)
        return e, grad
    if form == "sparse":
        c, s = torch.cos(4.0 * t), torch.sin(4.0 * t)
        ac, as_ = _adjacency_matmul(graph, c, s)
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
    curvature = 32.0 * torch.cos(4.0 * (t[:, i] - t[:, j]).detach())  # [B, E]

    def apply(v: torch.Tensor) -> torch.Tensor:
        if v.shape != t.shape:
            raise ValueError(f"v must be {list(t.shape)} like theta, got {list(v.shape)}")
        q = curvature * (v[:, i] - v[:, j])  # [B, E]
        out = torch.zeros_like(v)
        out.index_add_(1, i, q)
        out.index_add_(1, j, -q)
        return out

    return apply


def hessian_vector_product(theta: torch.Tensor, v: torch.Tensor, graph: Graph) -> torch.Tensor:
    """``H(theta) v`` for ``theta, v [B, N]`` (see :func:`hessian_operator`)."""
    t, squeeze = _check_theta(theta, graph)
    out = hessian_operator(t, graph)(v.unsqueeze(0) if squeeze else v)
    return out[0] if squeeze else out


def adjacency(graph: Graph) -> torch.Tensor:
    """The symmetric adjacency matrix as a sparse CSR tensor ``[N, N]`` (cached on the graph)."""

    def make():
        i, j = graph.edge_index
        idx = torch.cat([torch.stack([i, j]), torch.stack([j, i])], dim=1)
        val = torch.ones(idx.shape[1], dtype=graph.dtype, device=graph.device)
        n = graph.n_nodes
        coo = torch.sparse_coo_tensor(idx, val, (n, n), check_invariants=False).coalesce()
        with warnings.catch_warnings():  # "sparse CSR support is in beta"
            warnings.simplefilter("ignore", UserWarning)
            return coo.to_sparse_csr()

    return graph._cached("adjacency_csr", make)


def _adjacency_matmul(graph: Graph, c: torch.Tensor, s: torch.Tensor):
    """``(A c^T)^T, (A s^T)^T`` for ``c, s [B, N]`` with one sparse product on ``[N, 2B]``."""
    a = adjacency(graph)
    if a.dtype != c.dtype:
        a = a.to(c.dtype)
    b = c.shape[0]
    rhs = torch.cat([c, s], dim=0).T  # [N, 2B]
    out = (a @ rhs).T  # [2B, N]
    return out[:b], out[b:]


class FrameFieldEnergy(torch.nn.Module):
    """The energy as a loss module: ``FrameFieldEnergy(graph)(theta) -> [B]``.

    The graph's index tensors are registered as buffers, so ``module.to(device)`` moves them; the
    float buffers follow ``module.to(dtype)`` too. Differentiable by autograd.
    """

    def __init__(self, graph: Graph, form: str = "gather"):
        super().__init__()
        if form not in ENERGY_FORMS:
            raise ValueError(f'Invalid energy form "{form}". Must be one of {set(ENERGY_FORMS)}')
        self.form = form
        self.kind = graph.kind
        self.n_nodes = graph.n_nodes
        self.register_buffer("edge_index", graph.edge_index.clone())
        self.register_buffer("boundary", graph.boundary.clone())
        self.register_buffer("boundary_angle", graph.boundary_angle.clone())
        self._graph = graph

    def _current_graph(self) -> Graph:
        g = self._graph
        if g.device != self.edge_index.device or g.dtype != self.boundary_angle.dtype:
            g = g.to(device=self.edge_index.device, dtype=self.boundary_angle.dtype)
            self._graph = g
        return g

    def forward(self, theta: torch.Tensor) -> torch.Tensor:
        return energy(theta, self._current_graph(), self.form)

    def extra_repr(self) -> str:
        return f"kind={self.kind!r}, nodes={self.n_nodes}, edges={self.edge_index.shape[1]}, form={self.form!r}"
