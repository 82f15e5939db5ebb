"""Values that must be refused, and memory (issue 12): graphs with no free node, objective outputs
of the wrong shape, non-finite angles for the topology, arguments of the wrong type, and solves
whose working set does not fit in the memory available.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math

import numpy as np
import pytest
import torch

import fftorch
from fftorch.cli import main
from fftorch.energy import FrameFieldEnergy, energy_and_grad, hessian_operator, hessian_vector_product, with_boundary
from fftorch.init import INITS, front_field
from fftorch.mesh import mesh_from_arrays
from fftorch.solvers import _common
from fftorch.solvers import lbfgs as lbfgs_module
from fftorch.solvers import native
from fftorch.solvers.base import MemoryLimitError
from fftorch.solvers.dedicated import solve_dedicated
from fftorch.solvers import dispatch
from fftorch.solvers.dispatch import _native_plan
from fftorch.solvers.lbfgs import LBFGS_FORM
from fftorch.solvers.objective import field_objective
from fftorch.solvers.registry import SOLVERS
from fftorch.solvers.scipy_lbfgsb import scipy_lbfgsb, scipy_lbfgsb_runs
from fftorch.solvers.torch_lbfgs import torch_lbfgs
from fftorch.topology import cycle_rotation, opposite_distances, singularities, site_edges, twist

FIELDS = ("x", "fun", "grad_norm", "nit", "nfev", "status")


def assert_bitwise(a, b):
    for name in FIELDS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def strip(k: int = 3) -> fftorch.Mesh:
    """A 1 x k strip of squares, two triangles each: every vertex is on the boundary, and every
    triangle has a boundary edge."""
    v = np.array([[i, 0.0] for i in range(k + 1)] + [[i, 1.0] for i in range(k + 1)])
    faces = []
    for i in range(k):
        a, b, c, d = i, i + 1, k + 1 + i, k + 2 + i
        faces += [[a, b, d], [a, d, c]]
    return mesh_from_arrays(v, np.array(faces), source="strip")


def triangle() -> fftorch.Mesh:
    return mesh_from_arrays(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), np.array([[0, 1, 2]]), source="triangle")


NO_FREE = {
    "strip-primal": (strip, "primal"),
    "strip-dual": (strip, "dual"),
    "triangle-primal": (triangle, "primal"),
    "triangle-dual": (triangle, "dual"),
}


@pytest.fixture(scope="module", params=list(NO_FREE))
def no_free(request):
    make, kind = NO_FREE[request.param]
    g = fftorch.build_graph(make(), kind)
    assert g.n_free == 0 and g.n_nodes > 0
    return g


@pytest.fixture(scope="module")
def duck():
    return fftorch.build_graph(fftorch.load_mesh("duck_coarse"), "dual")


# --------------------------------------------------------------------------------------------
# 1. a graph with no free node


def test_no_free_node_inits_give_the_boundary(no_free):
    for init in INITS:
        theta = fftorch.initial_field(no_free, init, [0, 3])
        assert torch.equal(theta, no_free.boundary_angle.expand(2, -1)), init


@pytest.mark.parametrize("name", list(SOLVERS))
def test_no_free_node_every_solver(no_free, name):
    """Every registered solver returns the fixed field, its energy, no iteration, converged."""
    fixed = no_free.boundary_angle.expand(2, -1)
    e = fftorch.energy(fixed, no_free)
    solver = SOLVERS[name]
    if solver.seeded:
        objective, _ = field_objective(no_free)
        res = solver.fn(no_free, torch.zeros(2, 0, dtype=no_free.dtype), None)
        assert res.x.shape == (2, 0)
        assert torch.equal(res.fun, e.double())
        assert res.grad_norm.tolist() == [0.0, 0.0]
        assert res.nit.tolist() == [0, 0]
        assert res.status_names() == ["converged_grad"] * 2
    for init in INITS:
        r = fftorch.solve(no_free, name, init, seeds=[0, 1], backend="torch" if solver.native else "auto")
        assert torch.equal(r.theta, fixed)
        assert torch.equal(r.energy, e)
        assert r.iterations.tolist() == [0, 0]
        assert bool(r.converged.all())
        assert r.status == (["converged_grad"] * 2 if solver.seeded else ["solved"] * 2)
        assert r.singularities.count.tolist() == [0, 0]


@pytest.mark.skipif(not native.available(), reason="native backend not built")
@pytest.mark.parametrize("name", [n for n, s in SOLVERS.items() if s.native is not None])
def test_no_free_node_native(no_free, name):
    fixed = no_free.boundary_angle.expand(2, -1)
    r = fftorch.solve(no_free, name, "random", seeds=[0, 1], backend="native")
    assert r.backend == "native" and torch.equal(r.theta, fixed)
    assert r.iterations.tolist() == [0, 0] and r.status == ["converged_grad"] * 2
    x0 = torch.zeros(2, 0, dtype=no_free.dtype)
    res, ref = SOLVERS[name].native(no_free, x0, None), SOLVERS[name].fn(no_free, x0, None)
    assert res.x.shape == (2, 0) and res.grad_norm.tolist() == [0.0, 0.0]
    for field in ("nit", "nfev", "status"):  # the torch path's counters: no step, one evaluation
        assert torch.equal(getattr(res, field), getattr(ref, field)), field
    assert torch.allclose(res.fun, fftorch.energy(fixed, no_free).double(), rtol=1e-14, atol=0)


def test_no_free_torch_lbfgs_any_objective():
    """torch.optim.LBFGS cannot take an empty parameter: torch_lbfgs answers without it."""
    obj = lambda x: (x.sum(1) + 5.0, 2 * x)  # noqa: E731
    for stacked in (True, False):
        res = torch_lbfgs(obj, torch.zeros(3, 0, dtype=torch.float64), stacked=stacked)
        assert res.fun.tolist() == [5.0] * 3 and res.nit.tolist() == [0] * 3 and res.nfev.tolist() == [1] * 3
        assert res.status_names() == ["converged_grad"] * 3


# --------------------------------------------------------------------------------------------
# 2. objective outputs


def _bad_outputs(k, n):
    return [
        (lambda x: ((x**2).sum(1, keepdim=True), 2 * x), ValueError, rf"fun \[{k}\] and grad \[{k}, {n}\].*got fun \[{k}, 1\]"),
        (lambda x: ((x**2).sum(), 2 * x), ValueError, rf"got fun \[\] and grad \[{k}, {n}\]"),
        (lambda x: ((x**2).sum(1), 2 * x[:, :1]), ValueError, rf"got fun \[{k}\] and grad \[{k}, 1\]"),
        (lambda x: ((x**2).sum(1), 2 * x, None), TypeError, r"must return \(fun .*got a tuple of 3"),
        (lambda x: ((x**2).sum(1).tolist(), 2 * x), TypeError, r"as tensors, got \(list, Tensor\)"),
    ]


@pytest.mark.parametrize("case", range(5))
@pytest.mark.parametrize("entry", ["torch_lbfgs", "torch_lbfgs_stacked", "lbfgs"])
def test_objective_output_shape_refused(entry, case):
    x0 = torch.randn(3, 4, dtype=torch.float64)
    fn, exc, pattern = _bad_outputs(1 if entry == "torch_lbfgs" else 3, 4)[case]  # seed by seed: x [1, 4]
    opt = fftorch.LBFGSOptions(max_iter=5)
    with pytest.raises(exc, match=pattern):
        if entry == "lbfgs":
            fftorch.lbfgs(fn, x0, opt)
        else:
            torch_lbfgs(fn, x0, opt, stacked=entry == "torch_lbfgs_stacked")


def test_torch_lbfgs_refuses_a_lone_tensor():
    with pytest.raises(TypeError, match=r"objective must return \(fun \[2\], grad \[2, 3\]\), got Tensor"):
        torch_lbfgs(lambda x: (x**2).sum(1), torch.ones(2, 3, dtype=torch.float64), stacked=True)


# --------------------------------------------------------------------------------------------
# 3. non-finite angles


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_topology_refuses_non_finite_angles(bad):
    g = fftorch.build_graph(fftorch.load_mesh("ring_coarse"), "dual")
    assert g.n_holes >= 1
    theta = fftorch.initial_field(g, "random", range(3))
    theta[1, g.free_index[:2]] = bad
    theta[2, g.free_index[5]] = bad
    for fn in (singularities, twist, cycle_rotation):
        with pytest.raises(ValueError, match=r"theta has 3 non-finite values \(NaN or inf, in 2 of 3 fields\)"):
            fn(theta, g)
        with pytest.raises(ValueError, match=r"theta has 2 non-finite values"):
            fn(theta[1], g)
    ok = theta[0]
    assert singularities(ok, g).index.shape == (1, g.n_cycles) and twist(ok, g).shape == (1, g.n_holes)


# --------------------------------------------------------------------------------------------
# 4. wrong types


def test_mesh_for_graph_refused(duck):
    mesh = fftorch.load_mesh("duck_coarse")
    theta = fftorch.initial_field(duck, "zero", [0])
    x0 = theta[:, duck.free_index]
    calls = [
        lambda: fftorch.solve(mesh, "lbfgs"),
        lambda: fftorch.solve(mesh, "dedicated"),
        lambda: fftorch.energy(theta, mesh),
        lambda: energy_and_grad(theta, mesh),
        lambda: hessian_operator(theta, mesh),
        lambda: hessian_vector_product(theta, theta, mesh),
        lambda: with_boundary(x0, mesh),
        lambda: FrameFieldEnergy(mesh),
        lambda: singularities(theta, mesh),
        lambda: twist(theta, mesh),
        lambda: cycle_rotation(theta, mesh),
        lambda: site_edges(mesh),
        lambda: opposite_distances(torch.zeros(1, duck.n_cycles, dtype=torch.int64), mesh),
        lambda: fftorch.initial_field(mesh, "random", [0]),
        lambda: front_field(mesh),
        lambda: solve_dedicated(mesh),
        lambda: field_objective(mesh),
    ] + [lambda s=s: s.fn(mesh, x0) if s.seeded else s.fn(mesh) for s in SOLVERS.values()]
    for call in calls:
        with pytest.raises(TypeError, match=r"graph must be a fftorch.Graph, got Mesh \(build one with fftorch.build_graph"):
            call()


def test_wrong_types_name_the_parameter(duck):
    x0 = fftorch.initial_field(duck, "zero", [0])[:, duck.free_index]
    objective, _ = field_objective(duck)
    cases = [
        (lambda: fftorch.solve(duck, "lbfgs", options={"max_iter": 3}), r"options must be a fftorch.LBFGSOptions, got dict"),
        (lambda: fftorch.solve(duck, "lbfgs", options={"max_iter": 3}, backend="native"), r"options must be a fftorch.LBFGSOptions"),
        (lambda: fftorch.solve(duck, "dedicated", options={"max_iter": 3}), r"options must be a fftorch.LBFGSOptions"),
        (lambda: fftorch.lbfgs(objective, x0, {"max_iter": 3}), r"options must be a fftorch.LBFGSOptions, got dict"),
        (lambda: torch_lbfgs(objective, x0, {"max_iter": 3}), r"options must be a fftorch.LBFGSOptions, got dict"),
        (lambda: fftorch.solve(duck, "lbfgs", seeds="abc"), r"seeds must be integers, got 'abc' \(str\)"),
        (lambda: fftorch.solve(duck, 3), r"method must be a string, got int"),
        (lambda: fftorch.solve(duck, "lbfgs", init=0), r"init must be a string or None, got int"),
        (lambda: fftorch.solve(duck, "lbfgs", backend=None), r"backend must be a string, got NoneType"),
        (lambda: fftorch.solve(duck, "lbfgs", threads="2"), r"threads must be a positive int or None, got str"),
        (lambda: fftorch.initial_field(duck, None), r"init must be a string, one of random"),
        (lambda: fftorch.energy(x0.tolist(), duck), r"theta must be a torch.Tensor, got list"),
        (lambda: singularities(x0.numpy(), duck), r"theta must be a torch.Tensor, got ndarray"),
        (lambda: hessian_vector_product(fftorch.initial_field(duck, "zero", [0]), [0.0], duck), r"v must be a torch.Tensor, got list"),
        (lambda: opposite_distances([[0]], duck), r"index must be a torch.Tensor"),
    ] + [(lambda s=s: s.fn(duck, x0.tolist()), r"x0 must be a floating point tensor \[B, n_free\], got list") for s in SOLVERS.values() if s.seeded]
    for call, pattern in cases:
        with pytest.raises(TypeError, match=pattern):
            call()


# --------------------------------------------------------------------------------------------
# 5. memory: the history cap


def test_history_cap_gives_the_same_run_torch_path(duck):
    """A history above max_iter only allocates slots no run writes: the uncapped run (the class
    that runs it, called directly) is the capped one, with refills (chunk 3 of 7): the same
    counters and statuses, iterates within rounding (the direction's m x m solves are sized by the
    history, so their last bits may differ)."""
    objective, _ = field_objective(duck)
    x0 = fftorch.initial_field(duck, "random", range(7))[:, duck.free_index]
    for max_iter in (12, 40):
        limits = dict(max_iter=max_iter, max_eval=10 * max_iter)
        uncapped = lbfgs_module._Run(objective, x0, fftorch.LBFGSOptions(history_size=5 * max_iter, **limits), 3, None).result()
        capped = fftorch.lbfgs(objective, x0, fftorch.LBFGSOptions(history_size=max_iter, **limits), chunk_size=3)
        for name in ("nit", "nfev", "status"):
            assert torch.equal(getattr(uncapped, name), getattr(capped, name)), name
        torch.testing.assert_close(uncapped.x, capped.x, rtol=0, atol=1e-10)
        torch.testing.assert_close(uncapped.fun, capped.fun, rtol=1e-12, atol=0)
        assert int(capped.nit.max()) == max_iter  # the cap binds: some seed ran every iteration


def test_huge_history_runs_as_max_iter(duck, monkeypatch):
    """``--history 100000000`` no longer allocates 1e8 slots: the run equals history = max_iter."""
    objective, _ = field_objective(duck, LBFGS_FORM)  # the torch path's form
    x0 = fftorch.initial_field(duck, "random", range(4))[:, duck.free_index]
    huge = fftorch.lbfgs(objective, x0, fftorch.LBFGSOptions(history_size=10**8, max_iter=6))
    assert_bitwise(huge, fftorch.lbfgs(objective, x0, fftorch.LBFGSOptions(history_size=6, max_iter=6)))
    r = fftorch.solve(duck, "lbfgs", "random", range(4), fftorch.LBFGSOptions(history_size=10**8, max_iter=6), backend="torch")
    assert torch.equal(r.theta[:, duck.free_index], huge.x)


@pytest.mark.skipif(not native.available(), reason="native backend not built")
def test_history_cap_is_bitwise_identical_native(duck):
    x0 = fftorch.initial_field(duck, "random", range(5))[:, duck.free_index]
    uncapped = native.lbfgs_field(duck, x0, fftorch.LBFGSOptions(history_size=150, max_iter=30), threads=1)
    capped = native.lbfgs_field(duck, x0, fftorch.LBFGSOptions(history_size=30, max_iter=30), threads=1)
    assert_bitwise(uncapped, capped)
    options, _ = _native_plan(duck, x0, fftorch.LBFGSOptions(history_size=10**8, max_iter=30), 1)
    assert options.history_size == 30
    r = fftorch.solve(duck, "lbfgs", "random", range(5), fftorch.LBFGSOptions(history_size=10**8, max_iter=30), backend="native", threads=1)
    assert torch.equal(r.theta[:, duck.free_index], capped.x) and torch.equal(r.iterations, capped.nit)


def test_history_cap_is_identical_scipy(duck):
    x0 = fftorch.initial_field(duck, "random", range(2))[:, duck.free_index]
    res = scipy_lbfgsb(duck, x0, fftorch.LBFGSOptions(history_size=10**8, max_iter=15))
    runs = scipy_lbfgsb_runs(duck, x0.numpy(), history=200, max_iter=15)
    assert np.array_equal(res.x.numpy(), np.stack([r.x for r in runs]))
    assert res.nit.tolist() == [r.nit for r in runs] == [15, 15]


# --------------------------------------------------------------------------------------------
# 5. memory: estimates, chunks, refusals


def test_available_memory_is_plausible():
    avail = _common.available_memory("cpu")
    if avail is None:
        pytest.skip("no memory information on this system")
    with open("/proc/meminfo") as fh:
        total = int(next(line for line in fh if line.startswith("MemTotal:")).split()[1]) * 1024
    assert 0 < avail <= total


def _limit(monkeypatch, nbytes):
    monkeypatch.setattr(_common, "available_memory", lambda device: int(nbytes))


@pytest.mark.parametrize("method", ["lbfgs", "gd", "torch-lbfgs", "torch-lbfgs-seedwise", "adam", "smooth", "newton", "scipy-lbfgsb", "dedicated"])
def test_solve_refuses_what_does_not_fit(duck, monkeypatch, method):
    """Refused before anything is allocated (the solver is never called), in one line."""
    _limit(monkeypatch, 2**20)
    monkeypatch.setitem(SOLVERS, method, dataclasses.replace(SOLVERS[method], fn=None))  # a call would fail
    with pytest.raises(MemoryLimitError, match=rf"^{method} needs about [\d.]+ [MG]iB for 1000000 seeds x {duck.n_nodes} nodes, 1.0 MiB available$") as info:
        fftorch.solve(duck, method, seeds=range(10**6))
    assert isinstance(info.value, MemoryError) and isinstance(info.value, ValueError)


def test_lbfgs_chunk_shrinks_to_fit_and_results_are_identical(duck, monkeypatch):
    objective, _ = field_objective(duck, LBFGS_FORM)  # the torch path's form
    x0 = fftorch.initial_field(duck, "random", range(10))[:, duck.free_index]
    options = fftorch.LBFGSOptions(max_iter=25)
    whole = fftorch.lbfgs(objective, x0, options, chunk_size=None)
    n, m = duck.n_free, options.history_size
    per_row = _common.lbfgs_row_bytes(n, m, 8) + _common.field_eval_bytes(duck, 8)
    outputs = 10 * (n * 8 + 40)
    _limit(monkeypatch, (outputs + 3.5 * per_row) / _common.MEMORY_SHARE)
    seen = []
    real_init = lbfgs_module._Run.__init__

    def spy(self, objective, x0, opt, capacity, bar):
        seen.append(capacity)
        real_init(self, objective, x0, opt, capacity, bar)

    monkeypatch.setattr(lbfgs_module._Run, "__init__", spy)
    for chunk in (None, 8, "auto"):
        res = SOLVERS["lbfgs"].fn(duck, x0, options, chunk_size=chunk)
        assert_bitwise(res, whole)
    assert seen == [3, 3, 3]
    small = SOLVERS["lbfgs"].fn(duck, x0, options, chunk_size=2)  # a chunk that fits is kept
    assert_bitwise(small, whole)
    assert seen[-1] == 2


def test_lbfgs_refuses_when_one_seed_does_not_fit(duck, monkeypatch):
    objective, _ = field_objective(duck)
    x0 = fftorch.initial_field(duck, "random", range(4))[:, duck.free_index]
    _limit(monkeypatch, 2**20)
    n = duck.n_free
    pattern = rf"^lbfgs needs about [\d.]+ MiB for history 1000 x 1 seed x {n} nodes \(one at a time\), 1.0 MiB available$"
    with pytest.raises(MemoryLimitError, match=pattern):
        SOLVERS["lbfgs"].fn(duck, x0, fftorch.LBFGSOptions(history_size=1000, max_iter=5000))
    with pytest.raises(MemoryLimitError, match=r"^lbfgs needs about .* for history 100000 x 1 seed x 7 nodes"):
        fftorch.lbfgs(lambda x: ((x**2).sum(1), 2 * x), torch.ones(4, 7, dtype=torch.float64), fftorch.LBFGSOptions(history_size=100000, max_iter=2**31 - 1))


def test_torch_lbfgs_stack_refused(duck, monkeypatch):
    x0 = fftorch.initial_field(duck, "random", range(64))[:, duck.free_index]
    _limit(monkeypatch, 2**20)
    n = duck.n_free
    with pytest.raises(MemoryLimitError, match=rf"^torch-lbfgs needs about [\d.]+ MiB for history 10 x 64 seeds x {n} nodes, 1.0 MiB available$"):
        SOLVERS["torch-lbfgs"].fn(duck, x0, None)
    with pytest.raises(MemoryLimitError, match=rf"^torch-lbfgs-seedwise needs about .* for history 10 x 1 seed x {n} nodes"):
        SOLVERS["torch-lbfgs-seedwise"].fn(duck, x0, None)


@pytest.mark.skipif(not native.available(), reason="native backend not built")
def test_native_threads_shrink_to_fit(duck, monkeypatch):
    x0 = fftorch.initial_field(duck, "random", range(6))[:, duck.free_index]
    options = fftorch.LBFGSOptions(max_iter=20)
    reference = native.lbfgs_field(duck, x0, options, threads=2)
    per_thread = _common.native_thread_bytes(duck, 10, 8)
    outputs = 6 * (2 * duck.n_free * 8 + 32)
    _limit(monkeypatch, (outputs + 1.5 * per_thread) / _common.MEMORY_SHARE)
    assert _native_plan(duck, x0, options, 2)[1] == 1
    monkeypatch.setattr(dispatch, "solve_bytes", lambda graph, b: 0)  # solve's own fields: not under test here
    seen = []

    def spy(graph, x0, options, *, threads=None, chunk_size="auto", progress=False):
        seen.append(threads)
        return native.lbfgs_field(graph, x0, options, threads=threads, chunk_size=chunk_size, progress=progress)

    monkeypatch.setitem(SOLVERS, "lbfgs", dataclasses.replace(SOLVERS["lbfgs"], native=spy))
    r = fftorch.solve(duck, "lbfgs", "random", range(6), options, backend="native", threads=2)
    assert seen == [1]
    assert torch.equal(r.theta[:, duck.free_index], reference.x) and torch.equal(r.iterations, reference.nit)
    _limit(monkeypatch, outputs / _common.MEMORY_SHARE)
    with pytest.raises(MemoryLimitError, match=rf"^lbfgs \(native\) needs about .* for history 10 x 1 seed x {duck.n_free} nodes \(one at a time\)"):
        _native_plan(duck, x0, options, 2)


def test_allocation_failures_become_one_line(duck):
    def raises(exc):
        def objective(x):
            raise exc

        return objective

    x0 = torch.ones(2, 3, dtype=torch.float64)
    cpu = RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't allocate memory: you tried to allocate 123456789 bytes.\nmore")
    for exc, pattern in [
        (MemoryError(), r"^lbfgs: out of memory \(MemoryError\); use fewer seeds or a smaller history$"),
        (cpu, r"^lbfgs: out of memory \(an allocation of 117.7 MiB failed\)"),
        (torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB. GPU 0 has"), r"an allocation of 20.00 GiB failed"),
    ]:
        with pytest.raises(MemoryLimitError, match=pattern):
            fftorch.lbfgs(raises(exc), x0)
    with pytest.raises(MemoryLimitError, match=r"^torch-lbfgs: out of memory"):
        torch_lbfgs(raises(MemoryError()), x0, stacked=True)
    with pytest.raises(RuntimeError, match="^unrelated$"):  # other errors pass through
        fftorch.lbfgs(raises(RuntimeError("unrelated")), x0)


def test_solve_wraps_allocation_failures(duck, monkeypatch):
    def fail(*args, **kwargs):
        raise MemoryError

    monkeypatch.setitem(SOLVERS, "adam", dataclasses.replace(SOLVERS["adam"], fn=fail, native=fail))
    for backend in ("torch", "auto"):
        with pytest.raises(MemoryLimitError, match=r"^adam: out of memory \(MemoryError\)"):
            fftorch.solve(duck, "adam", seeds=range(2), backend=backend)


def test_cli_refuses_in_one_line(tmp_path, monkeypatch):
    _limit(monkeypatch, 2**20)
    out = tmp_path / "out.npz"
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        rc = main(["solve", "duck_coarse", "--batch", "1000000", "--out", str(out), "--quiet"])
    assert rc == 2
    lines = err.getvalue().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "needs about" in lines[0] and "1.0 MiB available" in lines[0], lines
    assert not out.exists()


def test_an_address_space_limit_counts_as_a_memory_limit():
    """``ulimit -v`` (RLIMIT_AS) caps what a process can allocate: the estimate sees it."""
    import resource
    import subprocess
    import sys

    code = (
        "from fftorch.solvers._common import available_memory\n"
        "room = available_memory('cpu')\n"
        "size = next(int(line.split()[1]) * 1024 for line in open('/proc/self/status') if line.startswith('VmSize:'))\n"
        "print(room, size)"
    )
    # The cap leaves 1 GiB above what the process maps once torch is imported (a fixed cap would
    # depend on the torch build: a CUDA build maps about 3 GiB at import).
    _, size = map(int, subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split())
    cap = size + 2**30

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, preexec_fn=limit, check=True)
    room, size = map(int, out.stdout.split())
    assert 0 < room <= cap - size + 2**20  # the limit minus what is mapped (no more than 1 MiB mapped between the reads)
    assert room >= min(cap - size - 2**26, 2**29)  # that room, not less (unless memory is that short)
