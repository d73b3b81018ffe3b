"""Typed errors of the dataset readers and writers."""

from __future__ import annotations

from foothold_api.errors import FootholdsError

__all__ = ["DatasetError"]


class DatasetError(FootholdsError, ValueError):
    """A recording or file could not be read or written as asked.

    The message always names the file and, where the file itself is at fault,
    where in it the problem was found (byte offset, record or line number).
    """
