"""The one exception type of the data layer."""

from __future__ import annotations


class DataError(ValueError):
    """Bad input data, a missing store or an unknown id; the message says where and how to fix it."""
