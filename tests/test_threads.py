"""limited_threads: numpy's and CasADi's BLAS limited inside the block, restored after."""

import pytest
from threadpoolctl import threadpool_info

from hsis_nlp.threads import _casadi_openblas, limited_threads


def _numpy_blas_threads():
    return [d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"]


def test_limited_threads_limits_and_restores_both_libraries():
    lib = _casadi_openblas()
    assert lib is not None, "casadi ships libcasadi-tp-openblas on Linux wheels"
    before_np, before_ca = _numpy_blas_threads(), lib.openblas_get_num_threads()
    with limited_threads(1):
        assert all(n == 1 for n in _numpy_blas_threads())
        assert lib.openblas_get_num_threads() == 1
    assert _numpy_blas_threads() == before_np
    assert lib.openblas_get_num_threads() == before_ca


def test_limited_threads_none_leaves_everything_alone():
    lib = _casadi_openblas()
    before = lib.openblas_get_num_threads()
    with limited_threads(None):
        assert lib.openblas_get_num_threads() == before


def test_compare_limits_casadi_openblas_too():
    # compare() called threadpoolctl directly, which does not see CasADi's OpenBLAS
    from _small_problems import HAND_MADE
    from hsis_nlp.compare import compare

    lib = _casadi_openblas()
    before = lib.openblas_get_num_threads()
    seen = []
    compare([("rb", HAND_MADE["rosenbrock"]())], ["ipopt"], blas_threads=1,
            progress=lambda row: seen.append(lib.openblas_get_num_threads()))
    assert seen == [1]
    assert lib.openblas_get_num_threads() == before


def test_blas_threads_sets_the_count_inside_a_limited_block_and_restores_it():
    import scipy.linalg.lapack  # noqa: F401  (scipy's own BLAS loaded too)

    from hsis_nlp.threads import blas_threads

    import os

    two = min(2, len(os.sched_getaffinity(0)))  # at most one per core it may run on
    with limited_threads(1):
        with blas_threads(2):
            assert all(n == two for n in _numpy_blas_threads())
        assert all(n == 1 for n in _numpy_blas_threads())
        try:
            with blas_threads(2):
                raise KeyboardInterrupt
        except KeyboardInterrupt:
            pass
        assert all(n == 1 for n in _numpy_blas_threads())


def test_pool_threads_stay_one_where_blas_has_threads_of_its_own(monkeypatch):
    from hsis_nlp import threads
    from hsis_nlp.threads import _CORES, limited_threads

    with limited_threads(2):
        assert threads.pool_threads(2) == 1
    with limited_threads(1):
        assert threads.pool_threads(2) == min(2, threads._kernel_threads(), _CORES)
        assert threads.pool_threads(5) == threads.pool_threads(2)  # at most POOL_THREADS
        monkeypatch.setattr(threads, "_kernel_threads", lambda: 1)  # OMP_NUM_THREADS=1
        assert threads.pool_threads(2) == 1
    assert threads.pool_threads(1) == 1


def test_side_by_side_keeps_the_order_and_raises_a_jobs_error():
    from hsis_nlp.threads import side_by_side

    def job(i):
        if i == 3:
            raise ValueError("job 3")
        return i * i

    assert side_by_side(job, [(i,) for i in range(3)], 2) == [0, 1, 4]
    assert side_by_side(job, [(i,) for i in range(3)], 1) == [0, 1, 4]
    with pytest.raises(ValueError, match="job 3"):
        side_by_side(job, [(i,) for i in range(5)], 2)
