"""Primal and dual graphs of a triangle mesh (planar, or a curved surface), as index tensors.

Build once, solve many: everything topological is computed here, once; energies, solvers and
topology functions take the graph as an argument.

================  ==================  =========================================================
field             shape / dtype       meaning
================  ==================  =========================================================
kind              str                 ``"primal"`` (vertices/edges) or ``"dual"`` (triangles/
                                      dual edges)
n_nodes           int N               primal: the mesh vertices in file order; dual: the faces
                                      in file order
edge_index        long ``[2, E]``     each undirected edge once, ``edge_index[0] < [1]``, sorted
pos               float ``[N, 2]``    node positions (vertices, or triangle centroids)
boundary          bool ``[N]``        fixed nodes (primal: vertices on a boundary edge;
                                      dual: triangles with a boundary edge)
boundary_angle    float ``[N]``       fixed angle of boundary nodes (4-fold, length-weighted
                                      average of their boundary edges' outward normals),
                                      0 on free nodes
cycles            long ``[C, K]``     oriented (counter-clockwise) cycles whose index gives the
                                      singularities, padded with -1 (primal: the triangles,
                                      K = 3; dual: the ring of triangles around each interior
                                      vertex, K = max valence)
cycle_len         long ``[C]``        number of nodes of each cycle
cycle_pos         float ``[C, 2]``    where a singularity of that cycle is drawn (primal:
                                      triangle centroid; dual: the interior vertex)
cycle_src/dst     long ``[M]``        the cycles' directed edges, flattened (M = sum cycle_len)
cycle_of          long ``[M]``        the cycle each directed edge belongs to
cycle_site        long ``[C]``        the mesh element a cycle encloses, where its singularity
                                      sits (primal: the triangle; dual: the interior vertex)
loops             list of long ``[n]`` boundary nodes of each boundary loop (outer first, then
                                      holes), in boundary order (primal: the loops of
                                      :func:`fftorch.mesh.validate.boundary_loops`, each
                                      from its lowest vertex; dual: the boundary triangles
                                      along them, each once)
twist_paths       list of long ``[k]`` one node path per hole, from a node on the hole to a node
                                      on the outer boundary (see :func:`fftorch.twist`)
cycle_loop        long ``[C]``        the boundary loop each cycle is assigned to (an index into
                                      ``loops``: 0 the outer loop, ``h + 1`` hole ``h``): the
                                      nearest by distance along mesh edges (see below)
hole_src/dst      long ``[L]``        the directed edges of the canonical loops around the holes,
                                      flattened (see :func:`fftorch.hole_turning`)
hole_of           long ``[L]``        the hole (``0 .. H - 1``) each of those edges goes around
transport         float ``[E]``       on a curved surface, ``rho_ij`` of each edge (the energy
                                      term is ``2 (1 - cos 4 (theta_i - theta_j - rho_ij))``);
                                      None on a planar mesh (``docs/surfaces.md``)
edge_angle        float ``[E]``       on a surface, each edge's direction in its low end's frame
                                      (the index tie rule); None on a planar mesh
cycle_curvature   float ``[C]``       on a surface, the angle transport turns a vector by around
                                      each cycle (added to its index); None on a planar mesh
================  ==================  =========================================================

On a surface ``pos`` and ``cycle_pos`` are ``[., 3]``, angles are measured in each node's own
frame (``docs/surfaces.md`` section 2), the loop called outer is the longest, and there are no
canonical hole loops (``hole_src`` empty: ``hole_turning`` is not defined there).

Tensors live on one device; float tensors share one dtype (``graph.to(device, dtype)``).

**Cycles around holes.** Every cycle is assigned to one boundary loop (``cycle_loop``): its site
(``cycle_site``: the interior vertex on the dual graph, the triangle on the primal graph) is
measured by shortest-path distance along the mesh edges (Euclidean edge lengths, SciPy's
Dijkstra from all vertices of the loop at once), a triangle by the sum of its three vertices'
distances; the nearest loop wins, the lowest loop index among exact ties. The canonical loop
around hole ``h`` is the boundary of the union of the cycles assigned to it, without the part that
lies along the mesh boundary: the directed edges of those cycles whose reverse is walked by a
cycle assigned to another loop. Cycles run counter-clockwise, so the loop runs counter-clockwise
around the hole, the hole on its left (``docs/topology.md`` section 7).

Derived data, computed from the fields above on first use and memoised on the graph (by
:func:`functools.cached_property`; the code is in :mod:`fftorch.graph_derived`). Nothing else
writes on a graph, and ``graph.to(...)`` returns a copy that computes its own on its device/dtype:

==============================  ==================  ===============================================
member                          shape / dtype       meaning
==============================  ==================  ===============================================
``free_index``                  long ``[n_free]``   the free nodes, increasing (the columns of the
                                                    solvers' ``x [B, n_free]``)
``adjacency()``                 sparse CSR          symmetric 0/1 adjacency ``[N, N]`` in the
                                                    graph's dtype (the ``"sparse"`` energy form)
``free_colouring()``            long ``[N]``        greedy colouring of the free nodes, -1 on fixed
                                                    nodes (Gauss-Seidel smoothing)
``smoothing_classes(mode)``     tuple of triples    the smoothing solver's update classes, for
                                                    ``mode`` in ``SMOOTH_MODES``
``site_edges()``                long ``[2, S]``     edges between the sites where singularities sit
                                                    (distances between singularities)
==============================  ==================  ===============================================
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np
import torch

from fftorch import graph_derived
from fftorch.mesh import surface
from fftorch.mesh.validate import Mesh, boundary_loops

__all__ = ["Graph", "build_graph", "GRAPH_KINDS"]

GRAPH_KINDS = ("primal", "dual")


@dataclass(frozen=True, eq=False)
class Graph:
    """A frame-field graph; see the module docstring for the table of fields."""

    kind: str
    n_nodes: int
    edge_index: torch.Tensor
    pos: torch.Tensor
    boundary: torch.Tensor
    boundary_angle: torch.Tensor
    cycles: torch.Tensor
    cycle_len: torch.Tensor
    cycle_pos: torch.Tensor
    cycle_src: torch.Tensor
    cycle_dst: torch.Tensor
    cycle_of: torch.Tensor
    loops: tuple
    twist_paths: tuple
    cycle_site: torch.Tensor
    mesh: Mesh | None = None
    cycle_loop: torch.Tensor | None = None
    hole_src: torch.Tensor | None = None
    hole_dst: torch.Tensor | None = None
    hole_of: torch.Tensor | None = None
    transport: torch.Tensor | None = None
    edge_angle: torch.Tensor | None = None
    cycle_curvature: torch.Tensor | None = None

    @property
    def is_surface(self) -> bool:
        """True on a curved surface's graph (it has ``transport``), False on a planar mesh's."""
        return self.transport is not None

    def edge_ids(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """long ``[M]``: the column of ``edge_index`` of each edge ``{a[k], b[k]}`` (either
        direction); every pair must be an edge of the graph."""
        keys = self._edge_keys
        lo, hi = torch.minimum(a, b), torch.maximum(a, b)
        want = lo * self.n_nodes + hi
        pos = torch.searchsorted(keys, want).clamp_(max=max(keys.numel() - 1, 0))
        return pos

    @functools.cached_property
    def _edge_keys(self) -> torch.Tensor:
        i, j = self.edge_index
        return (i * self.n_nodes + j).contiguous()

    @property
    def n_edges(self) -> int:
        return int(self.edge_index.shape[1])

    @property
    def n_cycles(self) -> int:
        return int(self.cycles.shape[0])

    @property
    def n_holes(self) -> int:
        return max(len(self.loops) - 1, 0)

    @property
    def device(self) -> torch.device:
        return self.edge_index.device

    @property
    def dtype(self) -> torch.dtype:
        return self.pos.dtype

    @property
    def free(self) -> torch.Tensor:
        """bool ``[N]``: the nodes an optimiser may change."""
        return ~self.boundary

    @functools.cached_property
    def free_index(self) -> torch.Tensor:
        """long ``[n_free]``: indices of the free nodes, increasing (memoised)."""
        return graph_derived.free_index(self.boundary)

    @property
    def n_free(self) -> int:
        return int(self.free_index.shape[0])

    # -- derived data: computed on first use, memoised (see the module docstring) ------------------
    def adjacency(self) -> torch.Tensor:
        """The symmetric adjacency matrix as a sparse CSR tensor ``[N, N]`` of ones in the graph's
        dtype, on its device (memoised)."""
        return self._adjacency

    def connection(self) -> torch.Tensor:
        """A surface's connection matrix, real sparse CSR ``[2N, 2N]`` in the graph's dtype
        (memoised; :func:`fftorch.graph_derived.connection_csr`). ValueError on a planar graph."""
        if not self.is_surface:
            raise ValueError("a planar graph has no connection matrix (no transport): use graph.adjacency()")
        return self._connection

    @functools.cached_property
    def _connection(self) -> torch.Tensor:
        return graph_derived.connection_csr(self.edge_index, self.transport, self.n_nodes, self.dtype)

    def free_colouring(self) -> torch.Tensor:
        """long ``[N]``: a greedy colouring of the free nodes, -1 on fixed nodes (memoised; see
        :func:`fftorch.graph_derived.free_colouring`)."""
        return self._free_colouring

    def smoothing_classes(self, mode: str = "gauss-seidel") -> tuple:
        """The smoothing solver's update classes for ``mode`` in ``SMOOTH_MODES`` (``"jacobi"`` or
        ``"gauss-seidel"``), memoised per mode; see :func:`fftorch.graph_derived.smoothing_classes`."""
        if mode == "jacobi":
            return self._jacobi_classes
        if mode == "gauss-seidel":
            return self._gauss_seidel_classes
        raise ValueError(f'Invalid smoothing mode "{mode}". Must be one of {set(graph_derived.SMOOTH_MODES)}')

    def site_edges(self) -> torch.Tensor:
        """long ``[2, S]``: edges between the sites where singularities sit, the triangles (primal)
        or the mesh vertices (dual); memoised, see :func:`fftorch.graph_derived.site_edges`. Needs
        the mesh (graphs from :func:`build_graph`)."""
        return self._site_edges

    @functools.cached_property
    def _adjacency(self) -> torch.Tensor:
        return graph_derived.adjacency_csr(self.edge_index, self.n_nodes, self.dtype)

    @functools.cached_property
    def _free_colouring(self) -> torch.Tensor:
        return graph_derived.free_colouring(self.edge_index, self.boundary)

    @functools.cached_property
    def _jacobi_classes(self) -> tuple:
        return graph_derived.smoothing_classes(self.edge_index, self.boundary, "jacobi")

    @functools.cached_property
    def _gauss_seidel_classes(self) -> tuple:
        return graph_derived.smoothing_classes(self.edge_index, self.boundary, "gauss-seidel", self.free_colouring())

    @functools.cached_property
    def _site_edges(self) -> torch.Tensor:
        return graph_derived.site_edges(self.mesh, self.kind, self.device)

    def to(self, device=None, dtype: torch.dtype | None = None) -> "Graph":
        """A copy on ``device`` with float tensors in ``dtype`` (either may be None: unchanged).

        The copy starts with no derived data: it computes its own, on its device and dtype."""
        if dtype is not None and not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating point dtype, got {dtype}")
        changes = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                changes[f.name] = value.to(device=device, dtype=dtype if value.is_floating_point() else None)
            elif f.name in ("loops", "twist_paths"):
                changes[f.name] = tuple(t.to(device=device) for t in value)
        return dataclasses.replace(self, **changes)

    def __repr__(self) -> str:
        return (
            f"Graph(kind={self.kind!r}, {'surface, ' if self.is_surface else ''}nodes={self.n_nodes}, edges={self.n_edges}, "
            f"free={self.n_free}, cycles={self.n_cycles}, holes={self.n_holes}, "
            f"dtype={self.dtype}, device={self.device})"
        )


def build_graph(mesh: Mesh, kind: str, *, dtype: torch.dtype = torch.float64, device="cpu") -> Graph:
    """Build the ``"primal"`` or ``"dual"`` graph of a validated mesh (vectorised, no per-face loop)."""
    if kind not in GRAPH_KINDS:
        raise ValueError(f'Invalid graph kind "{kind}". Must be one of {set(GRAPH_KINDS)}')
    if not isinstance(mesh, Mesh):
        raise TypeError(f"mesh must be a fftorch.Mesh (use fftorch.load_mesh), got {type(mesh).__name__}")
    topo = _HalfEdges(mesh)
    parts = _primal(mesh, topo) if kind == "primal" else _dual(mesh, topo)
    _, _, vloops = boundary_loops(mesh.faces, mesh.n_vertices, mesh.vertices)  # outer first
    parts["loops"], parts["twist_paths"] = _loops_and_paths(mesh, topo, kind, parts, vloops)
    parts.update(_hole_loops(mesh, topo, kind, parts, [] if mesh.is_surface else vloops))
    g = Graph(mesh=mesh, **_tensors(parts))
    return g.to(device=device, dtype=dtype)


def _tensors(parts: dict) -> dict:
    out = {}
    for key, value in parts.items():
        if isinstance(value, np.ndarray):
            out[key] = torch.from_numpy(np.ascontiguousarray(value))
        elif key in ("loops", "twist_paths"):
            out[key] = tuple(torch.from_numpy(np.ascontiguousarray(x, dtype=np.int64)) for x in value)
        else:
            out[key] = value
    return out


class _HalfEdges:
    """Corner / half-edge tables of a CCW mesh (numpy, built once per graph construction).

    Corner ``c = 3 * f + k`` sits at vertex ``faces[f, k]`` and starts the half-edge
    ``faces[f, k] -> faces[f, (k + 1) % 3]``.
    """

    def __init__(self, mesh: Mesh):
        f = mesh.faces
        nv = mesh.n_vertices
        self.nv = nv
        self.src = f.reshape(-1)  # [3F]
        self.dst = f[:, [1, 2, 0]].reshape(-1)  # [3F]
        self.face = np.repeat(np.arange(f.shape[0]), 3)  # [3F]
        key = self.src * nv + self.dst
        order = np.argsort(key, kind="stable")
        self._sorted_key = key[order]
        self._order = order
        self.twin = self.find(self.dst, self.src)  # [3F], -1 on the boundary
        self.is_boundary = self.twin < 0  # [3F]
        self.boundary_vertex = np.zeros(nv, dtype=bool)
        self.boundary_vertex[self.src[self.is_boundary]] = True

    def find(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Corner index of half-edge ``a -> b`` for each pair, -1 where absent."""
        key = a * self.nv + b
        pos = np.searchsorted(self._sorted_key, key)
        pos = np.minimum(pos, self._sorted_key.size - 1)
        hit = self._sorted_key[pos] == key
        return np.where(hit, self._order[pos], -1)


