"""Errors that name the file and the field at fault."""

from __future__ import annotations

from pathlib import Path


class FlopeError(Exception):
    """Base class of every error flope raises on purpose."""


class FormatError(FlopeError, ValueError):
    """A file on disk does not hold what its format promises.

    ``str(err)`` reads ``"<file>: <field>: <problem>"`` so that a user sees at once which
    file and which field to fix.
    """

    def __init__(self, path: str | Path | None, field: str, problem: str):
        self.path = None if path is None else Path(path)
        self.field = field
        self.problem = problem
        where = "<memory>" if path is None else str(path)
        super().__init__(f"{where}: {field}: {problem}")


class OutputExistsError(FlopeError, FileExistsError):
    """Refusal to overwrite a non-empty output without ``--overwrite`` / ``--resume``."""


class TooFewSamplesError(FlopeError, ValueError):
    """A network cannot be trained on what the data gave (no samples, or samples of one class)."""


class FlopeWarning(UserWarning):
    """Input that flope reads but that is probably a mistake (``"<file>: <field>: <problem>"``)."""
