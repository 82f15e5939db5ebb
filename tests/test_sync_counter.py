"""The instrument of issue 13's GPU-readiness checks: OpCounter sees each kind of host sync on the
CPU, and nothing else."""

import torch

from fftorch.solvers._sync import OpCounter


def test_counts_each_kind_of_sync_and_only_those():
    x = torch.arange(6.0)
    mask = x > 2
    with OpCounter() as c:
        y = (x * 2 + 1).sum()  # no sync: three ops
    assert c.n_syncs == 0 and c.n_ops >= 3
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
