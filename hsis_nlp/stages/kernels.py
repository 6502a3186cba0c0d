"""The compiled kernels of the closest flat and the K-sparse and rigid stages: ``kernels.c``
as a loaded library.

The C source beside this module is compiled once with the system's C
compiler (:func:`hsis_nlp.compiled.compiler`: ``$HSIS_CC``, ``cc`` or
``gcc``), with OpenMP when the compiler has it (else the vertex loops run
on one thread), cached as :func:`hsis_nlp.compiled.library` caches CasADi's
generated code, and loaded with ctypes: a cached library loads in about a
millisecond, where a JIT's runtime costs a fixed fraction of a second in
every process. :mod:`~hsis_nlp.stages.support_qp` and
:mod:`~hsis_nlp.stages.rigid_handles` need it (:func:`load`); the flat's
batched solve (:func:`hsis_nlp.bilinear._packed_schur_solve`) uses it when
it can be had and numpy otherwise (:func:`available`).
"""

import ctypes
from pathlib import Path

from .. import compiled
from ..errors import KernelError

#: the C source of the kernels
SOURCE = Path(__file__).with_name("kernels.c")
#: compiler flags with OpenMP, and without it (a compiler that lacks OpenMP)
FLAGS = ("-O2", "-fPIC", "-shared", "-fopenmp")
FLAGS_SERIAL = ("-O2", "-fPIC", "-shared")
#: added first where the CPU has AVX2 and FMA (x86-64): the kernels' loops over blocks of
#: vertices in 256-bit registers (see TUNING.md); the other builds stay the fallbacks
VECTOR_FLAGS = ("-mavx2", "-mfma")
#: the functions the library exports (name, result type, argument types)
_P, _I = ctypes.c_void_p, ctypes.c_int64
_SIGNATURES = {
    "hsis_threads": (ctypes.c_int, []),
    "hsis_set_threads": (None, [ctypes.c_int]),
    "hsis_solve_supports": (ctypes.c_int, [_P, _P, _P, _I, _I, _P, _P, _I, _I, _P]),
    "hsis_screening_scores": (ctypes.c_int, [_P, _P, _I, _I, _P, _P, _I, _P]),
    "hsis_greedy": (ctypes.c_int, [_P, _P, _P, _I, _I, _I, _I, _P, _P, _P]),
    "hsis_swap": (_I, [_P, _P, _P, _I, _I, _I, _I, _P, _P, _P]),
    "hsis_exchange": (_I, [_P, _P, _P, _I, _I, _I, _I, _P, _P, _P]),
    "hsis_max_trace_rotations": (None, [_P, _P, _I]),
    "hsis_procrustes_sweeps": (ctypes.c_int, [_P, _P, _P, _I, _I, _P, _I, _I]),
    "hsis_packed_schur_solve": (ctypes.c_int, [_P, _I, _I, _P, _P]),
    "hsis_gram_schur_solve": (ctypes.c_int, [_P, _P, _P, _P, _I, _I, ctypes.c_double, _P, _P]),
    "hsis_simplex_qps": (ctypes.c_int, [_P, _P, _I, _I, _I, ctypes.c_double, _P, _P, _P]),
}

_library = None
#: why the library could not be had, once :func:`available` failed (not tried again)
_failed = None


def _open(path, functions=tuple(_SIGNATURES)):
    """The library at ``path`` with its signatures set, or None when it lacks one."""
    try:
        lib = ctypes.CDLL(str(path))
        for name in functions:
            res, args = _SIGNATURES[name]
            f = getattr(lib, name)
            f.restype, f.argtypes = res, args
    except (OSError, AttributeError):
        return None
    return lib


def _loads(path, functions):
    return _open(path, functions) is not None


def _cpu_has_vector_flags():
    """True on an x86-64 Linux CPU that lists both ``avx2`` and ``fma`` in /proc/cpuinfo."""
    import platform

    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return {"avx2", "fma"} <= set(line.partition(":")[2].split())
    except OSError:
        pass
    return False


def variants():
    """The builds to try, in order of preference: flag tuples for :func:`compiled.library`.

    Returns
    -------
    tuple of tuple of str
        With OpenMP and the vector flags (where the CPU has them), with OpenMP, serial.
    """
    base = (FLAGS, FLAGS_SERIAL)
    return ((FLAGS + VECTOR_FLAGS,) + base) if _cpu_has_vector_flags() else base


