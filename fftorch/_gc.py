"""Pausing Python's cyclic garbage collector around allocation bursts.

Once torch is imported the collector tracks about a million objects, and a burst of new
containers (the import itself, parsing a mesh file line by line) triggers full collections that
walk all of them, tens of milliseconds each. ``paused()`` defers collection over such a burst and
restores the collector's previous state; nothing is lost, garbage is collected afterwards.
"""

from __future__ import annotations

import contextlib
import gc


@contextlib.contextmanager
def paused():
    """Disable the cyclic garbage collector inside the block (re-enabled after, if it was on)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()