# A node's 4-fold sum is "cancelled" when |z| <= CANCEL_RTOL * (sum of its edge lengths). Near
# cancellation arg(z) / 4 is ill-conditioned: a perturbation delta of the normals (rounding, or a
# small difference of edge lengths) moves it by about delta / (4 |z| / sum l). Below CANCEL_RTOL
# the corner takes its bisector instead, so the amplification never exceeds 1 / (4 CANCEL_RTOL) = 5.
# (Two equal edges cancel within 5% when their normals differ by 45 +- 1.4 degrees.)
CANCEL_RTOL = 0.05


def _edge_normals(mesh: Mesh, topo: "_HalfEdges"):
    """Boundary half-edges: ``(corner ids, length, unit outward normal as complex)``."""
    corners = np.flatnonzero(topo.is_boundary)
    d = mesh.vertices[topo.dst[corners]] - mesh.vertices[topo.src[corners]]  # [nb, 2]
    length = np.hypot(d[:, 0], d[:, 1])
    # CCW triangles: interior on the left, outward normal (dy, -dx)
    return corners, length, _complex(d[:, 1] / length, -(d[:, 0] / length))


def _complex(re: np.ndarray, im: np.ndarray) -> np.ndarray:
    """``re + i im`` keeping the sign of a zero ``im`` (``re + 1j * im`` turns ``-0.0`` into ``+0.0``,
    and ``numpy.angle`` of a negative real tells ``+pi`` from ``-pi`` by it)."""
    z = np.empty(re.shape, dtype=np.complex128)
    z.real, z.imag = re, im
    return z


