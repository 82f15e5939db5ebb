"""Runs of a sweep: ``METHOD[key=value,...]:INIT`` texts (:func:`parse_run`) and :class:`RunSpec`.

``dedicated``, ``lbfgs:random``, ``lbfgs[m=5]:front``, ``torch-lbfgs[stack=16]:random``... A run
whose result does not depend on the seed (``dedicated``, and any start but ``random``) is solved
once and gives one seedless row. ``torch-lbfgs`` stacks seeds in fixed groups of ``stack``
consecutive seeds: a property of the run, not of the batch, because stacking couples them.

The methods and their parameters are those of the solver registry
(:data:`fftorch.solvers.registry.SOLVERS`, read when a run is parsed): a new solver with its
registry line runs in a sweep with no change here. A method's parameters (:data:`METHOD_PARAMS`)
are

* the L-BFGS option keys it reads, ``m`` (history size) and ``max_iter`` (iteration limit), which
  go to :class:`~fftorch.solvers.base.LBFGSOptions` (:data:`OPTION_KEYS`; a solver's own parameter
  of the same name wins, as ``newton``'s ``max_iter``);
* then its solver's parameters (``SOLVERS[name].defaults`` but the run-time ones,
  :data:`~fftorch.solvers.registry.RUNTIME`), typed by their default: an ``int`` (``>= 1``), a
  ``float`` (positive, finite), a ``bool`` (``true``/``false``) or a ``str`` (one of the choices
  in :data:`_CHOICES` where it lists the parameter, else any word). A parameter whose default
  gives no type (``None``) is offered only where :data:`_KINDS` types it (``torch-lbfgs``'s
  ``stack``); the others are not sweep parameters.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, replace

from fftorch.experiments.errors import SweepError
from fftorch.experiments.run_text import split_run
from fftorch.solvers.base import LBFGSOptions

__all__ = ["METHOD_PARAMS", "OPTION_KEYS", "DEFAULT_STACK", "RunSpec", "parse_run"]


#: Run parameter -> the :class:`~fftorch.solvers.base.LBFGSOptions` field it sets.
_OPTION_FIELDS = {"m": "history_size", "max_iter": "max_iter"}
#: method -> the L-BFGS option keys its solver reads (its docstring says which ``options`` fields):
#: ``gd`` forces the history to 0, ``adam``, ``smooth`` and ``newton`` read neither (``newton``'s
#: ``max_iter`` is its own parameter). A method not listed takes none.
OPTION_KEYS = {
    "lbfgs": ("m", "max_iter"),
    "gd": ("max_iter",),
    "torch-lbfgs": ("m", "max_iter"),
    "torch-lbfgs-seedwise": ("m", "max_iter"),
    "scipy-lbfgsb": ("m", "max_iter"),
}
#: (method, parameter) -> type, for the parameters whose default gives none (``None``).
_KINDS = {("torch-lbfgs", "stack"): int}
#: (method, parameter) -> module and name of the tuple of words a ``str`` parameter accepts.
_CHOICES = {("smooth", "mode"): ("fftorch.solvers.smooth", "SMOOTH_MODES")}
#: Seeds per torch.optim.LBFGS stack when a ``torch-lbfgs`` run does not say.
DEFAULT_STACK = 16


def _solvers() -> dict:
    from fftorch.solvers.registry import SOLVERS

    return SOLVERS


def _kind(method: str, name: str, default):
    """The sweep type of a solver parameter: int, float, bool, str, a tuple of words, or None."""
    if (method, name) in _KINDS:
        return _KINDS[method, name]
    if (method, name) in _CHOICES:
        import importlib

        module, attr = _CHOICES[method, name]
        return tuple(getattr(importlib.import_module(module), attr))
    for kind in (bool, int, float, str):  # bool first: it is an int too
        if isinstance(default, kind):
            return kind
    return None


def _params_of(method: str) -> dict:
    """The run parameters of ``method`` (name -> type), option keys first; KeyError if unknown."""
    from fftorch.solvers.registry import RUNTIME

    solver = _solvers()[method]
    own = {}
    for name, default in solver.defaults.items():
        kind = None if name in RUNTIME else _kind(method, name, default)
        if kind is not None:
            own[name] = kind
    options = {k: int for k in OPTION_KEYS.get(method, ()) if k not in solver.defaults}
    return {**options, **own}


class _MethodParams(Mapping):
    """method -> {parameter: type}, derived from the solver registry each time it is read."""

    def __getitem__(self, method):
        if not isinstance(method, str) or method not in _solvers():
            raise KeyError(method)
        return _params_of(method)

    def __iter__(self):
        return iter(list(_solvers()))

    def __len__(self):
        return len(_solvers())

    def __repr__(self):
        return repr(dict(self))


#: method -> allowed run parameters (name -> ``int``, ``float``, ``bool``, ``str`` or a tuple of
#: allowed words), for every solver of :data:`fftorch.solvers.registry.SOLVERS` (read-only, always
#: current; see the module docstring).
METHOD_PARAMS: Mapping = _MethodParams()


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
        torch one, :data:`fftorch.solvers.registry.SOLVERS`): ``lbfgs``, ``gd``, ``adam``, ``smooth``, ``newton``."""
        solver = _solvers().get(self.method)
        return solver is not None and solver.native is not None

    def _option_keys(self) -> set:
        defaults = _solvers()[self.method].defaults
        return {k for k in OPTION_KEYS.get(self.method, ()) if k not in defaults}

    def options(self, base: LBFGSOptions) -> LBFGSOptions:
        """``base`` with this run's L-BFGS option keys (``m``, ``max_iter``) applied."""
        keys = self._option_keys()
        changes = {_OPTION_FIELDS[k]: v for k, v in self.params if k in keys}
        return replace(base, **changes) if changes else base

    def optimizer_params(self) -> dict:
        """The parameters passed to the method's solver (those that are not L-BFGS options)."""
        keys = self._option_keys()
        return {k: v for k, v in self.params if k not in keys}


