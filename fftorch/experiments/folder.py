"""A sweep folder: its lock, its ``config.json``, the mesh copies, what is done, and the final merge.

* ``.lock``: one sweep at a time. :func:`open_folder` takes an exclusive, non-blocking OS lock
  (``fcntl.flock``) on it before anything else and the sweep holds it until :func:`finalize` is
  done, so the lock goes with the process (a ``kill -9`` releases it). The file holds the holder's
  pid and command line while held (emptied on release). A second sweep of the folder, with any
  settings, from another process or another thread of this one, fails at once with
  :class:`~fftorch.experiments.errors.FolderInUseError` ``"D: in use by another sweep (pid N:
  command)"`` and writes nothing. A distributed sweep's rank 0 holds it for every rank.
* ``config.json``: the configuration's identity (:meth:`~fftorch.experiments.config.SweepConfig.identity`;
  a folder holding another one is refused), the mesh paths, and one record per invocation
  (command, time, batch, requested L-BFGS backend, device, threads, versions). One that is JSON
  of another shape is refused (``"config.json: not a configuration written by this package
  (...)"``) and left as it is: everything is checked before the file is written;
* ``meshes/NAME.npz``: a copy of each mesh's arrays and its file's SHA-256, so figures need no
  original file; a copy that does not read or disagrees with the mesh file is written again (with
  a :class:`~fftorch.experiments.errors.SweepWarning`);
* rows (:mod:`fftorch.experiments.rows`) and fields (:mod:`fftorch.experiments.fields`): a row
  counts as done when it is in a rows file and its fields are on disk (:func:`complete_keys`); a
  fields file that does not read is removed with a warning and its rows solved again;
  :func:`finalize` rewrites ``runs.csv`` in plan order and merges the fields once every row is in.

Duplicate rows of one key (:func:`merged_rows`): copies with the same cells are one row (a crash
inside :func:`finalize` leaves such copies). Rows of one key whose cells differ never come from
a sweep (it appends only the rows it has not got), so neither position in a file nor file order
decides: the one row whose energy and singularity count agree with the key's fields file wins;
if none or several do, :func:`finalize` refuses with the file and line of both. A row prepended
or appended by hand therefore cannot replace the row that was solved. A single row is not checked
against its fields: after fields lost and solved again with the other backend, they may differ
from the row in the last bits.

Folders written by older versions are read and resumed: the ``lbfgs_backend`` their identity
holds is not part of the identity any more, and their rows files are converted to the current
encoding when the folder is set up again (:func:`prepare_folder`).
"""

from __future__ import annotations

import json
import math
import os
import shlex
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np

from fftorch._io import NpzError, atomic_text, read_npz
from fftorch.experiments.config import LEGACY_IDENTITY_KEYS, SweepConfig, file_digest
from fftorch.experiments.errors import FolderInUseError, SweepError, SweepWarning
from fftorch.experiments.fields import field_keys, field_values, merge_fields, repair_fields, save_npz
from fftorch.experiments.plan import plan
from fftorch.experiments.rows import COLUMNS, PART_GLOB, done_keys, format_row, key_of, numbered_rows, read_rows, row_files, upgrade_rows_file, write_rows
from fftorch.solvers.base import LBFGSOptions

try:
    import fcntl
except ImportError:  # not POSIX: only this process's own sweeps are kept apart
    fcntl = None

__all__ = [
    "LOCK_NAME",
    "FolderLock",
    "complete_keys",
    "config_from_folder",
    "finalize",
    "load_config",
    "load_mesh_copy",
    "merged_rows",
    "open_folder",
    "prepare_folder",
]

#: The lock file of a sweep folder.
LOCK_NAME = ".lock"
_HELD: set = set()  # folders (real paths) whose lock this process holds
_HELD_GUARD = threading.Lock()


def _program() -> str:
    """The command's name for a message: ``fftorch`` for ``python -m fftorch`` too."""
    name = os.path.basename(sys.argv[0] or "python")
    return "fftorch" if name == "__main__.py" else name


