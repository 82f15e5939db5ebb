"""Graph construction against naive (dictionary and loop) reference versions."""

import math

import numpy as np
import pytest
import torch

import fftorch
from _meshes import annulus, disk, fan, grid, mesh_files, random_graph


def naive_primal(mesh):
    """Edges, boundary vertices and 4-fold boundary angles with plain Python loops."""
    count = {}
    directed = {}
    for f in mesh.faces.tolist():
        for k in range(3):
            a, b = f[k], f[(k + 1) % 3]
            count[(min(a, b), max(a, b))] = count.get((min(a, b), max(a, b)), 0) + 1
            directed[(a, b)] = True
    edges = sorted(count)
    z = {}
    for (a, b) in directed:
        if (b, a) in directed:
            continue
        dx, dy = mesh.vertices[b] - mesh.vertices[a]
        length = math.hypot(dx, dy)
        normal = math.atan2(-dx, dy)  # interior on the left of a -> b
        for v in (a, b):
            z[v] = z.get(v, 0) + length * complex(math.cos(4 * normal), math.sin(4 * normal))
    angles = {v: math.atan2(w.imag, w.real) / 4 for v, w in z.items()}
    return edges, angles


def naive_dual(mesh):
    owner = {}
    for fi, f in enumerate(mesh.faces.tolist()):
        for k in range(3):
            owner[(f[k], f[(k + 1) % 3])] = fi
    edges = sorted({(min(fi, owner[(b, a)]), max(fi, owner[(b, a)])) for (a, b), fi in owner.items() if (b, a) in owner})
    z = {}
    for (a, b), fi in owner.items():
        if (b, a) in owner:
            continue
        dx, dy = mesh.vertices[b] - mesh.vertices[a]
        normal = math.atan2(-dx, dy)
        z[fi] = z.get(fi, 0) + math.hypot(dx, dy) * complex(math.cos(4 * normal), math.sin(4 * normal))
    angles = {f: math.atan2(w.imag, w.real) / 4 for f, w in z.items()}
    # rings: faces around each interior vertex, sorted by the angle of their centroid
    boundary_vertices = {a for (a, b) in owner if (b, a) not in owner}
    centroid = mesh.vertices[mesh.faces].mean(axis=1)
    rings = {}
    for fi, f in enumerate(mesh.faces.tolist()):
        for v in f:
            if v not in boundary_vertices:
                rings.setdefault(v, []).append(fi)
    for v, fs in rings.items():
        d = centroid[fs] - mesh.vertices[v]
        rings[v] = [fs[i] for i in np.argsort(np.arctan2(d[:, 1], d[:, 0]))]
    return edges, angles, rings


def same_cycle(a, b):
    """a equals b up to a cyclic rotation (same orientation)."""
    if len(a) != len(b):
        return False
    k = b.index(a[0]) if a[0] in b else -1
    return k >= 0 and b[k:] + b[:k] == a


def angle_equal(a, b):
    """Equal as crosses (modulo pi/2)."""
    d = (a - b + math.pi / 4) % (math.pi / 2) - math.pi / 4
    return abs(d) < 1e-12


MESHES = [grid, fan, disk, annulus]


@pytest.mark.parametrize("make", MESHES)
def test_primal_matches_naive(make):
    mesh = make()
    g = fftorch.build_graph(mesh, "primal")
    edges, angles = naive_primal(mesh)
    assert [tuple(e) for e in g.edge_index.T.tolist()] == edges
    assert g.n_nodes == mesh.n_vertices
    assert torch.equal(g.pos, torch.from_numpy(mesh.vertices))
    assert sorted(torch.nonzero(g.boundary).reshape(-1).tolist()) == sorted(angles)
    for v, a in angles.items():
        assert angle_equal(g.boundary_angle[v].item(), a)
    assert torch.equal(g.cycles, torch.from_numpy(mesh.faces))


