"""Runs of a sweep: ``METHOD[key=value,...]:INIT`` texts (:func:`parse_run`) and :class:`RunSpec`.

``dedicated``, ``lbfgs:random``, ``lbfgs[m=5]:front``, ``torch-lbfgs[stack=16]:random``... A run
whose result does not depend on the seed (``dedicated``, and any start but ``random``) is solved
once and gives one seedless row. ``torch-lbfgs`` stacks seeds in fixed groups of ``stack``
consecutive seeds: a property of the run, not of the batch, because stacking couples them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace

from fftorch.experiments.errors import SweepError
from fftorch.solvers.base import LBFGSOptions

__all__ = ["METHOD_PARAMS", "DEFAULT_STACK", "RunSpec", "parse_run"]

_RUN_RE = re.compile(r"^(?P<method>[a-z][a-z0-9-]*)(?:\[(?P<params>[^\]]*)\])?(?::(?P<init>[a-z]+))?$")

#: method -> allowed parameters (name -> int, float or a tuple of allowed words). ``m``: history
#: size and ``max_iter``: iteration limit (both go to :class:`~fftorch.solvers.base.LBFGSOptions`,
#: except ``newton``'s own ``max_iter``); ``stack``: seeds per torch.optim.LBFGS stack; the others
#: are the parameters of the solvers (:mod:`fftorch.solvers`, their defaults are documented there).
METHOD_PARAMS = {
    "dedicated": {},
    "lbfgs": {"m": int, "max_iter": int},
    "torch-lbfgs": {"m": int, "max_iter": int, "stack": int},
    "gd": {"max_iter": int},
    "adam": {"lr": float, "iters": int},
    "smooth": {"mode": ("gauss-seidel", "jacobi"), "iters": int, "tol": float},
    "newton": {"max_iter": int, "cg_iter": int},
    "scipy-lbfgsb": {"m": int, "max_iter": int, "ftol": float, "gtol": float, "maxls": int},
}
_OPTION_KEYS = {"m": "history_size", "max_iter": "max_iter"}
#: Seeds per torch.optim.LBFGS stack when a ``torch-lbfgs`` run does not say.
DEFAULT_STACK = 16


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: a method, its parameters and a start.

    Attributes:
        method: a key of :data:`METHOD_PARAMS` (``dedicated``, ``lbfgs``, ``torch-lbfgs``, ...).
        init: the start (:data:`fftorch.init.INITS`); ``None`` for ``dedicated``.
        params: sorted ``(name, value)`` pairs given in brackets.
    """

    method: str
    init: str | None = None
    params: tuple = ()

    @property
    def label(self) -> str:
        """The method column: ``lbfgs`` or ``lbfgs[m=5]``."""
        if not self.params:
            return self.method
        return f"{self.method}[{','.join(f'{k}={v}' for k, v in self.params)}]"

    @property
    def text(self) -> str:
        """Canonical run text (what :func:`parse_run` reads back)."""
        return self.label + (f":{self.init}" if self.init else "")

    @property
    def slug(self) -> str:
        """File-name-safe form of :attr:`text`."""
        return re.sub(r"[^A-Za-z0-9]+", "-", self.text).strip("-")

    @property
    def seeded(self) -> bool:
        """Whether the result depends on the seed (only random starts do)."""
        return self.init == "random"

    def param(self, name: str, default=None):
        return dict(self.params).get(name, default)

    @property
    def stack(self) -> int:
        """Seeds per coupled torch.optim.LBFGS stack (1 for the other methods)."""
        return self.param("stack", DEFAULT_STACK) if self.method == "torch-lbfgs" else 1

    @property
    def has_backend(self) -> bool:
        """Whether the run's method has a backend choice (a native C implementation beside the
        torch one, :data:`fftorch.solvers.registry.SOLVERS`): ``lbfgs``."""
        from fftorch.solvers.registry import SOLVERS

        solver = SOLVERS.get(self.method)
        return solver is not None and solver.native is not None

    def options(self, base: LBFGSOptions) -> LBFGSOptions:
        """``base`` with this run's ``m`` and ``max_iter`` applied (``newton``'s ``max_iter`` is
        its own parameter)."""
        changes = {_OPTION_KEYS[k]: v for k, v in self.params if k in _OPTION_KEYS and not (self.method == "newton" and k == "max_iter")}
        return replace(base, **changes) if changes else base

    def optimizer_params(self) -> dict:
        """The parameters passed to the method's solver (those that are not L-BFGS options)."""
        return {k: v for k, v in self.params if k not in _OPTION_KEYS or (self.method == "newton" and k == "max_iter")}


def parse_run(text: str) -> RunSpec:
    """Parse ``METHOD[key=value,...]:INIT`` (``dedicated`` takes no init)."""
    from fftorch.init import INITS

    m = _RUN_RE.match(text.strip())
    if not m:
        raise SweepError(f'invalid run "{text}": expected METHOD[:INIT], e.g. lbfgs:random or lbfgs[m=5]:front')
    method, init = m["method"], m["init"]
    if method not in METHOD_PARAMS:
        raise SweepError(f'invalid run "{text}": unknown method "{method}", expected one of {", ".join(METHOD_PARAMS)}')
    if method == "dedicated":
        if init is not None:
            raise SweepError(f'invalid run "{text}": dedicated takes no start')
    elif init is None:
        raise SweepError(f'invalid run "{text}": {method} needs a start, e.g. {method}:random')
    elif init not in INITS:
        raise SweepError(f'invalid run "{text}": unknown start "{init}", expected one of {", ".join(INITS)}')
    allowed = METHOD_PARAMS[method]
    params = {}
    for item in filter(None, (p.strip() for p in (m["params"] or "").split(","))):
        key, eq, value = item.partition("=")
        key = key.strip()
        if key in params:
            raise SweepError(f'invalid run "{text}": parameter {key} given twice')
        if not eq or key not in allowed:
            names = ", ".join(allowed) or "none"
            raise SweepError(f'invalid run "{text}": unknown parameter "{item}" for {method} (parameters: {names})')
        kind, value = allowed[key], value.strip()
        if isinstance(kind, tuple):
            if value not in kind:
                raise SweepError(f'invalid run "{text}": {key} expects one of {", ".join(kind)}, got "{value}"')
            params[key] = value
            continue
        try:
            params[key] = kind(value)
        except ValueError:
            what = "an integer" if kind is int else "a number"
            raise SweepError(f'invalid run "{text}": {key} expects {what}, got "{value}"') from None
        if kind is int and params[key] < 1:
            raise SweepError(f'invalid run "{text}": {key} must be >= 1')
        if kind is float and not 0 < params[key] < float("inf"):
            raise SweepError(f'invalid run "{text}": {key} must be a positive number')
    return RunSpec(method, init, tuple(sorted(params.items())))
