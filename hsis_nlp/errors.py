"""Exceptions raised for bad input.

Every exception here is a ``ValueError`` subclass whose message names the
argument or file at fault, what was expected, what was received and what to
do about it. ``assert`` is kept for internal invariants only.
"""


class HsisError(ValueError):
    """Base class of every input error raised by hsis_nlp."""


class MeshError(HsisError):
    """A mesh or animation file is missing, unreadable or inconsistent."""


class RigError(HsisError):
    """A rig file or Rig object is malformed or does not fit the animation."""


class ProblemError(HsisError):
    """A problem (or a saved problem file) is malformed or ill-posed."""


class SolverError(HsisError):
    """A solver name or option is unknown, or the solver cannot take the problem."""


class OutputError(HsisError):
    """An output path cannot be written, or writing it would lose a file hsis did not write."""


class ExportError(RigError):
    """A rig cannot be written in an export format (glTF), or the export's arguments are bad."""


class KernelError(HsisError):
    """The compiled kernels of the K-sparse and rigid stages cannot be built (no C compiler,
    or it failed)."""