def _fourth_power(n: np.ndarray) -> np.ndarray:
    """``n ** 4`` by products of the components (exact under ``n -> i n`` and ``n -> conj(n)``)."""
    x, y = n.real, n.imag
    c2, s2 = x * x - y * y, 2.0 * x * y  # n^2
    return _complex(c2 * c2 - s2 * s2, 2.0 * c2 * s2)


def _reduced_angle(z: np.ndarray) -> np.ndarray:
    """``arg(z) / 4`` in ``(-pi/4, pi/4]``: the two ends are the same cross, and ``numpy.angle``
    picks ``+pi`` or ``-pi`` for a negative real by the sign of a zero imaginary part, which a
    rotation by 90 degrees or a mirror can flip; ``pi/4`` is the one representative."""
    t = np.angle(z) / 4.0
    return np.where(t <= -np.pi / 4, t + np.pi / 2, t)


def _constrained_angles(mesh: Mesh, topo: "_HalfEdges", ends: tuple, n_nodes: int, normals: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fixed angles of boundary nodes: ``(boundary bool [N], angle float64 [N])``.

    ``ends`` holds, per half-edge, the node it constrains (primal: both ends, so two arrays;
    dual: its triangle). The angle is the 4-fold, length-weighted
    average ``arg(sum l_e n_e^4) / 4`` of the edges' outward unit normals ``n_e`` (complex),
    in ``(-pi/4, pi/4]``. ``n^4`` is a polynomial in the normal's components, so a rotation by a
    multiple of 90 degrees or a mirror maps the angles exactly (``docs/conventions.md`` section 5).

    Where the sum cancels or nearly does (``|z| <= CANCEL_RTOL * sum l_e``: two edges of
    similar lengths whose normals differ by about 45 degrees, as at a regular octagon's corners
    or a chamfer), ``arg(z)`` would be rounding noise, or decided by a small difference of the
    two edges' lengths. The angle is then the corner's bisector, ``arg((sum n_e)^4) / 4``: the
    direction of the mean normal, invariant under rigid motions, uniform scaling and mirrors.
    A triangle whose three edges are all boundary (a one-triangle mesh) and cancel takes the
    normal of the edge opposite its lowest-numbered vertex.

    On a surface the normals are in each node's own frame (``normals``: per end, the unit complex
    normal of each boundary half-edge there, :mod:`fftorch.mesh.surface`), and the same rule
    applies within the tangent plane.
    """
    if mesh.is_surface:
        corners = np.flatnonzero(topo.is_boundary)
        length = np.linalg.norm(mesh.vertices[topo.dst[corners]] - mesh.vertices[topo.src[corners]], axis=1)
        normal = normals[-1]
    else:
        corners, length, normal = _edge_normals(mesh, topo)
        normals = (normal,) * len(ends)
    z = np.zeros(n_nodes, dtype=np.complex128)
    total = np.zeros(n_nodes)
    mean = np.zeros(n_nodes, dtype=np.complex128)
    count = np.zeros(n_nodes, dtype=np.int64)
    for end, nrm in zip(ends, normals):  # the nodes each boundary edge constrains (primal: both ends; dual: its triangle)
        node = end[corners]
        np.add.at(z, node, length * _fourth_power(nrm))
        np.add.at(total, node, length)
        np.add.at(mean, node, nrm)
        np.add.at(count, node, 1)
    boundary = count > 0
    angle = np.where(boundary, _reduced_angle(z), 0.0)
    cancelled = boundary & (np.abs(z) <= CANCEL_RTOL * total)
    if cancelled.any():
        bisector = _reduced_angle(_fourth_power(mean))
        angle = np.where(cancelled, bisector, angle)
        whole = cancelled & (count == 3)  # a one-triangle mesh (dual node with three boundary edges)
        if whole.any():
            f = mesh.faces
            k = np.argmin(f, axis=1)  # the edge opposite corner k starts at corner k + 1
            opposite = 3 * np.arange(len(f)) + (k + 1) % 3
            sel = np.flatnonzero(whole)
            pos = np.searchsorted(corners, opposite[sel])
            angle[sel] = _reduced_angle(_fourth_power(normal[pos]))
    return boundary, angle


def _primal(mesh: Mesh, topo: _HalfEdges) -> dict:
    nv, f = mesh.n_vertices, mesh.faces
    a, b = np.minimum(topo.src, topo.dst), np.maximum(topo.src, topo.dst)
    keys = np.unique(a * nv + b)
    edge_index = np.stack([keys // nv, keys % nv])
    # a boundary vertex: the boundary edge leaving it and the one entering it
    extra, normals = {}, None
    if mesh.is_surface:
        frames = surface.SurfaceFrames(mesh)
        extra = surface.vertex_frames(mesh, frames, edge_index, topo.find)
        corners = np.flatnonzero(topo.is_boundary)
        normals = surface.primal_boundary_normals(frames, corners, topo.dst[corners])
    boundary, angle = _constrained_angles(mesh, topo, (topo.src, topo.dst), nv, normals)
    cycles = f.copy()
    nc = f.shape[0]
    return dict(
        **extra,
        kind="primal",
        n_nodes=nv,
        edge_index=edge_index,
        pos=mesh.vertices.copy(),
        boundary=boundary,
        boundary_angle=angle,
        cycles=cycles,
        cycle_len=np.full(nc, 3, dtype=np.int64),
        cycle_pos=mesh.vertices[f].mean(axis=1),
        cycle_src=topo.src.copy(),
        cycle_dst=topo.dst.copy(),
        cycle_of=topo.face.copy(),
        cycle_site=np.arange(nc, dtype=np.int64),
    )


def _dual(mesh: Mesh, topo: _HalfEdges) -> dict:
    nf = mesh.n_faces
    interior = ~topo.is_boundary & (topo.face < topo.face[np.maximum(topo.twin, 0)])
    edge_index = np.stack([topo.face[interior], topo.face[topo.twin[interior]]])  # f1 < f2
    order = np.lexsort((edge_index[1], edge_index[0]))
    edge_index = edge_index[:, order]
    cycles, cycle_len, centre = _vertex_rings(mesh, topo)
    extra, normals = {}, None
    if mesh.is_surface:
        frames = surface.SurfaceFrames(mesh)
        corner_of = np.flatnonzero(interior)[order]
        extra = surface.face_frames(frames, edge_index, corner_of, topo.twin[corner_of], centre)
        normals = (surface.dual_boundary_normals(frames, np.flatnonzero(topo.is_boundary)),)
    boundary, angle = _constrained_angles(mesh, topo, (topo.face,), nf, normals)
    valid = cycles >= 0
    nxt = np.roll(cycles, -1, axis=1)
    # the last valid entry of each ring wraps to its first
    last = cycle_len - 1
    rows = np.arange(cycles.shape[0])
    if rows.size:
        nxt[rows, last] = cycles[:, 0]
    return dict(
        **extra,
        kind="dual",
        n_nodes=nf,
        edge_index=edge_index,
        pos=mesh.vertices[mesh.faces].mean(axis=1),
        boundary=boundary,
        boundary_angle=angle,
        cycles=cycles,
        cycle_len=cycle_len,
        cycle_pos=mesh.vertices[centre],
        cycle_src=cycles[valid],
        cycle_dst=nxt[valid],
        cycle_of=np.broadcast_to(rows[:, None], cycles.shape)[valid],
        cycle_site=centre.astype(np.int64),
    )


def _vertex_rings(mesh: Mesh, topo: _HalfEdges):
    """Counter-clockwise rings of faces around interior vertices: (cycles [C, K], len [C], vertex [C])."""
    f = mesh.faces
    # Corner c at vertex v of face (v, p, q): the next face CCW around v holds half-edge v -> q.
    prev_vertex = f[:, [2, 0, 1]].reshape(-1)  # [3F]
    next_corner = topo.find(topo.src, prev_vertex)  # [3F]
    centre = np.flatnonzero(~topo.boundary_vertex)  # interior vertices, increasing
    valence = np.bincount(topo.src, minlength=topo.nv)
    corners = np.arange(topo.src.size)
    first = np.full(topo.nv, topo.src.size, dtype=np.int64)
    np.minimum.at(first, topo.src, corners)  # lowest corner at each vertex
    cur = first[centre]  # [C]
    length = valence[centre]  # [C]
    width = int(length.max()) if centre.size else 3
    cycles = np.full((centre.size, width), -1, dtype=np.int64)
    for t in range(width):  # loop over ring positions (<= max valence), vectorised over rings
        live = t < length
        cycles[live, t] = topo.face[cur[live]]
        cur = np.where(live, next_corner[cur], cur)
    return cycles, length.astype(np.int64), centre


def shortest_distances(n: int, i: np.ndarray, j: np.ndarray, w: np.ndarray, src: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shortest-path distances from the set ``src`` over undirected edges ``i - j`` of length ``w > 0``.

    Returns ``(dist float64 [n], pred int64 [n])``: ``dist`` (scipy's Dijkstra from all of ``src``
    at once) is inf where unreachable, ``pred[v]`` the lowest-index neighbour ``u`` with
    ``dist[u] + w_uv == dist[v]`` (-1 at sources and unreachable nodes), so among exactly tied
    shortest paths the choice is this rule's, not the search order's.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    tail = np.concatenate([i, j]).astype(np.int64)
    head = np.concatenate([j, i]).astype(np.int64)
    length = np.concatenate([w, w]).astype(np.float64)
    adj = coo_matrix((length, (tail, head)), shape=(n, n)).tocsr()
    dist = dijkstra(adj, directed=True, indices=np.unique(src), min_only=True) if len(src) else np.full(n, np.inf)
    tight = np.isfinite(dist[tail]) & (dist[tail] + length == dist[head])
    pred = np.full(n, n, dtype=np.int64)
    np.minimum.at(pred, head[tight], tail[tight])
    pred[pred == n] = -1
    return dist, pred


def _loops_and_paths(mesh: Mesh, topo: _HalfEdges, kind: str, parts: dict, vloops: list):
    if kind == "primal":
        loops = vloops
    else:
        # boundary triangles along each loop, in loop order, each once
        bc = np.flatnonzero(topo.is_boundary)
        face_of_edge_from = np.full(topo.nv, -1, dtype=np.int64)
        face_of_edge_from[topo.src[bc]] = topo.face[bc]
        loops = []
        for vl in vloops:  # loop over boundary loops (a handful)
            faces = face_of_edge_from[vl]
            keep = np.ones(faces.size, dtype=bool)
            keep[1:] = faces[1:] != faces[:-1]
            faces = faces[keep]
            _, first = np.unique(faces, return_index=True)
            loops.append(faces[np.sort(first)])
    paths = [_shortest_path(parts, src=loops[h], dst=loops[0]) for h in range(1, len(loops))]
    return loops, paths


def _hole_loops(mesh: Mesh, topo: _HalfEdges, kind: str, parts: dict, vloops: list) -> dict:
    """``cycle_loop`` and the canonical loops around the holes (``hole_src``, ``hole_dst``,
    ``hole_of``) for the boundary loops ``vloops`` (vertices, outer first); see the module
    docstring. Vectorised over cycles and edges; one Dijkstra per boundary loop."""
    src, dst, of = parts["cycle_src"], parts["cycle_dst"], parts["cycle_of"]
    n_cycles = parts["cycles"].shape[0]
    empty = np.zeros(0, dtype=np.int64)
    if len(vloops) < 2 or n_cycles == 0:
        return dict(cycle_loop=np.zeros(n_cycles, dtype=np.int64), hole_src=empty, hole_dst=empty.copy(), hole_of=empty.copy())
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    once = topo.is_boundary | (topo.src < topo.dst)  # each mesh edge once
    i, j = topo.src[once], topo.dst[once]
    w = np.hypot(*(mesh.vertices[i] - mesh.vertices[j]).T)
    adj = coo_matrix((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(topo.nv, topo.nv)).tocsr()
    dist = np.stack([dijkstra(adj, directed=True, indices=np.unique(loop), min_only=True) for loop in vloops])  # [n_loops, V]
    site = parts["cycle_site"]
    d = dist[:, site] if kind == "dual" else dist[:, mesh.faces[site]].sum(axis=2)  # [n_loops, C]
    cycle_loop = np.argmin(d, axis=0).astype(np.int64)  # the first loop among exact ties
    # the cycle edges of holes' cycles whose reverse a cycle of another loop walks
    own = cycle_loop[of]
    edges = np.flatnonzero(own > 0)
    if kind == "primal":  # cycle edge k is half-edge k: its reverse is its twin
        rev = topo.twin[edges]
        has_rev = rev >= 0
    else:
        n = parts["n_nodes"]
        key = src * n + dst
        order = np.argsort(key)
        sorted_key = key[order]
        rkey = dst[edges] * n + src[edges]
        at = np.minimum(np.searchsorted(sorted_key, rkey), sorted_key.size - 1)
        has_rev = sorted_key[at] == rkey
        rev = order[at]
    edges = edges[has_rev & (cycle_loop[of[np.where(has_rev, rev, 0)]] != own[edges])]
    edges = edges[np.argsort(own[edges], kind="stable")]  # grouped by hole, in cycle-edge order
    return dict(cycle_loop=cycle_loop, hole_src=src[edges].astype(np.int64), hole_dst=dst[edges].astype(np.int64), hole_of=(own[edges] - 1).astype(np.int64))


def _lengths(d: np.ndarray) -> np.ndarray:
    """Euclidean norms of the rows of ``d [n, 2]`` (``np.hypot``, as the planar graphs always had)
    or ``d [n, 3]`` (a surface)."""
    return np.hypot(d[:, 0], d[:, 1]) if d.shape[1] == 2 else np.linalg.norm(d, axis=1)


def _shortest_path(parts: dict, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Euclidean shortest path from any node of ``src`` to any node of ``dst`` through free nodes.

    Deterministic: distances from all of ``src`` at once (:func:`shortest_distances`); the end is
    the nearest ``dst`` node (the first in ``dst`` order among ties), and each step back goes to
    the lowest-index neighbour on a shortest path. Falls back to paths through fixed nodes when
    free nodes do not connect.
    """
    n = parts["n_nodes"]
    i, j = parts["edge_index"]
    pos = parts["pos"]
    w = _lengths(pos[i] - pos[j])
    ok_node = ~parts["boundary"]
    for restrict in (True, False):
        allowed = ok_node.copy()
        allowed[src] = True
        allowed[dst] = True
        keep = (allowed[i] & allowed[j]) if restrict else np.ones(i.size, dtype=bool)
        if restrict:
            # fixed nodes are only end points: no edge between two nodes of the same loop
            keep &= ~((np.isin(i, src) & np.isin(j, src)) | (np.isin(i, dst) & np.isin(j, dst)))
        dist, pred = shortest_distances(n, i[keep], j[keep], w[keep], src)
        reach = dist[dst]
        if np.isfinite(reach).any():
            end = int(dst[np.argmin(reach)])
            path = [end]
            while pred[path[-1]] >= 0:  # walk back along the path (length ~ sqrt(N))
                path.append(int(pred[path[-1]]))
            return np.array(path[::-1], dtype=np.int64)
    raise ValueError("boundary loops are not connected in the graph")
