"""Row reductions whose result for a row never depends on the other rows.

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
