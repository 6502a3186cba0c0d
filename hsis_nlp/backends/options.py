"""One rule for the options of every back-end: known names, values of the right type.

A back-end declares ``DEFAULTS`` (every option it takes and its default; the
default's type is the option's type) and, for options without a default,
``OPTIONAL`` (name -> type). :func:`check_options` merges the given options
over the defaults, converting the strings of the command line, and refuses
an unknown name (naming the closest known one) or a value of the wrong type,
before any solve.
"""

import difflib

import numpy as np

from ..errors import SolverError

_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")
_WHAT = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def closest_name(name, names):
    """``"; did you mean 'x'?"`` for the closest of ``names`` (empty when none is close)."""
    close = difflib.get_close_matches(str(name), sorted(names), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def unknown_option(solver, name, names):
    """The SolverError of an option ``name`` that ``solver`` does not take."""
    return SolverError(f"{solver}: unknown option {name!r}{closest_name(name, names)} "
                       f"(options: {', '.join(sorted(names))})")


def convert(value, kind):
    """``value`` as ``kind`` (bool, int, float or str), or raise ValueError.

    Strings (from the command line) are parsed; an integral float (of any
    float type) is an int, any other a refusal; a bool (also numpy's) is
    never a number.
    """
    if kind is bool:
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        if isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
            return value.strip().lower() in _TRUE
        raise ValueError
    if kind is str:
        if isinstance(value, str):
            return value
        raise ValueError
    if isinstance(value, (bool, np.bool_)):
        raise ValueError
    if kind is int:
        if isinstance(value, str):
            value = value.strip()
            try:
                return int(value)
            except ValueError:
                value = float(value)
        if isinstance(value, (int, np.integer)):
            return int(value)
        if not float(value).is_integer():  # 2.5, np.float32(5.5), Fraction(5, 2): refused
            raise ValueError
        return int(float(value))
    if kind is float:
        return float(value)
    return value  # pragma: no cover - a type the back-end checks itself


def check_options(solver, options, defaults, optional=None):
    """``defaults`` under ``options``, each converted to its option's type.

    Parameters
    ----------
    solver : str
        The back-end's name, for the messages.
    options : dict or None
    defaults : dict
        Every option with a default; the default's type is the option's.
    optional : dict, optional
        Options without a default: name -> type (a None value leaves one unset).

    Returns
    -------
    dict

    Raises
    ------
    SolverError
        An unknown option (with the closest known name), or a value that is
        not of the option's type.
    """
    optional = optional or {}
    names = set(defaults) | set(optional)
    out = dict(defaults)
    for key, value in (options or {}).items():
        if key not in names:
            raise unknown_option(solver, key, names)
        kind = type(defaults[key]) if key in defaults else optional[key]
        if value is None and key in optional:
            out[key] = None
            continue
        try:
            out[key] = convert(value, kind)
        except (TypeError, ValueError, OverflowError):
            raise SolverError(f"{solver}: option {key} must be {_WHAT.get(kind, kind.__name__)}, "
                              f"got {value!r}") from None
    return out


def check_nonnegative(solver, opts, defaults):
    """Refuse a negative count or a negative or non-finite number in ``opts``.

    Every option whose default in ``defaults`` is an ``int`` (not a bool) must
    be ``>= 0``, every one whose default is a ``float`` finite and ``>= 0``:
    the iteration counts, tolerances, fractions and time limits of the
    structured back-ends, which would otherwise skip the solve or never stop.
    """
    for key, default in defaults.items():
        v = opts.get(key)
        if type(default) is int and v < 0:
            raise SolverError(f"{solver}: {key} must be an integer >= 0, got {v!r}")
        if type(default) is float and (not np.isfinite(v) or v < 0):
            raise SolverError(f"{solver}: {key} must be a finite number >= 0, got {v!r}")
