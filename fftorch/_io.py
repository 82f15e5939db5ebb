"""Atomic file writes: the content goes to a temporary file beside the target (``.tmp-*``, which
sweeps clean up), is flushed to disk, then renamed over the target; a failure removes it. And
:func:`read_npz`, which reads an ``.npz`` file whole or says in one line why it cannot."""

from __future__ import annotations

import json
import os
import threading
import zipfile
import zlib
from pathlib import Path

#: What reading a damaged or foreign ``.npz`` raises (truncated: BadZipFile or EOFError; a flipped
#: byte: zlib.error or BadZipFile on the CRC; not an archive: ValueError from the pickle refusal).
NPZ_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error)


class NpzError(ValueError):
    """An ``.npz`` file that does not read: ``"PATH: unreadable .npz file (REASON)"``."""

    def __init__(self, path, reason: str):
        super().__init__(f"{path}: unreadable .npz file ({reason})")
        self.path, self.reason = path, reason


def read_npz(path, keys=None) -> dict:
    """Every array of the ``.npz`` file ``path`` (or only ``keys``, which must all be there), read
    in full, so that a damaged member fails here and not later.

    Raises :class:`NpzError` (a :class:`ValueError`) for a missing, truncated, corrupted or
    foreign file.
    """
    import numpy as np

    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError("a single array, not an .npz archive")
        with z:
            missing = [k for k in keys or () if k not in z.files]
            if missing:
                raise ValueError(f"no array {', '.join(missing)}")
            return {k: z[k] for k in (keys or z.files)}
    except NPZ_ERRORS as exc:
        raise NpzError(path, str(exc) or type(exc).__name__) from None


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
