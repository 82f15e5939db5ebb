"""The instrument of issue 13's GPU-readiness checks: OpCounter sees each kind of host sync on the
CPU, and nothing else."""

import pytest
import torch

from fftorch.solvers._sync import OpCounter


def test_counts_each_kind_of_sync_and_only_those():
    x = torch.arange(6.0)
    mask = x > 2
    originals = {name: getattr(torch.Tensor, name) for name in OpCounter.HOST_METHODS}
    with OpCounter() as c:
        y = (x * 2 + 1).sum()  # no sync: three ops
    assert c.n_syncs == 0 and c.n_ops >= 3
    with OpCounter() as c:
        x + 1  # reads 6 floats, writes 6
        x[:3]  # a view: no bytes
    assert c.bytes == 2 * 6 * 4
    cases = [
        (lambda: y.item(), "aten._local_scalar_dense"),
        (lambda: bool(mask.any()), "aten._local_scalar_dense"),
        (lambda: torch.nonzero(mask), "aten.nonzero"),
        (lambda: x[mask], "aten.index"),
        (lambda: x.clone().__setitem__(mask, 0.0), "aten.index_put_"),
        (lambda: torch.masked_select(x, mask), "aten.masked_select"),
        (lambda: x.tolist(), "Tensor.tolist"),
        (lambda: x.cpu(), "Tensor.cpu"),
        (lambda: x.numpy(), "Tensor.numpy"),
    ]
    for call, name in cases:
        with OpCounter() as c:
            call()
        assert c.syncs[name] >= 1, (name, c.syncs)
    with OpCounter() as c:  # integer indexing and masked arithmetic do not sync
        x.index_select(0, torch.tensor([1, 3]))
        torch.where(mask, x, -x)
        x[torch.tensor([0, 2])]
    assert c.n_syncs == 0, c.syncs
    assert torch.Tensor.tolist is not None and x.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]  # methods restored
    assert all(getattr(torch.Tensor, name) is method for name, method in originals.items())


def _marginal(name, b, lo, hi, **params):
    """Syncs and ATen ops per iteration between runs of ``lo`` and ``hi`` iterations (the set-up
    cancels), for ``b`` seeds of the duck's dual graph, on the torch path (``auto`` would run the
    native backend on the CPU, which makes no ATen op at all)."""
    import fftorch

    g = fftorch.build_graph(fftorch.load_mesh("duck_coarse"), "dual")
    counts = []
    for iters in (lo, hi):
        with OpCounter() as c:
            fftorch.solve(g, name, "random", seeds=range(b), iters=iters, backend="torch", **params)
        counts.append((c.n_syncs, c.n_ops))
    (s0, o0), (s1, o1) = counts
    return (s1 - s0) / (hi - lo), (o1 - o0) / (hi - lo)


def test_adam_and_smooth_are_gpu_ready():
    """At most one host sync per iteration (Adam: one per CHECK_EVERY), and ATen ops per iteration
    that do not grow with the batch (issue 13; lbfgs, gd and newton do not meet it yet:
    ``python scripts/sync_counts.py``)."""
    from fftorch.solvers.adam import CHECK_EVERY

    syncs, ops = {}, {}
    for b in (2, 12):
        syncs["adam", b], ops["adam", b] = _marginal("adam", b, 64, 128)
        syncs["smooth", b], ops["smooth", b] = _marginal("smooth", b, 40, 80, tol=0.0)  # tol 0: no seed stops early
    for name in ("adam", "smooth"):
        assert ops[name, 2] == ops[name, 12] > 0, (name, ops)  # > 0: the torch path ran
    assert max(syncs["adam", 2], syncs["adam", 12]) <= 1 / CHECK_EVERY
    assert max(syncs["smooth", 2], syncs["smooth", 12]) <= 1


