"""The CLI's error type, and the atomic writes it uses (from ``control.fileio``)."""

from __future__ import annotations

from viscover.control.fileio import (OutputError, atomic_output, atomic_write_json,
                                     atomic_write_text)

__all__ = ["atomic_write_text", "atomic_write_json", "atomic_output", "CliError", "OutputError"]


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""
