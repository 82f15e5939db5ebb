"""The shipped models: small generated meshes (``meshes/`` of a checkout, package data of a wheel).

``fftorch/data/meshes`` is a link to the checkout's top-level ``meshes/`` folder, the one source
of truth; building a wheel copies the files it points to into ``fftorch/data/meshes/`` as package
data (``setup.cfg``). Models are looked up with :mod:`importlib.resources`, so they resolve the same
way from a checkout, an editable install and a wheel. ``scripts/make_meshes.py`` regenerates them.

The folder holds three listings: :func:`shipped_models`, the ring, rocker and duck models that the
test suite runs over, :func:`domain_models`, the domains with holes of :data:`DOMAIN_SHAPES`
(gear, plate, two annuli), kept apart so those tests do not grow with them, and
:func:`surface_models`, the curved surfaces of :data:`SURFACE_SHAPES` (sphere, torus, genus-2,
bumps, tube). :func:`model_path`,
:func:`resolve_mesh_path` (so :func:`fftorch.load_mesh`) and the name hints take either.
"""

from __future__ import annotations

import difflib
import os
from importlib import resources

__all__ = ["DOMAIN_SHAPES", "SURFACE_SHAPES", "shipped_models", "domain_models", "surface_models", "model_path", "close_models", "resolve_mesh_path"]


#: Shapes of the domain models (``gear_coarse``, ...): :data:`fftorch.mesh.outlines.DOMAIN_SHAPES`.
DOMAIN_SHAPES = ("gear", "plate", "annulus030", "annulus070")

#: Shapes of the shipped surfaces (``sphere_coarse``, ...): :data:`fftorch.mesh.surface_models.SURFACE_SHAPES`.
SURFACE_SHAPES = ("sphere", "torus", "genus2", "bumps", "tube")


def _folder():
    return resources.files(__name__) / "meshes"


def _all_models() -> list[str]:
    folder = _folder()
    if not folder.is_dir():
        return []
    return sorted(p.name[:-4] for p in folder.iterdir() if p.name.endswith(".obj"))


def _is_domain(model: str) -> bool:
    return model.rsplit("_", 1)[0] in DOMAIN_SHAPES


def _is_surface(model: str) -> bool:
    return model.rsplit("_", 1)[0] in SURFACE_SHAPES


def shipped_models() -> list[str]:
    """Names of the shipped planar models other than the domains (``duck_coarse``, ``ring_fine``, ...), sorted."""
    return [m for m in _all_models() if not _is_domain(m) and not _is_surface(m)]


def surface_models() -> list[str]:
    """Names of the shipped surfaces (``bumps_coarse``, ..., ``tube_fine``), sorted."""
    return [m for m in _all_models() if _is_surface(m)]


def domain_models() -> list[str]:
    """Names of the shipped domain models (``annulus030_coarse``, ..., ``plate_fine``), sorted."""
    return [m for m in _all_models() if _is_domain(m)]


def close_models(name: str) -> list[str]:
    """Shipped model names (domains included) close to ``name``, sorted: those it starts (``duck`` gives ``duck_coarse``
    and ``duck_fine``) or whose shape it names (``duck_medium`` gives the ducks); failing that,
    :func:`difflib.get_close_matches`, best first; else none."""
    models = _all_models()
    stem = name.split("_")[0]
    related = [m for m in models if m.startswith(name + "_") or m.split("_")[0] == stem]
    return related or difflib.get_close_matches(name, models, n=4, cutoff=0.6)


def _hint(name: str) -> str:
    close = close_models(name)
    if close:
        return f"did you mean {' or '.join(close)}?"
    return f"shipped models: {', '.join(_all_models()) or 'none'}"


def model_path(name: str) -> str:
    """The file of shipped model ``name`` (a domain model too); a ValueError suggests close names when it is not one."""
    path = _folder() / f"{name}.obj"
    if not path.is_file():
        raise ValueError(f"{name}: not a shipped model ({_hint(name)})")
    return os.fspath(path)


def resolve_mesh_path(text: str) -> str:
    """The file a mesh argument names: a path as given, or a shipped model name (``duck_coarse``).

    A path (anything that exists, or has a folder or a suffix) is returned unchanged, so a missing
    file gets :func:`fftorch.mesh.load_mesh`'s ``no such file`` error (a
    :class:`fftorch.mesh.MeshError`: errors of files stay MeshErrors). A bare name that is neither
    a file nor a shipped model raises a plain ValueError (like :func:`model_path`), one line that
    suggests the close shipped names: ``duck: no such file, nor a shipped model (did you mean
    duck_coarse or duck_fine?)``. This module imports neither numpy nor torch, so the command line
    reports a mistyped name at once.
    """
    if os.path.exists(text) or os.sep in text or (os.altsep and os.altsep in text) or "." in os.path.basename(text):
        return text
    path = _folder() / f"{text}.obj"
    if path.is_file():
        return os.fspath(path)
    raise ValueError(f"{text}: no such file, nor a shipped model ({_hint(text)})")
