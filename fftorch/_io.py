"""Atomic file writes: the content goes to a temporary file beside the target (``.tmp-*``, which
sweeps clean up), is flushed to disk, then renamed over the target; a failure removes it."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path


def atomic_write(path, write, *, text: bool = False) -> None:
    """Call ``write(fileobj)`` on a temporary file beside ``path``, then rename it over ``path``.

    The file gets the usual permissions (umask applied); ``text`` opens it as ASCII-compatible
    UTF-8 text with ``\\n`` line ends instead of bytes.
    """
    path = Path(path)
    tmp = path.with_name(f".tmp-{os.getpid()}-{threading.get_ident()}-{path.name}")
    try:
        with open(tmp, "w", encoding="utf-8", newline="\n") if text else open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_text(path, text: str) -> None:
    atomic_write(path, lambda fh: fh.write(text), text=True)


def atomic_json(path, obj) -> None:
    """Strict JSON (no NaN or Infinity), indented, with a final newline."""
    atomic_text(path, json.dumps(obj, indent=2, allow_nan=False) + "\n")
