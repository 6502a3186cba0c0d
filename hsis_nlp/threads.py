"""A context that limits the BLAS threads of numpy and of CasADi's own OpenBLAS.

The products in this package are small and many: on a machine of two
shared cores one BLAS thread is much faster than OpenBLAS's default
(TUNING.md). IPOPT's MUMPS calls the OpenBLAS bundled with CasADi, whose
second thread spins on the other core (system time, not wall time, see
TUNING.md). threadpoolctl sees numpy's OpenBLAS but not CasADi's (its file
name has another prefix), so that one is set through its own
``openblas_set_num_threads``.
"""

import contextlib
import ctypes
import glob
import os


def _casadi_openblas():
    """CasADi's bundled OpenBLAS as a ctypes library, or None when there is none."""
    try:
        import casadi
    except ImportError:  # pragma: no cover
        return None
    # the wheel holds three copies (.so, .so.0, .so.0.3), not symlinks: take the
    # one already mapped, else the soname that MUMPS will ask the loader for
    paths = []
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({line.split()[-1] for line in fh if "libcasadi-tp-openblas" in line})
    except OSError:  # pragma: no cover (not Linux)
        pass
    paths += glob.glob(os.path.join(os.path.dirname(casadi.__file__),
                                    "libcasadi-tp-openblas.so.0"))
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
            lib.openblas_get_num_threads.restype = ctypes.c_int
            lib.openblas_set_num_threads.argtypes = [ctypes.c_int]
            return lib
        except (OSError, AttributeError):
            continue
    return None


@contextlib.contextmanager
def limited_threads(n):
    """Run the block with at most ``n`` BLAS threads (numpy's and CasADi's).

    Parameters
    ----------
    n : int or None
        Thread count; None leaves every library alone.
    """
    if n is None:
        yield
        return
    from threadpoolctl import threadpool_limits

    lib = _casadi_openblas()
    before = lib.openblas_get_num_threads() if lib is not None else None
    try:
        if lib is not None:
            lib.openblas_set_num_threads(int(n))
        with threadpool_limits(limits=int(n), user_api="blas"):
            yield
    finally:
        if lib is not None and before is not None:
            lib.openblas_set_num_threads(int(before))


_BLAS = None
try:  # the cores this process may run on (blas_threads' cap)
    _CORES = len(os.sched_getaffinity(0))
except (AttributeError, OSError):  # pragma: no cover (not Linux)
    _CORES = os.cpu_count() or 1


def _blas_controllers():
    """threadpoolctl's controllers of the BLAS libraries loaded now (found once)."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = [c for c in ThreadpoolController().lib_controllers if c.user_api == "blas"]
    return _BLAS


@contextlib.contextmanager
def blas_threads(n):
    """Run the block with ``n`` threads (at most one per core it may run on) in numpy's and
    scipy's BLAS, then restore the counts.

    For a large factorisation inside a region limited to one thread
    (:func:`limited_threads`); setting the counts costs about a microsecond.

    Parameters
    ----------
    n : int
    """
    libs = _blas_controllers()
    n = max(1, min(int(n), _CORES))
    before = [c.get_num_threads() for c in libs]
    try:
        for c in libs:
            c.set_num_threads(n)
        yield
    finally:
        for c, b in zip(libs, before):
            c.set_num_threads(b)
