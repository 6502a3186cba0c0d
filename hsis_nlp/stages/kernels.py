"""The numba kernels of the K-sparse and rigid stages: whether numba's cache holds them, and
loading them.

numba compiles a kernel the first time it runs after an install or a change of its source
(about a minute for all of them) and caches it beside its module; later runs load it.
"""

import numpy as np


def _kernels():
    from . import rigid_handles, support_qp

    return [support_qp.solve_supports, support_qp.screening_scores, support_qp.greedy,
            support_qp.swap, support_qp.exchange, rigid_handles._procrustes_sweeps,
            rigid_handles._max_trace_rotations]


def cached():
    """True when numba's cache holds every kernel for its current source.

    Reads numba's cache index (a private part of numba): False when that
    cannot be read, so that a caller says "compiling" rather than nothing.
    """
    try:
        return all(k._cache._cache_file._load_index() for k in _kernels())
    except Exception:
        return False


def load():
    """Load (the first time: compile) every kernel, on problems of two vertices and poses."""
    from . import rigid_handles, support_qp

    support_qp.warm()
    H, P = 2, 1
    S4 = np.zeros((4, H, 4, H))
    S4[3, :, 3, :] = np.eye(H)
    G3 = np.zeros((3 * P, 4, H))
    rigid_handles._procrustes_sweeps(S4, np.zeros((4, H, 3 * P)), G3,
                                     np.arange(H, dtype=np.int64), 1)
    rigid_handles.nearest_rotations(np.eye(3)[None])
