"""Ctrl-C that native solvers cannot swallow.

CasADi catches the ``KeyboardInterrupt`` raised while IPOPT runs, prints a
warning and returns the status ``NonIpopt_Exception_Thrown``; nlopt turns it
into a ``SystemError``. A back-end therefore runs its native call inside
:func:`watch`: while it runs, SIGINT sets a flag (and raises
``KeyboardInterrupt`` as Python's own handler does), and when the call
returns, by value or by whatever exception the library made of it, the flag
turns into a ``KeyboardInterrupt`` again.

Only the main thread can handle signals; elsewhere, or when the program has
a SIGINT handler of its own (or ignores SIGINT), :func:`watch` does nothing.
"""

import contextlib
import signal
import threading

_state = {"interrupted": False}


def _handler(signum, frame):
    _state["interrupted"] = True
    raise KeyboardInterrupt


def interrupted():
    """True if a SIGINT arrived inside :func:`watch` since it was entered."""
    return _state["interrupted"]


@contextlib.contextmanager
def watch():
    """Run a native solver call so that a Ctrl-C during it raises ``KeyboardInterrupt``.

    Raises
    ------
    KeyboardInterrupt
        When SIGINT arrived during the block, whatever the block returned or raised.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if previous is not signal.default_int_handler and previous is not _handler:
        yield
        return
    outer = previous is _handler
    if not outer:
        _state["interrupted"] = False
        signal.signal(signal.SIGINT, _handler)
    try:
        yield
    except KeyboardInterrupt:
        raise
    except BaseException:
        if _state["interrupted"]:
            raise KeyboardInterrupt from None
        raise
    finally:
        if not outer:
            signal.signal(signal.SIGINT, previous)
    if _state["interrupted"]:
        raise KeyboardInterrupt