class FolderLock:
    """The exclusive lock of a sweep folder (see the module docstring): :meth:`acquire` creates
    the folder if needed and takes the lock or raises
    :class:`~fftorch.experiments.errors.FolderInUseError`; :meth:`release` gives it back. Also a
    context manager. Where ``fcntl`` is missing (not POSIX) it keeps apart only the sweeps of
    this process."""

    def __init__(self, out):
        self.out = Path(out)
        self.path = self.out / LOCK_NAME
        self._fd = None
        self._key = None

    def acquire(self) -> "FolderLock":
        self.out.mkdir(parents=True, exist_ok=True)
        key = os.path.realpath(self.out)
        with _HELD_GUARD:
            if key in _HELD:
                raise FolderInUseError(f"{self.out}: in use by another sweep ({self.holder()})")
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                if fcntl is not None:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                command = shlex.join([_program()] + sys.argv[1:])
                os.ftruncate(fd, 0)
                os.pwrite(fd, (json.dumps({"pid": os.getpid(), "command": command}) + "\n").encode(), 0)
            except BlockingIOError:
                os.close(fd)
                raise FolderInUseError(f"{self.out}: in use by another sweep ({self.holder()})") from None
            except BaseException:
                os.close(fd)  # releases the flock if it was taken
                raise
            self._fd, self._key = fd, key
            _HELD.add(key)
        return self

    def holder(self) -> str:
        """``"pid N: command"`` of the lock file (``"pid unknown"`` when it says nothing readable)."""
        try:
            rec = json.loads(self.path.read_text(encoding="utf-8"))
            return f"pid {int(rec['pid'])}: {rec['command']}"
        except (OSError, ValueError, KeyError, TypeError):
            return "pid unknown"

    def release(self) -> None:
        if self._fd is None:
            return
        with _HELD_GUARD:
            try:
                os.ftruncate(self._fd, 0)  # no holder any more
            finally:
                os.close(self._fd)  # releases the flock
                _HELD.discard(self._key)
                self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


#: The identity's keys and the JSON types of their values.
_IDENTITY_TYPES = {
    "meshes": list,
    "graphs": list,
    "runs": list,
    "seeds": int,
    "seed_offset": int,
    "dtype": str,
    "device_type": str,
    "options": dict,
}


def _record_problem(rec) -> str | None:
    """What makes ``rec`` (a parsed ``config.json``) not a record this package writes, or None."""
    if not isinstance(rec, dict):
        return f"a JSON {type(rec).__name__}, not an object"
    ident = rec.get("identity")
    if not isinstance(ident, dict):
        return "no identity object"
    for key, kind in _IDENTITY_TYPES.items():
        value = ident.get(key)
        if not isinstance(value, kind) or isinstance(value, bool):
            return f"identity.{key} is {'missing' if key not in ident else 'not a JSON ' + {list: 'list', int: 'integer', str: 'string', dict: 'object'}[kind]}"
    if not all(isinstance(m, dict) and isinstance(m.get("name"), str) and isinstance(m.get("sha256"), str) for m in ident["meshes"]):
        return "identity.meshes is not a list of {name, sha256}"
    for key in ("graphs", "runs"):
        if not all(isinstance(v, str) for v in ident[key]):
            return f"identity.{key} is not a list of strings"
    inv = rec.get("invocations")
    if not isinstance(inv, list) or not all(isinstance(i, dict) for i in inv):
        return "invocations is not a list of objects"
    if any(not isinstance(i.get("versions", {}), dict) for i in inv):
        return "an invocation's versions is not an object"
    paths = rec.get("mesh_paths")
    if not isinstance(paths, list) or not all(isinstance(p, str) for p in paths) or len(paths) != len(ident["meshes"]):
        return "mesh_paths is not one path per mesh"
    return None