@pytest.mark.parametrize("make", MESHES)
def test_dual_matches_naive(make):
    mesh = make()
    g = fftorch.build_graph(mesh, "dual")
    edges, angles, rings = naive_dual(mesh)
    assert [tuple(e) for e in g.edge_index.T.tolist()] == edges
    assert g.n_nodes == mesh.n_faces
    assert torch.allclose(g.pos, torch.from_numpy(mesh.vertices[mesh.faces].mean(axis=1)))
    assert sorted(torch.nonzero(g.boundary).reshape(-1).tolist()) == sorted(angles)
    for f, a in angles.items():
        assert angle_equal(g.boundary_angle[f].item(), a)
    assert g.n_cycles == len(rings)
    centres = {tuple(p) for p in g.cycle_pos.tolist()}
    assert centres == {tuple(mesh.vertices[v].tolist()) for v in rings}
    by_centre = {tuple(mesh.vertices[v].tolist()): r for v, r in rings.items()}
    for c in range(g.n_cycles):
        got = g.cycles[c, : g.cycle_len[c]].tolist()
        assert (g.cycles[c, g.cycle_len[c] :] == -1).all()
        assert same_cycle(got, by_centre[tuple(g.cycle_pos[c].tolist())])


@pytest.mark.parametrize("make", MESHES)
def test_euler_relations(make):
    mesh = make()
    p, d = fftorch.build_graph(mesh, "primal"), fftorch.build_graph(mesh, "dual")
    holes = p.n_holes
    assert mesh.n_vertices - p.n_edges + mesh.n_faces == 1 - holes
    n_boundary_edges = 3 * mesh.n_faces - 2 * d.n_edges
    assert p.n_edges == d.n_edges + n_boundary_edges
    assert sum(len(l) for l in p.loops) == n_boundary_edges  # one vertex per boundary edge
    assert p.n_cycles == mesh.n_faces and d.n_cycles == mesh.n_vertices - int(p.boundary.sum())
    # every cycle edge of the flattened layout joins consecutive ring entries
    assert int(d.cycle_len.sum()) == d.cycle_src.numel()


def test_corner_normals_use_fourfold_average():
    """At the square's corners the two normals are the same cross: angle 0 mod pi/2, not 45 degrees."""
    g = fftorch.build_graph(grid(3, 3), "primal")
    b = g.boundary_angle[g.boundary]
    assert all(angle_equal(a, 0.0) for a in b.tolist())
    corners = [0, 3, 12, 15]
    assert all(angle_equal(g.boundary_angle[c].item(), 0.0) for c in corners)


def test_loops_outer_first_and_ordered():
    mesh = annulus()
    g = fftorch.build_graph(mesh, "primal")
    assert g.n_holes == 1
    r = [np.hypot(*mesh.vertices[l.numpy()].T) for l in g.loops]
    assert np.allclose(r[0], 1.0) and np.allclose(r[1], 0.5)
    for loop in g.loops:  # consecutive loop vertices share a boundary edge
        pairs = {tuple(sorted(e)) for e in g.edge_index.T.tolist()}
        l = loop.tolist()
        assert all(tuple(sorted((l[k], l[(k + 1) % len(l)]))) in pairs for k in range(len(l)))
    # outer loop counter-clockwise: positive shoelace area
    p = mesh.vertices[g.loops[0].numpy()]
    assert 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]) > 0


def naive_dual_loop(mesh, walk):
    """The boundary triangles along a vertex loop: the triangle of each boundary half-edge leaving
    the walk's vertices, in walk order, each triangle once (where it first appears)."""
    owner = {(f[k], f[(k + 1) % 3]): t for t, f in enumerate(mesh.faces.tolist()) for k in range(3)}
    faces = []
    for v, w in zip(walk, walk[1:] + walk[:1]):
        if owner[(v, w)] not in faces:
            faces.append(owner[(v, w)])
    return faces


