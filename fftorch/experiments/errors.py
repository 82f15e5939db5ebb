"""The errors and warnings of the experiments layer."""

from __future__ import annotations

__all__ = ["FolderInUseError", "SweepError", "SweepWarning"]


class SweepError(ValueError):
    """A sweep that cannot run as asked (bad run text, foreign output folder...)."""


class FolderInUseError(SweepError):
    """A sweep folder whose lock another process (or another thread of this one) holds."""


class SweepWarning(UserWarning):
    """A resumed sweep whose software or device changed since it started, or a damaged file of a
    sweep folder that the sweep solves or writes again."""