def load_config(out) -> dict:
    """The ``config.json`` of a sweep folder, checked to have the shape this package writes
    (:class:`SweepError` naming the file and what is wrong otherwise)."""
    path = Path(out) / "config.json"
    if not path.is_file():
        raise SweepError(f"{out}: not a sweep folder (no config.json)")
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise SweepError(f"{path}: not valid JSON ({exc})") from None
    problem = _record_problem(rec)
    if problem:
        raise SweepError(f"{path}: not a configuration written by this package ({problem})")
    return rec


def config_from_folder(out) -> SweepConfig:
    """The :class:`~fftorch.experiments.config.SweepConfig` recorded in a sweep folder (mesh paths
    as recorded)."""
    rec = load_config(out)
    path = Path(out) / "config.json"
    try:
        ident = rec["identity"]
        return SweepConfig(
            meshes=tuple(rec["mesh_paths"]),
            graphs=tuple(ident["graphs"]),
            runs=tuple(ident["runs"]),
            seeds=ident["seeds"],
            seed_offset=ident["seed_offset"],
            dtype=ident["dtype"],
            device_type=ident["device_type"],
            options=LBFGSOptions(**ident["options"]),
        )
    except (KeyError, TypeError) as exc:
        raise SweepError(f"{path}: not a configuration written by this package (missing or bad {exc})") from None


def _check_folder(out: Path, identity: dict) -> dict | None:
    """Read-only: refuse a folder of another configuration or with a ``config.json`` of another
    shape; returns its record (None for a new folder)."""
    path = out / "config.json"
    if not path.exists():
        if (out / "runs.csv").exists():
            raise SweepError(f"{out}: has runs.csv but no config.json; not a sweep folder of this package")
        return None
    rec = load_config(out)
    old = {k: v for k, v in rec["identity"].items() if k not in LEGACY_IDENTITY_KEYS}
    if old != identity:
        diff = [k for k in identity if old.get(k) != identity[k]]
        raise SweepError(
            f"{out}: holds a sweep with a different configuration ({', '.join(diff)} differ); use another --out folder"
        )
    return rec


def _write_config(out: Path, config: SweepConfig, record: dict | None, identity: dict, device, batch: int, backend: str | None, extra: dict | None = None) -> None:
    import scipy
    import torch
    import trimesh

    from fftorch import __version__

    path = out / "config.json"
    record = {"identity": identity, "invocations": []} if record is None else json.loads(json.dumps(record))
    record["invocations"].append(
        {
            "command": [os.path.basename(sys.argv[0])] + sys.argv[1:],
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "batch": batch,
            **({} if backend is None else {"lbfgs_backend": backend}),
            "device": str(device),
            "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "threads": torch.get_num_threads(),
            "versions": {
                "fftorch": __version__,
                "python": sys.version.split()[0],
                "torch": torch.__version__,
                "numpy": np.__version__,
                "scipy": scipy.__version__,
                "trimesh": trimesh.__version__,
            },
            **(extra or {}),
        }
    )
    record["mesh_paths"] = [os.path.abspath(p) for p in config.meshes]
    atomic_text(path, json.dumps(record, indent=2) + "\n")


_MESH_ARRAYS = ("vertices", "faces", "sha256")


def _save_meshes(out: Path, config: SweepConfig, loaded: dict) -> None:
    """Copy each mesh's arrays into ``out/meshes/NAME.npz`` (figures need no original file); a
    copy there that does not read, or whose SHA-256 or arrays differ from the mesh file's, is
    written again with a :class:`SweepWarning`."""
    from fftorch.mesh import load_mesh

    folder = out / "meshes"
    folder.mkdir(exist_ok=True)
    for name, path in zip(config.mesh_names, config.meshes):
        target = folder / f"{name}.npz"
        digest = file_digest(path)
        m = None
        if target.exists():
            try:
                z = read_npz(target, _MESH_ARRAYS)
                m = loaded.get(name) or load_mesh(path)
                problem = (
                    "another SHA-256 than the mesh file" if str(z["sha256"]) != digest
                    else "other arrays than the mesh file" if not (np.array_equal(z["vertices"], m.vertices) and np.array_equal(z["faces"], m.faces))
                    else None
                )
            except NpzError as exc:
                problem = exc.reason
            if problem is None:
                continue
            warnings.warn(f"{target}: damaged mesh copy ({problem}); written again from {path}", SweepWarning, stacklevel=3)
        m = m or loaded.get(name) or load_mesh(path)
        save_npz(target, vertices=m.vertices, faces=m.faces, sha256=np.array(digest))