@pytest.mark.parametrize("name", ["lbfgs", "gd"])
def test_lbfgs_and_gd_are_gpu_ready_on_the_masked_schedule(name, monkeypatch):
    """The schedule a GPU runs (``schedule="masked"``): no host sync inside a step, the same ATen
    ops in every step whatever the batch, and one read per ``CHECK_EVERY`` steps, so at most one
    sync per iteration counting the checks, admissions and write-outs (``lbfgs`` and ``gd`` on the
    CPU's compacted schedule sync about 5 times per iteration: ``python scripts/sync_counts.py``)."""
    import fftorch
    from fftorch.solvers import lbfgs as lbfgs_module

    g = fftorch.build_graph(fftorch.load_mesh("duck_coarse"), "dual")
    options = fftorch.LBFGSOptions(max_iter=60)
    per_step = {}
    original = lbfgs_module._MaskedRun._step

    def counted(run):
        with OpCounter() as c:
            original(run)
        per_step[key].append((c.n_ops, c.n_syncs))

    monkeypatch.setattr(lbfgs_module._MaskedRun, "_step", counted)
    for b in (2, 12):
        key = b
        per_step[key] = []
        fftorch.solve(g, name, "random", seeds=range(b), options=options, backend="torch", schedule="masked")
    monkeypatch.setattr(lbfgs_module._MaskedRun, "_step", original)
    short, long = per_step[2], per_step[12]
    assert len(short) >= 60 and all(syncs == 0 for _, syncs in short + long)
    assert [ops for ops, _ in short] == [ops for ops, _ in long[: len(short)]]  # ops per step do not grow with B
    for b in (2, 12):
        with OpCounter() as c:
            res = fftorch.solve(g, name, "random", seeds=range(b), options=options, backend="torch", schedule="masked")
        assert c.n_syncs <= int(res.iterations.sum()) / b, (b, c.syncs)  # per iteration of a seed: at most one
        assert c.n_syncs <= 2 * len(long) / lbfgs_module.CHECK_EVERY + 20, (b, c.syncs)


def test_newton_is_gpu_ready_on_the_masked_schedule(monkeypatch):
    """Newton's masked schedule: each step (one CG step or line-search trial per row) ends with one
    energy evaluation; between two evaluations no host sync but at the checks, and the same ATen
    ops at B = 2 and 12 (views left out: a dropped row leaves some tensors needing a free view);
    at most one sync per Newton iteration over the whole solve."""
    import fftorch
    from fftorch.solvers import newton as newton_module
    from fftorch.solvers._sync import VIEW_OPS

    g = fftorch.build_graph(fftorch.load_mesh("duck_coarse"), "dual")
    original = newton_module.evaluate
    marks = {}

    for b in (2, 12):
        with OpCounter() as c:
            def marked(objective, x, _c=c, _b=b):  # a step boundary: the ops and syncs so far
                marks[_b].append((_c.n_ops - sum(_c.ops[v] for v in VIEW_OPS), _c.n_syncs))
                return original(objective, x)

            marks[b] = []
            monkeypatch.setattr(newton_module, "evaluate", marked)
            res = fftorch.solve(g, "newton", "random", seeds=range(b), max_iter=40, backend="torch", schedule="masked")
        monkeypatch.setattr(newton_module, "evaluate", original)
        assert c.n_syncs <= int(res.iterations.max()), (b, c.syncs)  # at most one per iteration
        steps = [(o1 - o0, s1 - s0) for (o0, s0), (o1, s1) in zip(marks[b][1:], marks[b][2:])]
        marks[b] = steps
        check = newton_module.CHECK_EVERY
        quiet = [d for n, d in enumerate(steps) if (n + 1) % check]  # spans with no check in them
        assert all(syncs == 0 for _, syncs in quiet), b
    short, long = marks[2], marks[12]
    quiet_ops = lambda steps: [ops for n, (ops, _) in enumerate(steps) if (n + 1) % newton_module.CHECK_EVERY]  # noqa: E731
    assert len(quiet_ops(short)) > 20
    assert quiet_ops(short) == quiet_ops(long)[: len(quiet_ops(short))]  # ops per step do not grow with B


def test_gpu_benchmark_is_ready_to_run(tmp_path):
    """scripts/bench_gpu.py, which a session lent a GPU runs as is, runs end to end here in its
    --quick form on the CPU and prints one table row per configuration; asking for CUDA where
    there is none is one error line."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "bench_gpu.py"
    p = subprocess.run([sys.executable, str(script), "--device", "cpu", "--quick"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    rows = [line for line in p.stdout.splitlines() if line.startswith("| primal") or line.startswith("| dual")]
    assert len(rows) == 2 * 2 * 2  # graphs x dtypes x batches
    if not torch.cuda.is_available():
        p = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True)
        assert p.returncode == 1 and p.stderr.strip().startswith("error: --device cuda") and p.stderr.count("\n") == 1