def _failed_marker(source, flags):
    """The cache file that records that this compiler could not build ``flags`` (or None)."""
    cc = compiled.compiler()
    if cc is None:
        return None
    so, _, _ = compiled._paths("kernels", source, cc, None, flags)
    return so.with_name(so.name + ".failed")


def _mark_failed(source, flags):
    marker = _failed_marker(source, flags)
    try:
        if marker is not None:
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.write_text("this compiler could not build the kernels with these flags\n")
    except OSError:
        pass  # an unwritable cache: the build is tried again next time


def _tries(source):
    """:func:`variants` in order of preference, those this compiler failed to build last (a
    compiler without OpenMP: its serial build is loaded, not a failing OpenMP build tried
    in every process; a newly preferred build is built once, even beside a cached one)."""
    order = variants()
    failed = [f for f in order if (m := _failed_marker(source, f)) is not None and m.exists()]
    return [f for f in order if f not in failed] + failed


def cached():
    """True when the compiled library for the current source is in the cache.

    Returns
    -------
    bool
    """
    if _library is not None:
        return True
    source = SOURCE.read_text()
    return any(compiled.is_cached("kernels", source, flags=f) for f in variants())


def would_compile():
    """True when :func:`load` would compile the library now (none loaded, its preferred
    build not cached, a compiler at hand, no failure already met).

    Returns
    -------
    bool
    """
    if _library is not None or _failed is not None or compiled.compiler() is None:
        return False
    source = SOURCE.read_text()
    return not compiled.is_cached("kernels", source, flags=_tries(source)[0])


def require_compiler():
    """Raise :class:`KernelError` when there is no C compiler to build the kernels with
    (and no library is loaded yet): the check before a K-sparse or rigid run starts."""
    if _library is None and not cached() and compiled.compiler() is None:
        import os

        env = os.environ.get("HSIS_CC")
        named = (f" (HSIS_CC={env!r} is not a command found on the PATH)"
                 if env and env.strip().lower() not in ("none", "0", "no", "off") else "")
        raise KernelError(
            "--max-influences and --rigid need a C compiler for their kernels (built once, "
            f"then cached){named}: install gcc (Debian/Ubuntu: apt install gcc) or set "
            "HSIS_CC to a compiler command")


def load():
    """The kernel library (the first time in a process: from the cache, or compiled now).

    Returns
    -------
    ctypes.CDLL

    Raises
    ------
    KernelError
        No C compiler, or the compiler failed with and without OpenMP.
    """
    global _library
    if _library is not None:
        return _library
    source = SOURCE.read_text()
    errors = []
    tries = _tries(source)
    for flags in tries:
        try:
            path, _ = compiled.library("kernels", source, tuple(_SIGNATURES), flags=flags,
                                       loads=_loads)
        except (compiled.CompileError, OSError) as exc:  # OSError: the cache cannot be written
            errors.append(f"{' '.join(flags)}: {exc}")
            if isinstance(exc, compiled.CompileError):
                _mark_failed(source, flags)
            continue
        lib = _open(path)
        if lib is not None:
            _library = lib
            return lib
        errors.append(f"{' '.join(flags)}: {path} does not load")  # pragma: no cover
    raise KernelError("the K-sparse and rigid kernels could not be built: "
                      + "; ".join(errors)
                      + " (set HSIS_CC to a working C compiler, HSIS_CACHE to a writable folder)")


def loaded():
    """The kernel library if this process has loaded it already, else None (never builds).

    Returns
    -------
    ctypes.CDLL or None
    """
    return _library


def available():
    """The kernel library, or None when it cannot be built (no C compiler, or it fails):
    for callers with a numpy fallback. A failure is not retried in this process.

    Returns
    -------
    ctypes.CDLL or None
    """
    global _failed
    if _library is not None:
        return _library
    if _failed is not None:
        return None
    try:
        return load()
    except KernelError as exc:
        _failed = str(exc)
        return None


def threads():
    """The threads the kernels' vertex loops run on (1 without OpenMP).

    Returns
    -------
    int
    """
    return int(load().hsis_threads())