def load_mesh_copy(out, name: str):
    """The mesh ``name`` of a sweep folder, from the copy the sweep made (:class:`SweepError`
    naming the file when it is missing or does not read)."""
    from fftorch.mesh import mesh_from_arrays

    path = Path(out) / "meshes" / f"{name}.npz"
    if not path.is_file():
        raise SweepError(f"{path}: no copy of mesh {name} in this sweep folder")
    try:
        z = read_npz(path, _MESH_ARRAYS)
    except NpzError as exc:
        raise SweepError(f"{path}: damaged mesh copy ({exc.reason}); run the sweep again to write it again") from None
    return mesh_from_arrays(z["vertices"], z["faces"], source=f"{path} (copy of mesh {name})")


def prepare_folder(
    config: SweepConfig,
    out,
    *,
    device="cpu",
    batch: int = 0,
    backend: str | None = None,
    extra: dict | None = None,
    meshes: dict | None = None,
) -> None:
    """Create ``out`` if needed, refuse it if it holds another configuration, a ``config.json`` of
    another shape or a rows file that does not read (:class:`SweepError`, before anything is
    written), record this invocation in ``config.json``, convert rows files of an older version,
    remove damaged fields files and write missing or damaged mesh copies (each with a
    :class:`SweepWarning`).

    Call it holding the folder's lock (:func:`open_folder` does both): it removes the temporary
    files of atomic writes, which would break another sweep's writes in flight.

    ``backend``: the L-BFGS backend asked for (recorded; rows record the one each used).
    ``meshes``: already loaded meshes by name (the others are read from their files for the
    folder's copies).
    """
    import torch

    out = Path(out)
    identity = config.identity()
    out.mkdir(parents=True, exist_ok=True)
    record = _check_folder(out, identity)
    for path in row_files(out):
        read_rows(path)  # every rows file reads (a malformed one is refused before anything is recorded)
    previous = record["invocations"] if record else []
    _write_config(out, config, record, identity, torch.device(device), batch, backend, extra)
    for folder in (out, out / "fields", out / "fields" / "parts", out / "meshes"):
        for tmp in folder.glob(".tmp-*") if folder.is_dir() else ():
            tmp.unlink()  # left by a kill during an atomic write (the lock: no one is writing)
    for path in row_files(out):
        upgrade_rows_file(path)  # rows of an older version (its lbfgs_backend stays in the identity)
    repair_fields(out, config)
    _save_meshes(out, config, meshes or {})
    if previous:
        now = load_config(out)["invocations"][-1]
        first = previous[0]
        was = dict(first.get("versions", {}), device=first.get("device_name"))
        is_ = dict(now["versions"], device=now.get("device_name"))
        changed = [k for k in ("fftorch", "torch", "device") if was.get(k) != is_.get(k)]
        if changed:
            detail = ", ".join(f"{k} {was.get(k)} -> {is_.get(k)}" for k in changed)
            warnings.warn(
                f"{out}: {', '.join(changed)} changed since the sweep started ({detail}); new rows may differ from old ones in the last bits",
                SweepWarning,
                stacklevel=2,
            )


def open_folder(config: SweepConfig, out, **kwargs) -> FolderLock:
    """Take the lock of ``out`` (:class:`FolderLock`; :class:`~fftorch.experiments.errors.FolderInUseError`
    when another sweep holds it, whatever its settings) and :func:`prepare_folder` it (``kwargs``).
    Returns the held lock, which the caller releases once it has finalized; on an error the lock
    is released. A folder without a lock file is checked first, so that a folder of another
    configuration, or whose ``config.json`` has another shape, is refused without a lock file
    made in it."""
    out = Path(out)
    lock = FolderLock(out)
    if not lock.path.exists():
        if out.is_dir():
            _check_folder(out, config.identity())
        lock.acquire()
    else:
        lock.acquire()  # the in-use refusal comes before any other
    try:
        prepare_folder(config, out, **kwargs)
    except BaseException:
        lock.release()
        raise
    return lock


