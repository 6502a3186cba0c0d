"""The versions of hsis_nlp and of the libraries it runs on (for reports and problem files)."""

import platform
from importlib import metadata

from . import __version__

#: the libraries whose versions are recorded (those not installed are left out)
LIBRARIES = ("numpy", "scipy", "casadi", "nlopt", "pymeshlab")


def versions():
    """``{"hsis_nlp": ..., "python": ..., "numpy": ..., ...}`` of this installation.

    Returns
    -------
    dict of str to str
    """
    out = {"hsis_nlp": __version__, "python": platform.python_version()}
    for name in LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:  # pragma: no cover - depends on the install
            pass
    return out