def shuffled(mesh, seed):
    from fftorch.mesh import mesh_from_arrays

    rng = np.random.default_rng(seed)
    perm, fperm = rng.permutation(mesh.n_vertices), rng.permutation(mesh.n_faces)
    return mesh_from_arrays(mesh.vertices[perm], np.argsort(perm)[mesh.faces][fperm])


@pytest.mark.parametrize("seed", [None, 3, 4])
@pytest.mark.parametrize("make", [annulus, disk, lambda: fftorch.load_mesh("rocker_coarse")], ids=["annulus", "disk", "rocker"])
def test_loops_are_the_mesh_boundary_loops(make, seed):
    """Both graphs take their loops from fftorch.mesh.boundary_loops (one routine): the primal
    loops are its walks, outer first, each from its lowest vertex; the dual loops the boundary
    triangles along them. Shuffled copies move the lowest vertex onto a hole."""
    from fftorch.mesh import boundary_loops

    mesh = make() if seed is None else shuffled(make(), seed)
    _, _, walks = boundary_loops(mesh.faces, mesh.n_vertices, mesh.vertices)
    p, d = fftorch.build_graph(mesh, "primal"), fftorch.build_graph(mesh, "dual")
    assert [l.tolist() for l in p.loops] == [w.tolist() for w in walks]
    assert all(l[0] == min(l) for l in (w.tolist() for w in walks))
    assert [l.tolist() for l in d.loops] == [naive_dual_loop(mesh, w.tolist()) for w in walks]
    assert all(l.dtype == torch.int64 for l in p.loops + d.loops)


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_twist_path_connects_hole_to_outer(kind):
    g = fftorch.build_graph(annulus(), kind)
    (path,) = g.twist_paths
    assert path[0].item() in set(g.loops[1].tolist()) and path[-1].item() in set(g.loops[0].tolist())
    assert not g.boundary[path[1:-1]].any()
    pairs = {tuple(e) for e in g.edge_index.T.tolist()}
    assert all(tuple(sorted(e)) in pairs for e in zip(path[:-1].tolist(), path[1:].tolist()))
    again = fftorch.build_graph(annulus(), kind)
    assert torch.equal(again.twist_paths[0], path)  # deterministic


def test_to_dtype_and_device(device):
    g = fftorch.build_graph(disk(4), "dual").to(device=device, dtype=torch.float32)
    assert g.pos.dtype == torch.float32 and g.boundary_angle.dtype == torch.float32
    assert g.edge_index.dtype == torch.int64 and g.edge_index.device.type == torch.device(device).type
    assert all(p.device.type == torch.device(device).type for p in g.twist_paths + g.loops)
    with pytest.raises(TypeError, match="floating point"):
        g.to(dtype=torch.int32)


def test_bad_kind_and_mesh():
    with pytest.raises(ValueError, match='Invalid graph kind "edges"'):
        fftorch.build_graph(grid(), "edges")
    with pytest.raises(TypeError, match="fftorch.Mesh"):
        fftorch.build_graph(np.zeros((3, 2)), "primal")


# -- derived data: explicit members of the graph, against naive constructions -----------------------
def naive_neighbours(g):
    nb = {v: set() for v in range(g.n_nodes)}
    for a, b in g.edge_index.T.tolist():
        nb[a].add(b)
        nb[b].add(a)
    return nb


def naive_greedy_colouring(g):
    """Sequential greedy colouring of the free nodes, highest priority first (the order the
    documentation names: a permutation drawn by NumPy's generator seeded 0)."""
    prio = np.random.default_rng(0).permutation(g.n_nodes)
    free = g.free.tolist()
    nb = naive_neighbours(g)
    colour = [-1] * g.n_nodes
    for v in sorted(range(g.n_nodes), key=lambda v: -prio[v]):
        if free[v]:
            used = {colour[u] for u in nb[v] if free[u]}
            colour[v] = next(c for c in range(g.n_nodes) if c not in used)
    return colour


