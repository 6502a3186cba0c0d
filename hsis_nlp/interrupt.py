"""Ctrl-C that native solvers cannot swallow or delay.

CasADi catches the ``KeyboardInterrupt`` raised while IPOPT runs, prints a
warning and returns the status ``NonIpopt_Exception_Thrown``; nlopt turns it
into a ``SystemError``; and while CasADi builds a solver (which can take many
seconds on a large problem) no Python code runs to notice a Ctrl-C at all.
A back-end therefore runs its native calls inside :func:`watch`:

* while the block runs, SIGINT sets a flag (and raises ``KeyboardInterrupt``
  as Python's own handler does); when the block ends, by value or by
  whatever exception the library made of it, the flag becomes a
  ``KeyboardInterrupt`` again;
* under :func:`hard_stop` (the command line turns it on), a watchdog thread
  also sees the signal (:func:`signal.set_wakeup_fd`; the native libraries
  release the GIL): if the block has not ended :data:`GRACE` seconds after
  the signal, it prints the message and ends the process with the exit
  code at once. Nothing is being written then: outputs are written only
  after the work (:mod:`hsis_nlp.output`).

Only the main thread handles signals; elsewhere, or when the program has a
SIGINT handler of its own (or ignores SIGINT), :func:`watch` does nothing.
"""

import contextlib
import os
import select
import signal
import sys
import threading

#: seconds a native call gets to return by itself after a Ctrl-C under hard_stop
GRACE = 0.5

_state = {"interrupted": False, "hard": None}


def _handler(signum, frame):
    _state["interrupted"] = True
    raise KeyboardInterrupt


def interrupted():
    """True if a SIGINT arrived inside :func:`watch` since it was entered."""
    return _state["interrupted"]


@contextlib.contextmanager
def hard_stop(code=130, message="interrupted"):
    """Within the block, a Ctrl-C that a native call does not return from ends the process.

    Parameters
    ----------
    code : int
        Exit code (130, the shell's code for SIGINT).
    message : str
        Written to stderr before exiting.
    """
    previous = _state["hard"]
    _state["hard"] = (int(code), str(message))
    try:
        yield
    finally:
        _state["hard"] = previous


def _watchdog(read_fd, stop_fd, done):
    while True:
        ready, _, _ = select.select([read_fd, stop_fd], [], [])
        if stop_fd in ready:
            return
        data = os.read(read_fd, 64)
        if signal.SIGINT in data and not done.wait(GRACE):
            hard = _state["hard"]
            if hard is None:
                return
            code, message = hard
            with contextlib.suppress(OSError):
                os.write(sys.stderr.fileno(), (message + "\n").encode())
            os._exit(code)


@contextlib.contextmanager
def _wakeup():
    """A watchdog thread on :func:`signal.set_wakeup_fd` while the block runs (hard_stop only)."""
    if _state["hard"] is None:
        yield
        return
    r, w = os.pipe()
    sr, sw = os.pipe()
    os.set_blocking(w, False)
    try:
        old = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    except (ValueError, OSError):  # pragma: no cover - not the main thread
        for fd in (r, w, sr, sw):
            os.close(fd)
        yield
        return
    done = threading.Event()
    dog = threading.Thread(target=_watchdog, args=(r, sr, done), daemon=True)
    dog.start()
    try:
        yield
    finally:
        done.set()
        signal.set_wakeup_fd(old)
        os.write(sw, b"x")
        dog.join()
        for fd in (r, w, sr, sw):
            os.close(fd)


@contextlib.contextmanager
def watch():
    """Run native solver calls so that a Ctrl-C during them raises ``KeyboardInterrupt``.

    Raises
    ------
    KeyboardInterrupt
        When SIGINT arrived during the block, whatever the block returned or raised.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGINT)
    if previous is _handler:  # nested: the outer watch() does it all
        yield
        return
    if previous is not signal.default_int_handler:
        yield
        return
    _state["interrupted"] = False
    signal.signal(signal.SIGINT, _handler)
    try:
        with _wakeup():
            yield
    except KeyboardInterrupt:
        raise
    except BaseException:
        if _state["interrupted"]:
            raise KeyboardInterrupt from None
        raise
    finally:
        signal.signal(signal.SIGINT, previous)
    if _state["interrupted"]:
        raise KeyboardInterrupt
