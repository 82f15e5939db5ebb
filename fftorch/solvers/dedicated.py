"""The dedicated solver (``docs/dedicated.md``): relax to unit vectors, one linear solve, normalise.

With ``v_i = (cos 4 theta_i, sin 4 theta_i)`` the energy is ``v^T L v`` (``L`` the graph Laplacian).
Dropping ``|v_i| = 1`` leaves the linear system ``L_II v_I = -L_IB v_B`` (free nodes ``I``, fixed
nodes ``B``), solved here by a sparse LU factorisation (SciPy's SuperLU) in float64 with the two
components as two right-hand sides. Then ``theta_i = atan2(v_i) / 4``; no division by ``|v_i|`` is
made, so nodes where the relaxed vector nearly vanishes (at singularities) keep a well-defined
angle (``atan2(0, 0) = 0``), and ``norm`` reports ``|v_i|`` so callers can see them.

On a surface (``docs/surfaces.md``) ``z_i = exp(4i theta_i)`` and the energy is ``z^H L z`` with the
connection Laplacian ``L = D - W``, ``W_ij = exp(4i rho_ij)`` (Hermitian): with a boundary, the
complex system ``L_II z_I = W_IB z_B``; on a closed surface, with nothing fixed, the smoothest
unit field of Knoppel et al. 2013 ("Globally optimal direction fields"): the eigenvector of the
smallest eigenvalue of ``L`` (SciPy's ``eigsh``, shift-invert just below 0, a fixed start vector),
its phase fixed so that its largest entry is real and positive. Where that eigenvalue repeats (a
symmetric surface), the member of its eigenspace of lowest normalised energy
(:func:`_smallest_eigenvector`; ``DedicatedResult.multiplicity`` says how often it repeats).

It takes no start and no seed: ``SOLVERS["dedicated"]`` is registered with ``seeded=False``, and
:func:`fftorch.solve` repeats its one field for every seed asked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fftorch.energy import check_graph
from fftorch.graph import Graph

__all__ = ["DedicatedResult", "solve_dedicated"]


@dataclass(frozen=True)
class DedicatedResult:
    """Result of :func:`solve_dedicated`.

    Attributes:
        theta: ``[N]`` angles in the graph's dtype and device (boundary nodes at their fixed angle).
        vector: ``[N, 2]`` the relaxed (non-unit) vectors ``v`` (boundary rows are unit vectors).
        norm: ``[N]`` ``|v|``; near 0 at singularities.
        residual: relative residual ``|L_II v_I + L_IB v_B| / |L_IB v_B|`` of the solve (float64);
            on a closed surface ``|L z - lambda z| / |z|``.
        multiplicity: on a closed surface, how often the smallest eigenvalue repeats (1 elsewhere;
            see :func:`_smallest_eigenvector`).
    """

    theta: torch.Tensor
    vector: torch.Tensor
    norm: torch.Tensor
    residual: float
    multiplicity: int = 1


def _laplacian_blocks(graph: Graph):
    from scipy.sparse import coo_matrix

    n = graph.n_nodes
    i, j = graph.edge_index.cpu().numpy()
    fixed = graph.boundary.cpu().numpy()
    w = np.ones(i.size)
    adj = coo_matrix((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n)).tocsr()
    deg = np.asarray(adj.sum(axis=1)).reshape(-1)
    free = np.flatnonzero(~fixed)
    bnd = np.flatnonzero(fixed)
    a_ii = adj[free][:, free]
    a_ib = adj[free][:, bnd]
    return free, bnd, deg[free], a_ii, a_ib


def _check_free_components_touch_boundary(graph: Graph, free, a_ii, a_ib) -> None:
    from scipy.sparse.csgraph import connected_components

    n_comp, label = connected_components(a_ii, directed=False)
    touches = np.zeros(n_comp, dtype=bool)
    touching_nodes = np.asarray(a_ib.sum(axis=1)).reshape(-1) > 0
    touches[label[touching_nodes]] = True
    if not touches.all():
        raise ValueError(
            f"{graph.kind} graph: {int((~touches).sum())} groups of free nodes touch no boundary node; "
            "the dedicated system is singular"
        )


def solve_dedicated(graph: Graph) -> DedicatedResult:
    """Solve the relaxed problem on ``graph`` (CPU, float64) and return the normalised field.

    The result comes back in the graph's dtype and on its device. Raises ``ValueError`` when a group
    of free nodes is not connected to any fixed node (the system would be singular).
    """
    from scipy.sparse import diags
    from scipy.sparse.linalg import splu

    check_graph(graph)
    if graph.is_surface:
        return _solve_surface(graph)
    free, bnd, deg, a_ii, a_ib = _laplacian_blocks(graph)
    theta_b = graph.boundary_angle.detach().cpu().double().numpy()[bnd]
    v_b = np.stack([np.cos(4 * theta_b), np.sin(4 * theta_b)], axis=1)  # [nb, 2]
    n = graph.n_nodes
    vec = np.zeros((n, 2))
    vec[bnd] = v_b
    residual = 0.0
    if free.size:
        _check_free_components_touch_boundary(graph, free, a_ii, a_ib)
        l_ii = (diags(deg) - a_ii).tocsc()  # [nf, nf], SPD
        rhs = a_ib @ v_b  # -L_IB v_B = A_IB v_B, [nf, 2]
        lu = splu(l_ii)
        v_i = lu.solve(rhs)
        scale = np.linalg.norm(rhs)
        residual = float(np.linalg.norm(l_ii @ v_i - rhs) / scale) if scale > 0 else float(np.linalg.norm(l_ii @ v_i))
        vec[free] = v_i
    theta = np.arctan2(vec[:, 1], vec[:, 0]) / 4.0
    theta[bnd] = theta_b  # exactly the fixed angles
    to = dict(dtype=graph.dtype, device=graph.device)
    return DedicatedResult(
        theta=torch.from_numpy(theta).to(**to),
        vector=torch.from_numpy(vec).to(**to),
        norm=torch.from_numpy(np.hypot(vec[:, 0], vec[:, 1])).to(**to),
        residual=residual,
    )


def _connection(graph: Graph):
    """``(W, deg)``: the Hermitian connection (SciPy CSR, complex) and the node degrees. The
    transport is the float64 one of the graph's mesh where the graph has a mesh (a float32 graph's
    rounded transport would split the repeated eigenvalues of a symmetric surface)."""
    from scipy.sparse import coo_matrix

    n = graph.n_nodes
    i, j = graph.edge_index.cpu().numpy()
    rho = graph.transport
    if graph.mesh is not None and graph.dtype != torch.float64:
        from fftorch.graph import build_graph

        rho = build_graph(graph.mesh, graph.kind).transport
    w = np.exp(4j * rho.detach().cpu().double().numpy())  # W_ij, i < j
    wmat = coo_matrix((np.concatenate([w, np.conj(w)]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n)).tocsr()
    deg = np.bincount(np.concatenate([i, j]), minlength=n).astype(np.float64)
    return wmat, deg


#: Eigenpairs computed on a closed surface, to see how often the smallest eigenvalue repeats.
EIGENPAIRS = 6
#: Eigenvalues within this relative distance of the smallest are the same eigenvalue.
REPEATED_RTOL = 1e-6


def _normalised_energy(z: np.ndarray, i: np.ndarray, j: np.ndarray, w: np.ndarray) -> float:
    u = z / np.maximum(np.abs(z), 1e-300)
    return float(np.sum(np.abs(u[i] - w * u[j]) ** 2))


def _smallest_eigenvector(graph: Graph, lap, wmat, deg) -> tuple[np.ndarray, float, int]:
    """``(z, eigenvalue, multiplicity)`` of the smallest eigenvalue of ``lap``.

    Where it repeats (a symmetric surface: the sphere's is fourfold, a torus of revolution's
    twofold), every unit vector of its eigenspace is an equally smooth relaxed field, but their
    normalised fields differ, in energy and even in topology. The one returned is then the
    eigenspace's field of lowest normalised energy, by a local search (SciPy's L-BFGS-B over the
    eigenspace's coordinates) from each eigenvector ARPACK returned; it depends on the mesh as
    numbered (another numbering can give another, equally low, member).
    """
    from scipy.optimize import minimize
    from scipy.sparse.linalg import ArpackNoConvergence, eigsh

    n = lap.shape[0]
    k = min(EIGENPAIRS, n - 2)
    sigma = -1e-8 * float(deg.max())
    try:
        values, vectors = eigsh(lap, k=k, sigma=sigma, which="LM", v0=np.ones(n, dtype=np.complex128), ncv=min(n, max(2 * k + 1, 40)))
    except ArpackNoConvergence as exc:
        raise ValueError(f"{graph.kind} graph: the eigensolver did not converge on the connection Laplacian ({exc})") from None
    order = np.argsort(values)
    values, vectors = values[order], vectors[:, order]
    same = np.abs(values - values[0]) <= REPEATED_RTOL * max(abs(values[0]), 1e-12)
    d = int(same.sum())
    basis = vectors[:, :d]
    if d == 1:
        return basis[:, 0], float(values[0]), 1
    coo = wmat.tocoo()
    upper = coo.row < coo.col
    i, j, w = coo.row[upper], coo.col[upper], coo.data[upper]

    def f(c):
        return _normalised_energy(basis @ (c[:d] + 1j * c[d:]), i, j, w)

    best = None
    for start in range(d):  # a local search from each eigenvector
        c0 = np.zeros(2 * d)
        c0[start] = 1.0
        res = minimize(f, c0, method="L-BFGS-B", options=dict(maxiter=200))
        if best is None or res.fun < best.fun - 1e-12:
            best = res
    z = basis @ (best.x[:d] + 1j * best.x[d:])
    return z / np.linalg.norm(z), float(values[0]), d


def _solve_surface(graph: Graph) -> DedicatedResult:
    from scipy.sparse import diags
    from scipy.sparse.linalg import splu

    wmat, deg = _connection(graph)
    lap = (diags(deg) - wmat).tocsc()  # Hermitian, positive semi-definite
    fixed = graph.boundary.cpu().numpy()
    free, bnd = np.flatnonzero(~fixed), np.flatnonzero(fixed)
    theta_b = graph.boundary_angle.detach().cpu().double().numpy()[bnd]
    n = graph.n_nodes
    z = np.zeros(n, dtype=np.complex128)
    z[bnd] = np.exp(4j * theta_b)
    residual, multiplicity = 0.0, 1
    if bnd.size and free.size:
        l_ii = lap[free][:, free].tocsc()
        rhs = -(lap[free][:, bnd] @ z[bnd])
        _check_free_components_touch_boundary(graph, free, abs(l_ii), abs(lap[free][:, bnd]))
        z_i = splu(l_ii).solve(rhs)
        scale = np.linalg.norm(rhs)
        residual = float(np.linalg.norm(l_ii @ z_i - rhs) / scale) if scale > 0 else float(np.linalg.norm(l_ii @ z_i))
        z[free] = z_i
    elif not bnd.size:  # a closed surface: the smallest eigenvector
        if n < 4:
            raise ValueError(f"{graph.kind} graph: {n} nodes, too few for the eigensolver")
        z, value, multiplicity = _smallest_eigenvector(graph, lap, wmat, deg)
        top = int(np.argmax(np.abs(z)))
        z = z * (np.abs(z[top]) / z[top])  # the largest entry real and positive
        z = z / np.abs(z).max()
        residual = float(np.linalg.norm(lap @ z - value * z) / np.linalg.norm(z))
    theta = np.angle(z) / 4.0
    theta[bnd] = theta_b
    vec = np.stack([z.real, z.imag], axis=1)
    to = dict(dtype=graph.dtype, device=graph.device)
    return DedicatedResult(
        theta=torch.from_numpy(theta).to(**to),
        vector=torch.from_numpy(vec).to(**to),
        norm=torch.from_numpy(np.abs(z)).to(**to),
        residual=residual,
        multiplicity=multiplicity,
    )
