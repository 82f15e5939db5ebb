"""Row reductions whose result for a row never depends on the other rows, and column gathers.

``x.sum(-1)`` on CPU splits a single long row across threads (one output, many elements) but
reduces whole rows per thread when there are several rows, so a seed run alone and the same seed
inside a batch would differ in the last bits. Long rows are therefore reduced in fixed-size chunks
first: every chunk (shorter than ATen's parallel grain) is one output whatever the batch size, and
the per-row sums of chunk totals and of the remainder are short too. The chunked view needs no copy.
"""

from __future__ import annotations

import torch

CHUNK = 16384  # below ATen's parallel grain (32768), so one chunk is never split across threads


def rowsum(x: torch.Tensor) -> torch.Tensor:
    """Sum over the last dimension, ``[..., n] -> [...]``, bitwise independent of the other rows."""
    n = x.shape[-1]
    if n <= CHUNK:
        return x.sum(-1)
    k = n // CHUNK
    main = x[..., : k * CHUNK].reshape(*x.shape[:-1], k, CHUNK).sum(-1).sum(-1)
    return main + x[..., k * CHUNK :].sum(-1) if n % CHUNK else main


def rowdot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise dot product ``[B, n], [B, n] -> [B]`` (see :func:`rowsum`)."""
    return rowsum(a * b)


def rowamax(x: torch.Tensor) -> torch.Tensor:
    """``max |x|`` per row, ``[B, n] -> [B]`` in float64 (0 for empty rows; a max is exact, so it
    never depends on the other rows)."""
    if x.shape[1] == 0:
        return torch.zeros(x.shape[0], dtype=torch.float64, device=x.device)
    return x.abs().amax(dim=1).double()


def take_columns(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[:, index]`` for ``x [B, N]`` and an int64 ``index [M]``: ``[B, M]``, the same values.

    On the CPU by ``torch.gather``: advanced indexing along the second dimension runs a general
    strided kernel there, and gathering 1.9k columns of a ``[32, 1.6k]`` float64 tensor took 195 us
    with ``x[:, index]`` or ``index_select`` against 33 us with ``gather`` (torch 2.13, this 2-core
    machine; ``python scripts/bench_optimizers.py --section columns``). Its backward adds into the
    columns in ``index``'s order, as advanced indexing's does. Elsewhere by advanced indexing, whose
    backward on CUDA is deterministic (sorted), where ``gather``'s would add atomically. Every hot
    column gather of the package goes through here.
    """
    if x.device.type == "cpu":
        return torch.gather(x, 1, index.expand(x.shape[0], -1))
    return x[:, index]


def put_columns(x: torch.Tensor, index: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``x[:, index] = values`` in place (``index [M]`` distinct, ``values [B, M]``), by
    ``scatter_``: the same result, 3 times faster than an indexed assignment on the CPU (21 against
    61 us for 642 columns of ``[32, 1.6k]``), and deterministic on every device (each entry is
    written once). Returns ``x``."""
    return x.scatter_(1, index.expand(x.shape[0], -1), values)
