"""The package's threads: BLAS thread limits, and a pool for independent jobs.

The products in this package are small and many: on a machine of two
shared cores one BLAS thread is much faster than OpenBLAS's default
(TUNING.md). IPOPT's MUMPS calls the OpenBLAS bundled with CasADi, whose
second thread spins on the other core (system time, not wall time, see
TUNING.md). threadpoolctl sees numpy's OpenBLAS but not CasADi's (its file
name has another prefix), so that one is set through its own
``openblas_set_num_threads`` (:func:`limited_threads`). One large product
may have more (:func:`blas_threads`).

Large work that splits into independent jobs (the flat's vertex parts,
:mod:`hsis_nlp.flat_data`; Stage 1's vertex blocks) runs them side by side
on a pool of :data:`POOL_THREADS` threads instead (:func:`side_by_side`),
each on one BLAS thread.
"""

import contextlib
import ctypes
import glob
import os
import threading
from concurrent.futures import ThreadPoolExecutor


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


#: threads of the package's pool (:func:`side_by_side`): the cores of the machines this is
#: tuned on
POOL_THREADS = 2
_pool = None
_pool_lock = threading.Lock()


def _kernels():
    """The compiled kernels if loaded already (None otherwise: this never builds them)."""
    from .stages import kernels

    return kernels.loaded()


def _kernel_threads():
    """The OpenMP threads of the compiled kernels in this thread: ``hsis_threads()``, or
    before they are loaded (or without them) ``OMP_NUM_THREADS`` or the cores."""
    lib = _kernels()
    if lib is not None:
        return int(lib.hsis_threads())
    try:
        return max(1, int(os.environ.get("OMP_NUM_THREADS", "").split(",")[0]))
    except ValueError:
        return _CORES


_worker = threading.local()


def _in_worker(kernel_threads, fn, args):
    """``fn(*args)`` in a pool thread whose compiled kernels run on ``kernel_threads`` OpenMP
    threads (set once per thread, when the kernels are loaded)."""
    lib = _kernels()
    if lib is not None and getattr(_worker, "threads", None) != (lib, kernel_threads):
        lib.hsis_set_threads(kernel_threads)
        _worker.threads = (lib, kernel_threads)
    return fn(*args)


def _reset_pool():  # a forked child has none of the parent's threads (nor its lock's owner)
    global _pool, _pool_lock
    _pool = None
    _pool_lock = threading.Lock()


os.register_at_fork(after_in_child=_reset_pool)


def _executor():
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(POOL_THREADS, thread_name_prefix="hsis")
        return _pool


def pool_threads(jobs):
    """The threads ``jobs`` independent jobs run on (:func:`side_by_side`): at most
    :data:`POOL_THREADS`, one per core.

    One when there is one job, when the compiled kernels run on one OpenMP
    thread (``OMP_NUM_THREADS=1``, or a compiler without OpenMP) or when
    numpy's BLAS runs on more than one (outside :func:`limited_threads`: the
    jobs' products would oversubscribe the cores).

    Parameters
    ----------
    jobs : int

    Returns
    -------
    int
    """
    if jobs < 2:
        return 1
    if any(c.get_num_threads() > 1 for c in _blas_controllers()):
        return 1
    return max(1, min(jobs, POOL_THREADS, _kernel_threads(), _CORES))


def side_by_side(fn, jobs, threads):
    """``[fn(*job) for job in jobs]``, on at most ``threads`` threads of the package's pool.

    For jobs that spend their time in code that releases the GIL (numpy's
    BLAS and LAPACK, the ctypes kernels: in each worker they run on the
    caller's OpenMP threads divided among the ``threads``). Each of
    ``threads`` workers takes the next job until none is left. A job's
    exception is raised here, and Ctrl-C interrupts the wait: either way no
    worker starts another job (those running finish). Called from a pool
    thread, the jobs run there, one after the other.

    Parameters
    ----------
    fn : callable
    jobs : list of tuple
        The arguments of each call.
    threads : int
        :func:`pool_threads` of ``len(jobs)`` (1: one after the other, here).

    Returns
    -------
    list
        The results in the order of ``jobs``.
    """
    jobs = list(jobs)
    threads = min(int(threads), len(jobs), POOL_THREADS)
    if threads < 2 or getattr(_worker, "in_pool", False):
        return [fn(*job) for job in jobs]
    per = max(1, _kernel_threads() // threads)  # the caller's OpenMP threads, shared
    results = [None] * len(jobs)
    order = iter(range(len(jobs)))
    lock, stop = threading.Lock(), threading.Event()

    def drain():
        _worker.in_pool = True
        try:
            while True:
                with lock:  # the stop is read and set under the lock: no job after it
                    i = None if stop.is_set() else next(order, None)
                if i is None:
                    return
                results[i] = _in_worker(per, fn, jobs[i])
        except BaseException:
            with lock:
                stop.set()
            raise
        finally:
            _worker.in_pool = False

    futures = []
    try:
        for _ in range(threads):
            futures.append(_executor().submit(drain))
        for f in futures:
            f.result()
    except BaseException:
        with lock:
            stop.set()
        raise
    return results
