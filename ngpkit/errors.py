"""Errors that the user should see as one clear message (the CLI prints them without a traceback)."""

from __future__ import annotations


class NgpError(Exception):
    """Base class for user-facing errors."""


class DatasetError(NgpError):
    """A dataset is missing, malformed or inconsistent; the message names the file and key or frame."""


class RunError(NgpError):
    """A run directory is missing, incomplete or incompatible."""
