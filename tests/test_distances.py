"""Distances between opposite-sign singularities against a naive breadth-first search per singularity."""

import collections

import numpy as np
import pytest
import torch

import fftorch
from fftorch.topology import opposite_distances, site_edges

from _meshes import annulus, disk


def _naive(index, graph):
    m = graph.mesh
    f = m.faces
    nb = collections.defaultdict(set)
    if graph.kind == "dual":  # vertices joined by mesh edges
        for a, b, c in f.tolist():
            for u, v in ((a, b), (b, c), (c, a)):
                nb[u].add(v)
                nb[v].add(u)
    else:  # triangles sharing an edge
        owner = collections.defaultdict(list)
        for t, tri in enumerate(f.tolist()):
            for k in range(3):
                owner[frozenset((tri[k], tri[(k + 1) % 3]))].append(t)
        for ts in owner.values():
            if len(ts) == 2:
                nb[ts[0]].add(ts[1])
                nb[ts[1]].add(ts[0])
    site = graph.cycle_site.tolist()
    out = []
    for row in index.tolist():
        cyc = [c for c, v in enumerate(row) if v]
        res = []
        for c in cyc:
            targets = {site[x] for x in cyc if np.sign(row[x]) == -np.sign(row[c])}
            dist, q, found = {site[c]: 0}, collections.deque([site[c]]), float("inf")
            while q:
                u = q.popleft()
                if u in targets:
                    found = dist[u]
                    break
                for v in nb[u]:
                    if v not in dist:
                        dist[v] = dist[u] + 1
                        q.append(v)
            res.append(found)
        out.append(res)
    return out


@pytest.mark.parametrize("kind", ["primal", "dual"])
@pytest.mark.parametrize("make", [lambda: disk(7), lambda: annulus(7)], ids=["disk", "annulus"])
def test_opposite_distances_match_naive_bfs(kind, make):
    g = fftorch.build_graph(make(), kind)
    theta = fftorch.initial_field(g, "random", range(5))  # many singularities of both signs
    index = fftorch.singularities(theta, g).index
    got = opposite_distances(index, g)
    assert [d.tolist() for d in got] == _naive(index, g)
    assert all(len(d) == int(n) for d, n in zip(got, (index != 0).sum(1)))


def test_no_opposite_is_inf_and_site_edges():
    g = fftorch.build_graph(disk(5), "primal")
    index = torch.zeros(2, g.n_cycles, dtype=torch.int64)
    index[0, 3] = 1  # alone: no opposite
    index[1, 3], index[1, 4] = 1, 1
    d = opposite_distances(index, g)
    assert d[0].tolist() == [float("inf")] and d[1].tolist() == [float("inf")] * 2
    e = site_edges(g)
    # triangles meet across the interior edges: all mesh edges minus the boundary loop's (one per boundary vertex)
    assert e.shape == (2, g.n_edges - int(g.boundary.sum()))
    assert site_edges(fftorch.build_graph(disk(5), "dual")).shape == (2, g.n_edges)  # vertices: every mesh edge
