"""The warnings shown while a block runs, as a list of their messages (for report.json).

::

    with shown_warnings() as shown:
        ...                      # warnings.warn(...) anywhere below
    report["warnings"] += shown  # every message that was shown, in order

The warnings are still shown as before (through whatever
:func:`warnings.showwarning` was in place); this only keeps their text.
Filters apply as usual: a warning the filters hide is not recorded.
"""

import contextlib
import warnings


@contextlib.contextmanager
def shown_warnings():
    """Record the message of every warning shown inside the block.

    Yields
    ------
    list of str
        Filled while the block runs; a message shown twice is kept once.
    """
    shown = []
    with warnings.catch_warnings():
        previous = warnings.showwarning

        def show(message, category, filename, lineno, file=None, line=None):
            text = str(message)
            if text not in shown:
                shown.append(text)
            previous(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        yield shown


def merge(first, second):
    """``first`` then the messages of ``second`` not in it (order kept)."""
    out = list(first)
    out += [m for m in second if m not in out]
    return out
