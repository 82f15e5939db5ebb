"""A sweep folder: its ``config.json``, the mesh copies, what is done, and the final merge.

* ``config.json``: the configuration's identity (:meth:`~fftorch.experiments.config.SweepConfig.identity`;
  a folder holding another one is refused), the mesh paths, and one record per invocation
  (command, time, batch, requested L-BFGS backend, device, threads, versions);
* ``meshes/NAME.npz``: a copy of each mesh's arrays, so figures need no original file;
* rows (:mod:`fftorch.experiments.rows`) and fields (:mod:`fftorch.experiments.fields`): a row
  counts as done when it is in a rows file and its fields are on disk (:func:`complete_keys`);
  :func:`finalize` rewrites ``runs.csv`` in plan order and merges the fields once every row is in.

Folders written by older versions are read and resumed: the ``lbfgs_backend`` their identity
holds is not part of the identity any more, and their rows files are converted to the current
encoding when the folder is set up again (:func:`prepare_folder`).
"""

from __future__ import annotations

import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from fftorch._io import atomic_text
from fftorch.experiments.config import LEGACY_IDENTITY_KEYS, SweepConfig, file_digest
from fftorch.experiments.errors import SweepError, SweepWarning
from fftorch.experiments.fields import field_keys, merge_fields, save_npz
from fftorch.experiments.plan import plan
from fftorch.experiments.rows import PART_GLOB, done_keys, key_of, read_rows, row_files, upgrade_rows_file, write_rows
from fftorch.solvers.base import LBFGSOptions

__all__ = ["complete_keys", "config_from_folder", "finalize", "load_config", "load_mesh_copy", "prepare_folder"]


def load_config(out) -> dict:
    """The ``config.json`` of a sweep folder."""
    path = Path(out) / "config.json"
    if not path.is_file():
        raise SweepError(f"{out}: not a sweep folder (no config.json)")
    try:
        rec = json.loads(path.read_text())
    except ValueError as exc:
        raise SweepError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(rec, dict):
        raise SweepError(f"{path}: not a configuration written by this package")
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


def _check_folder(out: Path, identity: dict) -> None:
    path = out / "config.json"
    if not path.exists():
        if (out / "runs.csv").exists():
            raise SweepError(f"{out}: has runs.csv but no config.json; not a sweep folder of this package")
        return
    try:
        old = json.loads(path.read_text())["identity"]
        old = {k: v for k, v in old.items() if k not in LEGACY_IDENTITY_KEYS}
    except (ValueError, KeyError, TypeError, AttributeError):
        raise SweepError(f"{path}: unreadable sweep configuration") from None
    if old != identity:
        diff = [k for k in identity if old.get(k) != identity[k]]
        raise SweepError(
            f"{out}: holds a sweep with a different configuration ({', '.join(diff)} differ); use another --out folder"
        )


def _write_config(out: Path, config: SweepConfig, identity: dict, device, batch: int, backend: str | None, extra: dict | None = None) -> None:
    import scipy
    import torch
    import trimesh

    from fftorch import __version__

    path = out / "config.json"
    if path.exists():
        record = json.loads(path.read_text())
    else:
        record = {"identity": identity, "invocations": []}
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


def _save_meshes(out: Path, config: SweepConfig, loaded: dict) -> None:
    """Copy each mesh's arrays into ``out/meshes/NAME.npz`` (figures need no original file)."""
    from fftorch.mesh import load_mesh

    folder = out / "meshes"
    folder.mkdir(exist_ok=True)
    for name, path in zip(config.mesh_names, config.meshes):
        target = folder / f"{name}.npz"
        if not target.exists():
            m = loaded.get(name) or load_mesh(path)
            save_npz(target, vertices=m.vertices, faces=m.faces, sha256=np.array(file_digest(path)))


def load_mesh_copy(out, name: str):
    """The mesh ``name`` of a sweep folder, from the copy the sweep made."""
    from fftorch.mesh import mesh_from_arrays

    path = Path(out) / "meshes" / f"{name}.npz"
    if not path.is_file():
        raise SweepError(f"{path}: no copy of mesh {name} in this sweep folder")
    with np.load(path) as z:
        return mesh_from_arrays(z["vertices"], z["faces"], source=f"{name} (copy in {out})")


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
    """Create ``out`` if needed, refuse it if it holds another configuration or a rows file that
    does not read (:class:`SweepError`, before anything is recorded), record this invocation in
    ``config.json`` and convert rows files of an older version.

    ``backend``: the L-BFGS backend asked for (recorded; rows record the one each used).
    ``meshes``: already loaded meshes by name (the others are read from their files for the
    folder's copies).
    """
    import torch

    out = Path(out)
    identity = config.identity()
    out.mkdir(parents=True, exist_ok=True)
    _check_folder(out, identity)
    for path in row_files(out):
        read_rows(path)  # every rows file reads (a malformed one is refused before anything is recorded)
    previous = json.loads((out / "config.json").read_text())["invocations"] if (out / "config.json").exists() else []
    _write_config(out, config, identity, torch.device(device), batch, backend, extra)
    for folder in (out, out / "fields", out / "fields" / "parts", out / "meshes"):
        for tmp in folder.glob(".tmp-*") if folder.is_dir() else ():
            tmp.unlink()  # left by a kill during an atomic write (no rank is writing yet)
    for path in row_files(out):
        upgrade_rows_file(path)  # rows of an older version (its lbfgs_backend stays in the identity)
    _save_meshes(out, config, meshes or {})
    if previous:
        now = json.loads((out / "config.json").read_text())["invocations"][-1]
        first = previous[0]
        was = dict(first["versions"], device=first.get("device_name"))
        is_ = dict(now["versions"], device=now.get("device_name"))
        changed = [k for k in ("fftorch", "torch", "device") if was.get(k) != is_.get(k)]
        if changed:
            detail = ", ".join(f"{k} {was.get(k)} -> {is_.get(k)}" for k in changed)
            warnings.warn(
                f"{out}: {', '.join(changed)} changed since the sweep started ({detail}); new rows may differ from old ones in the last bits",
                SweepWarning,
                stacklevel=2,
            )


def complete_keys(out, config: SweepConfig) -> set:
    """Row keys that count as done in ``out``: a row in a rows file and its fields on disk."""
    return done_keys(out) & field_keys(Path(out), config)


def finalize(out, config: SweepConfig | None = None) -> bool:
    """If every row of the plan is in ``out``: rewrite ``runs.csv`` (from all ``runs*.csv``) in plan
    order, each row once, and merge the field parts into one file per (mesh, graph, run).

    Returns whether the sweep was complete. Safe to call again after a crash inside it.
    """
    out = Path(out)
    if config is None:
        config = config_from_folder(out)
    rows = {}
    for path in row_files(out):
        for r in read_rows(path):
            rows.setdefault(key_of(r), r)
    order = [k for u in plan(config) for k in u.keys()]
    if any(k not in rows for k in order):
        return False
    write_rows(out / "runs.csv", (rows[k] for k in order))
    for extra in out.glob(PART_GLOB):
        extra.unlink()
    merge_fields(out, config)
    return True
