"""Plumbing shared by the optimisers of :mod:`fftorch.solvers`: parameter checks, input checks and
per-seed output buffers. Private: the contract the optimisers implement is in
:mod:`fftorch.solvers.registry`.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from fftorch.graph import Graph
from fftorch.solvers.base import RUNNING, LBFGSOptions, OptimizeResult

__all__ = ["check_params", "positive_int", "non_negative", "check_inputs", "Outputs", "evaluate"]


def check_params(name: str, defaults: dict, params: dict) -> dict:
    """``defaults`` updated with ``params``; a ValueError names the allowed parameters of ``name``."""
    unknown = sorted(set(params) - set(defaults))
    if unknown:
        allowed = ", ".join(defaults) if defaults else "none"
        raise ValueError(f"{name}: unknown parameter(s) {', '.join(map(repr, unknown))}; allowed: {allowed}")
    return {**defaults, **params}


def positive_int(name: str, key: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: {key} must be a positive int, got {value!r}")
    return int(value)


def non_negative(name: str, key: str, value, positive: bool = False) -> float:
    ok = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (positive and value == 0):
        raise ValueError(f"{name}: {key} must be a {'positive' if positive else 'non-negative'} finite number, got {value!r}")
    return float(value)


def check_inputs(graph: Graph, x0: torch.Tensor, options) -> LBFGSOptions:
    """Check the common arguments ``(graph, x0 [B, n_free], options)``; returns the options
    (the defaults when ``None``)."""
    if not isinstance(graph, Graph):
        raise TypeError(f"graph must be a fftorch.Graph, got {type(graph).__name__}")
    if not isinstance(x0, torch.Tensor) or x0.dim() != 2 or not x0.is_floating_point():
        raise ValueError(f"x0 must be a floating point tensor [B, n_free], got {getattr(x0, 'shape', type(x0))}")
    if x0.shape[0] == 0 or x0.shape[1] != graph.n_free:
        raise ValueError(f"x0 must be [B, n_free] with B >= 1 and n_free={graph.n_free}, got {list(x0.shape)}")
    if x0.device != graph.device:
        raise ValueError(f"x0 is on {x0.device} but the graph is on {graph.device}: use graph.to(x0.device)")
    if options is None:
        return LBFGSOptions()
    if not isinstance(options, LBFGSOptions):
        raise TypeError(f"options must be a fftorch.LBFGSOptions, got {type(options).__name__}")
    return options


class Outputs:
    """Per-seed outputs, written as seeds finish (rows of the working set map to seeds)."""

    def __init__(self, x0: torch.Tensor):
        b, dev = x0.shape[0], x0.device
        self.x = x0.detach().clone()
        self.fun = torch.zeros(b, dtype=torch.float64, device=dev)
        self.grad_norm = torch.zeros(b, dtype=torch.float64, device=dev)
        self.nit = torch.zeros(b, dtype=torch.int64, device=dev)
        self.nfev = torch.zeros(b, dtype=torch.int64, device=dev)
        self.status = torch.full((b,), RUNNING, dtype=torch.int64, device=dev)

    def write(self, seeds, x, fun, grad_norm, nit, nfev, status) -> None:
        self.x.index_copy_(0, seeds, x)
        for name, value in (("fun", fun), ("grad_norm", grad_norm), ("nit", nit), ("nfev", nfev), ("status", status)):
            getattr(self, name).index_copy_(0, seeds, value.to(getattr(self, name).dtype))

    def result(self) -> OptimizeResult:
        return OptimizeResult(x=self.x, fun=self.fun, grad_norm=self.grad_norm, nit=self.nit, nfev=self.nfev, status=self.status)


def evaluate(objective, x: torch.Tensor):
    """``objective(x)`` as (float64 ``fun``, ``grad`` in ``x``'s dtype), detached."""
    f, g = objective(x)
    return f.detach().double(), g.detach().to(x.dtype)