@pytest.mark.parametrize("kind", ["primal", "dual"])
@pytest.mark.parametrize("make", [lambda: disk(5), lambda: annulus(4), grid], ids=["disk", "annulus", "grid"])
def test_free_colouring_is_the_sequential_greedy_colouring(kind, make):
    g = fftorch.build_graph(make(), kind)
    col = g.free_colouring()
    assert col.tolist() == naive_greedy_colouring(g)
    i, j = g.edge_index
    both = g.free[i] & g.free[j]
    assert not (col[i][both] == col[j][both]).any()  # proper


@pytest.mark.parametrize("kind", ["primal", "dual"])
def test_smoothing_classes_match_naive_neighbour_lists(kind):
    g = fftorch.build_graph(annulus(4), kind)
    nb = naive_neighbours(g)
    free = g.free_index.tolist()
    col = naive_greedy_colouring(g)
    for mode, groups in (("jacobi", [free]), ("gauss-seidel", [[v for v in free if col[v] == c] for c in range(max(col) + 1)])):
        classes = g.smoothing_classes(mode)
        assert [c[0].tolist() for c in classes] == groups
        for nodes, src, dst in classes:
            want = sorted((k, u) for k, v in enumerate(nodes.tolist()) for u in nb[v])  # sorted by (dst, src)
            assert list(zip(dst.tolist(), src.tolist())) == want
    with pytest.raises(ValueError, match='Invalid smoothing mode "sor"'):
        g.smoothing_classes("sor")


def test_adjacency_matches_dense_naive():
    g = fftorch.build_graph(disk(4), "dual")
    dense = torch.zeros(g.n_nodes, g.n_nodes, dtype=torch.float64)
    for a, b in g.edge_index.T.tolist():
        dense[a, b] = dense[b, a] = 1.0
    a = g.adjacency()
    assert a.layout == torch.sparse_csr and a.dtype == g.dtype
    assert torch.equal(a.to_dense(), dense)


def test_derived_data_is_memoised_and_follows_to(device):
    g = fftorch.build_graph(annulus(3), "dual")
    assert not hasattr(g, "_cache") and not hasattr(g, "_cached")
    assert g.free_index is g.free_index and g.free_colouring() is g.free_colouring()
    assert g.adjacency() is g.adjacency() and g.site_edges() is g.site_edges()
    assert all(g.smoothing_classes(m) is g.smoothing_classes(m) for m in ("jacobi", "gauss-seidel"))
    assert g.free_index.tolist() == [v for v in range(g.n_nodes) if not g.boundary[v]]
    h = g.to(device=device, dtype=torch.float32)
    on = torch.device(device).type
    assert h.free_index.device.type == on and torch.equal(h.free_index.cpu(), g.free_index)
    assert h.adjacency().dtype == torch.float32 and h.adjacency().device.type == on
    assert torch.equal(h.adjacency().to_dense().cpu().double(), g.adjacency().to_dense())
    assert h.free_colouring().device.type == on and torch.equal(h.free_colouring().cpu(), g.free_colouring())
    assert h.site_edges().device.type == on and torch.equal(h.site_edges().cpu(), g.site_edges())
    for mode in ("jacobi", "gauss-seidel"):
        for ours, theirs in zip(h.smoothing_classes(mode), g.smoothing_classes(mode)):
            assert all(a.device.type == on and torch.equal(a.cpu(), b) for a, b in zip(ours, theirs))


@pytest.mark.parametrize("path", mesh_files())
def test_real_meshes_build(path):
    """Every real mesh (shipped models; ../shared's where present): both graphs, Euler's formula."""
    mesh = fftorch.load_mesh(path)
    p, d = fftorch.build_graph(mesh, "primal"), fftorch.build_graph(mesh, "dual")
    assert p.n_holes == d.n_holes == len(p.twist_paths)
    assert mesh.n_vertices - p.n_edges + mesh.n_faces == 1 - p.n_holes, path.name
    assert int(d.cycle_len.min()) >= 3


