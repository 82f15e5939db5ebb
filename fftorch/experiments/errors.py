"""The errors and warnings of the experiments layer."""

from __future__ import annotations

__all__ = ["SweepError", "SweepWarning"]


class SweepError(ValueError):
    """A sweep that cannot run as asked (bad run text, foreign output folder...)."""


class SweepWarning(UserWarning):
    """A resumed sweep whose software or device changed since it started."""
