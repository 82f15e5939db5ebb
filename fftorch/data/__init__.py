"""The shipped models: small generated meshes (``meshes/`` of a checkout, package data of a wheel).

``fftorch/data/meshes`` is a link to the checkout's top-level ``meshes/`` folder, the one source
of truth; a wheel carries the same files as package data. Models are looked up with
:mod:`importlib.resources`, so they resolve the same way from a checkout, an editable install
and a wheel.
"""

from __future__ import annotations

import os
from importlib import resources

__all__ = ["shipped_models", "model_path", "resolve_mesh_path"]


def _folder():
    return resources.files(__name__) / "meshes"


def shipped_models() -> list[str]:
    """Names of the shipped models (``duck_coarse``, ``ring_fine``, ...), sorted."""
    folder = _folder()
    if not folder.is_dir():
        return []
    return sorted(p.name[:-4] for p in folder.iterdir() if p.name.endswith(".obj"))


def model_path(name: str) -> str:
    """The file of shipped model ``name``; a ValueError lists the names when it is not one."""
    path = _folder() / f"{name}.obj"
    if not path.is_file():
        raise ValueError(f"{name}: not a shipped model (shipped: {', '.join(shipped_models())})")
    return os.fspath(path)


def resolve_mesh_path(text: str) -> str:
    """A path as given, or a shipped model name (``duck_coarse``) resolved to its file."""
    if os.path.exists(text) or os.sep in text or "." in os.path.basename(text):
        return text
    path = _folder() / f"{text}.obj"
    return os.fspath(path) if path.is_file() else text