def scipy_twist_path(g, h):
    """The twist path of hole ``h`` by scipy's Dijkstra (independent of fftorch's search)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    src, dst = g.loops[h + 1].numpy(), g.loops[0].numpy()
    i, j = g.edge_index.numpy()
    pos = g.pos.numpy()
    w = np.hypot(*(pos[i] - pos[j]).T)
    allowed = ~g.boundary.numpy()
    allowed[src] = allowed[dst] = True
    keep = allowed[i] & allowed[j] & ~((np.isin(i, src) & np.isin(j, src)) | (np.isin(i, dst) & np.isin(j, dst)))
    n = g.n_nodes
    adj = coo_matrix((w[keep], (i[keep], j[keep])), shape=(n, n)).tocsr()
    dist, pred, _ = dijkstra(adj, directed=False, indices=src, min_only=True, return_predecessors=True)
    path = [int(dst[np.argmin(dist[dst])])]
    while pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    return path[::-1], float(dist[dst].min())


@pytest.mark.parametrize("path", mesh_files())
def test_twist_paths_are_scipy_dijkstra_paths(path):
    """Every real mesh, both graphs: one path per hole, the same nodes as scipy's Dijkstra gives."""
    mesh = fftorch.load_mesh(path)
    for kind in ("primal", "dual"):
        g = fftorch.build_graph(mesh, kind)
        assert len(g.twist_paths) == g.n_holes
        for h, ours in enumerate(g.twist_paths):
            ref, length = scipy_twist_path(g, h)
            assert ours.tolist() == ref, (path.name, kind, h)


def naive_dijkstra(n, i, j, w, src):
    """Distances from the set ``src`` by a textbook heap-based Dijkstra in plain Python."""
    import heapq

    adj = [[] for _ in range(n)]
    for a, b, c in zip(i.tolist(), j.tolist(), w.tolist()):
        adj[a].append((b, c))
        adj[b].append((a, c))
    dist = [math.inf] * n
    heap = [(0.0, int(s)) for s in set(src.tolist())]
    for _, s in heap:
        dist[s] = 0.0
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        for v, c in adj[u]:
            if d + c < dist[v]:
                dist[v] = d + c
                heapq.heappush(heap, (d + c, v))
    return np.array(dist)


def test_shortest_distances_match_dijkstra_exactly():
    """Distances bit for bit as a plain Dijkstra's; pred is the lowest-index tight neighbour."""
    from fftorch.graph import shortest_distances

    rng = np.random.default_rng(3)
    for trial in range(60):
        n, i, j = random_graph(rng, 2, 300, 4, min_edges=1)
        ok = i != j
        key = np.unique(np.minimum(i[ok], j[ok]) * n + np.maximum(i[ok], j[ok]))
        i, j = key // n, key % n
        # lattice-like lengths on half the trials: many exactly tied paths
        w = rng.integers(1, 4, i.size).astype(float) if trial % 2 else rng.uniform(0.1, 2.0, i.size)
        if trial % 7 == 0:  # no edges at all
            i, j, w = i[:0], j[:0], w[:0]
        src = rng.integers(0, n, int(rng.integers(1, 4)))  # may repeat a node
        dist, pred = shortest_distances(n, i, j, w, src)
        assert dist.dtype == np.float64 and pred.dtype == np.int64
        assert np.array_equal(dist, naive_dijkstra(n, i, j, w, src))
        length = {}
        for a, b, c in zip(i.tolist(), j.tolist(), w.tolist()):
            length[a, b] = length[b, a] = c
        for v in range(n):
            tight = sorted(u for u in range(n) if (u, v) in length and np.isfinite(dist[u]) and dist[u] + length[u, v] == dist[v])
            assert pred[v] == (tight[0] if tight and v not in src else -1)
    dist, pred = shortest_distances(5, np.array([0]), np.array([1]), np.array([1.0]), np.array([], dtype=np.int64))
    assert np.isinf(dist).all() and (pred == -1).all()  # no source: nothing reachable