INT32_MAX = 2**31 - 1


def _value(text: str, key: str, kind, value: str):
    """``value`` read as a parameter of type ``kind``; SweepError naming the run if it is not one."""
    if isinstance(kind, tuple):
        if value not in kind:
            raise SweepError(f'invalid run "{text}": {key} expects one of {", ".join(kind)}, got "{value}"')
        return value
    if kind is str:
        if not value:
            raise SweepError(f'invalid run "{text}": {key} expects a word')
        return value
    if kind is bool:
        if value.lower() not in ("true", "false"):
            raise SweepError(f'invalid run "{text}": {key} expects true or false, got "{value}"')
        return value.lower() == "true"
    try:
        number = kind(value)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise SweepError(f'invalid run "{text}": {key} expects {what}, got "{value}"') from None
    if kind is int and number < 1:
        raise SweepError(f'invalid run "{text}": {key} must be >= 1')
    if kind is int and number > INT32_MAX:  # the native backend and the option types take int32
        raise SweepError(f'invalid run "{text}": {key} must be <= {INT32_MAX} (2**31-1), got {number}')
    if kind is float and not 0 < number < float("inf"):
        raise SweepError(f'invalid run "{text}": {key} must be a positive number')
    return number


def parse_run(text: str) -> RunSpec:
    """Parse ``METHOD[key=value,...]:INIT`` (``dedicated``, which takes no start, has no init)."""
    from fftorch.init import INITS

    solvers = _solvers()
    unseeded = [name for name, solver in solvers.items() if not solver.seeded]
    m = split_run(text, list(solvers), unseeded, INITS, SweepError)
    method, init = m["method"], m["init"]
    allowed = _params_of(method)
    params = {}
    for item in filter(None, (p.strip() for p in (m["params"] or "").split(","))):
        key, eq, value = item.partition("=")
        key = key.strip()
        if key in params:
            raise SweepError(f'invalid run "{text}": parameter {key} given twice')
        if not eq or key not in allowed:
            names = ", ".join(allowed) or "none"
            raise SweepError(f'invalid run "{text}": unknown parameter "{item}" for {method} (parameters: {names})')
        params[key] = _value(text, key, allowed[key], value.strip())
    return RunSpec(method, init, tuple(sorted(params.items())))
