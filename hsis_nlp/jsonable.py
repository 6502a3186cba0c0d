"""JSON-ready copies of the package's data: one coercion for reports, results, manifests, rigs."""

from pathlib import Path

import numpy as np


class NotJSON(TypeError):
    """A value with no JSON form (``value`` holds it), raised by ``jsonable(..., strict=True)``."""

    def __init__(self, value):
        super().__init__(f"{type(value).__name__} ({value!r}) is not JSON data")
        self.value = value


def jsonable(v, strict=False):
    """``v`` with numpy scalars as Python numbers, arrays as lists, paths as strings.

    Dict keys become strings; tuples become lists.

    Parameters
    ----------
    v : object
    strict : bool
        What to do with any other object: False writes its ``str()``, True
        raises :class:`NotJSON`.

    Returns
    -------
    object
        Made of dict, list, str, int, float, bool and None.
    """
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, (str, bool, int, float)) or v is None:
        return v
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist(), strict)
    if isinstance(v, (list, tuple)):
        return [jsonable(u, strict) for u in v]
    if isinstance(v, dict):
        return {str(k): jsonable(u, strict) for k, u in v.items()}
    if isinstance(v, Path):
        return str(v)
    if strict:
        raise NotJSON(v)
    return str(v)
