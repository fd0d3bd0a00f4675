"""The project's exceptions.  Every error a user can cause names the offending thing."""

from __future__ import annotations


class LifelongError(Exception):
    """Base class of every error this project raises on purpose."""


class UnknownSuiteError(LifelongError, KeyError):
    def __str__(self) -> str:  # KeyError would print the message quoted
        return str(self.args[0]) if self.args else "unknown suite"


class UnknownTaskError(LifelongError, KeyError):
    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown task"


class InitStateOutOfRangeError(LifelongError, IndexError):
    pass


class DemoFileError(LifelongError):
    """A demonstration file is missing, truncated, corrupt or not in LIBERO's layout."""


class ValidationError(LifelongError, ValueError):
    """Input data has the wrong shape, dtype, NaN/inf values or missing fields."""


class EncoderMismatchError(LifelongError):
    """Vectors made by one encoder were about to be mixed with those of another."""


class StoreError(LifelongError):
    """The embedding memory is missing, empty where it must not be, or inconsistent."""


class UnknownNameError(LifelongError, KeyError):
    """A registry (algorithms, encoders, paraphrasers, protocols) has no entry of that name."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown name"


class CheckpointError(LifelongError):
    """A checkpoint is missing, corrupt, or was made by a different architecture/config."""


class ReadOnlyViolation(LifelongError):
    """A SQL statement tried to modify data or touch files."""


class IngestError(StoreError):
    """An ingest call failed after validation; the message says what was committed before it."""


class SqlError(LifelongError):
    """A read-only SQL query parsed but failed when DuckDB bound or ran it (unknown column, bad cast)."""


def one_line(text: object) -> str:
    """``text`` on one line: its lines joined by " | ", blank lines and surrounding space dropped.

    DuckDB and other libraries put context on extra lines (``LINE 1: ...``); a CLI error is one line.
    """
    return " | ".join(line.strip() for line in str(text).splitlines() if line.strip())