def complete_keys(out, config: SweepConfig) -> set:
    """Row keys that count as done in ``out``: a row in a rows file and its fields on disk."""
    return done_keys(out) & field_keys(Path(out), config)


def _cells(row: dict) -> tuple:
    cells = format_row(row)
    return tuple(cells[c] for c in COLUMNS)


def _agrees(row: dict, values: set) -> bool:
    """Whether the row's energy and singularity count are one of its fields' ``(energy, count)``."""
    e = float(row["energy"])
    return any((fe == e or (math.isnan(fe) and math.isnan(e))) and fc == row["n_singularities"] for fe, fc in values)


def _found_rows(out: Path) -> dict:
    """``{key: [(file, line, row), ...]}`` over every rows file, in file order."""
    found = {}
    for path in row_files(out):
        for line, r in numbered_rows(path):
            found.setdefault(key_of(r), []).append((path, line, r))
    return found


def _decide(out: Path, config: SweepConfig, found: dict, keys) -> dict:
    runs = {(r.label, r.init or ""): r for r in config.runs}
    values = {}  # (mesh, graph, run text) -> its fields' values, read once per group
    rows = {}
    for key in keys:
        entries = found[key]
        distinct = {}
        for entry in entries if len(entries) > 1 else ():
            distinct.setdefault(_cells(entry[2]), entry)
        if len(distinct) <= 1:
            rows[key] = entries[0][2]
            continue
        distinct = list(distinct.values())
        run = runs.get((key[2], key[3]))
        group = None if run is None else (key[0], key[1], run.text)
        if group is not None and group not in values:
            values[group] = field_values(out, config, group)
        seed = -1 if key[4] == "" else int(key[4])
        agree = [e for e in distinct if _agrees(e[2], values.get(group, {}).get(seed, set()))]
        if len(agree) == 1:
            rows[key] = agree[0][2]
            continue
        (p1, l1, _), (p2, l2, _) = distinct[0], distinct[1]
        what = "none agrees" if not agree else "more than one agrees"
        name = f"{key[0]} {key[1]} {key[2]}" + (f":{key[3]}" if key[3] else "") + (f" seed {key[4]}" if key[4] else "")
        raise SweepError(
            f"{p1}: line {l1}: row {name} differs from the row at {p2.name} line {l2}, and {what} with its fields file; delete the wrong line"
        )
    return rows


def merged_rows(out, config: SweepConfig) -> dict:
    """``{key: row}`` over every rows file of ``out``, one row per key by the rule for duplicates
    of the module docstring (:class:`SweepError` naming both files and lines where it cannot
    decide)."""
    out = Path(out)
    found = _found_rows(out)
    return _decide(out, config, found, list(found))


def finalize(out, config: SweepConfig | None = None) -> bool:
    """If every row of the plan is in ``out``: rewrite ``runs.csv`` (from all ``runs*.csv``) in plan
    order, each row once (:func:`merged_rows`), and merge the field parts into one file per
    (mesh, graph, run).

    Returns whether the sweep was complete. Safe to call again after a crash inside it. A sweep
    calls it holding the folder's lock.
    """
    out = Path(out)
    if config is None:
        config = config_from_folder(out)
    order = [k for u in plan(config) for k in u.keys()]
    found = _found_rows(out)
    if any(k not in found for k in order):
        return False
    rows = _decide(out, config, found, order)
    write_rows(out / "runs.csv", (rows[k] for k in order))
    for extra in out.glob(PART_GLOB):
        extra.unlink()
    merge_fields(out, config)
    return True
