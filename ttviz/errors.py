"""User-facing errors. The command line prints these as one line and exits with status 2."""


class TtvizError(Exception):
    """Base class of every error a user can cause (bad input, bad file, missing extra)."""


class InvalidInputError(TtvizError, ValueError):
    """An argument has the wrong shape, type or value. The message names the argument and the expectation."""


class FileFormatError(TtvizError):
    """A file on disk is missing, corrupt or of the wrong version. The message names the file and the field."""


class MissingDependencyError(TtvizError, ImportError):
    """An optional extra is not installed. The message says how to install it."""


class SimulationError(TtvizError):
    """The simulator was driven outside what it supports (not a physics fault: those are results)."""


class OutputError(TtvizError):
    """An output cannot be written (disk full, read-only or unwritable directory). The message names the path."""


class IncompleteRunError(TtvizError):
    """A run ended with work units skipped after their retries; the message names them. Re-running resumes them."""
