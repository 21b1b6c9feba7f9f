"""Typed errors raised at the boundaries of bopbench.

Every message names the file (or config key), the field and what was expected, so a user
can fix the input without reading a traceback.
"""
from __future__ import annotations


class BopbenchError(Exception):
    """Base class of every error bopbench raises on purpose."""


class DataError(BopbenchError):
    """A dataset, detection or results file is missing, malformed or inconsistent."""


class ConfigError(BopbenchError):
    """A run configuration is invalid (unknown key, wrong type, out-of-range value)."""


class BackendError(BopbenchError):
    """A feature backend is unknown or cannot be built (e.g. missing model weights)."""


class CacheWriteError(BopbenchError):
    """A cache entry could not be written (no space left, a read-only or missing folder)."""
