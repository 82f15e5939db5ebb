"""The syntax of a run's text, ``METHOD[key=value,...]:INIT``, without importing torch.

:func:`split_run` checks the syntax, the method and the start against the names it is given and
returns the match; :func:`fftorch.experiments.runs.parse_run` goes on to the parameters, and the
command line calls it first to answer a mistyped run before torch loads.
"""

from __future__ import annotations

import re

__all__ = ["split_run"]

_RUN_RE = re.compile(r"^(?P<method>[a-z][a-z0-9-]*)(?:\[(?P<params>[^\]]*)\])?(?::(?P<init>[a-z][a-z0-9-]*))?$")


def split_run(text: str, methods, unseeded, inits, error=ValueError) -> re.Match:
    """The match of ``text`` (groups ``method``, ``params``, ``init``), or ``error(message)``.

    ``methods`` are the valid method names, ``unseeded`` those that take no start, ``inits`` the
    valid starts.
    """
    m = _RUN_RE.match(text.strip())
    if not m:
        raise error(f'invalid run "{text}": expected METHOD[:INIT], e.g. lbfgs:random or lbfgs[m=5]:front')
    method, init = m["method"], m["init"]
    if method not in methods:
        raise error(f'invalid run "{text}": unknown method "{method}", expected one of {", ".join(methods)}')
    if method in unseeded:
        if init is not None:
            raise error(f'invalid run "{text}": {method} takes no start')
    elif init is None:
        raise error(f'invalid run "{text}": {method} needs a start, e.g. {method}:random')
    elif init not in inits:
        raise error(f'invalid run "{text}": unknown start "{init}", expected one of {", ".join(inits)}')
    return m
