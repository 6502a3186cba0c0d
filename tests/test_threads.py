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


def test_side_by_side_keeps_the_order_and_runs_the_jobs_at_once():
    import threading

    from hsis_nlp.threads import side_by_side

    both = threading.Barrier(2, timeout=10)  # passes only when two jobs run at the same time

    def job(i):
        if i < 2:
            both.wait()
        return i * i, threading.current_thread().name

    out = side_by_side(job, [(i,) for i in range(6)], 2)
    assert [r for r, _ in out] == [0, 1, 4, 9, 16, 25]
    assert all(name.startswith("hsis") for _, name in out)
    assert side_by_side(lambda i: i + 1, [(i,) for i in range(3)], 1) == [1, 2, 3]


def test_side_by_side_starts_no_job_after_an_error_and_nests_serially():
    import threading
    import time

    from hsis_nlp.threads import side_by_side

    ran = []

    def job(i):
        if i == 0:
            raise ValueError("job 0")
        time.sleep(0.02)
        ran.append(i)

    with pytest.raises(ValueError, match="job 0"):
        side_by_side(job, [(i,) for i in range(50)], 2)
    time.sleep(0.2)
    assert len(ran) <= 2  # the other worker's job, and not the 48 after it

    # inside a pool job another side_by_side runs in that thread (no deadlock on the pool)
    def outer(i):
        return side_by_side(lambda j: threading.current_thread().name, [(0,), (1,)], 2)

    names = []
    t = threading.Thread(target=lambda: names.extend(side_by_side(outer, [(0,), (1,)], 2)),
                         daemon=True)
    t.start()
    t.join(timeout=30)
    assert not t.is_alive(), "a nested side_by_side deadlocked the pool"
    assert len(names) == 2 and all(len(set(n)) == 1 and n[0].startswith("hsis") for n in names)


def test_ctrl_c_while_side_by_side_waits_starts_no_further_job():
    import signal
    import threading
    import time

    from hsis_nlp.threads import side_by_side

    started = []

    def job(i):
        started.append(i)
        if i == 0:  # Ctrl-C reaches the caller, waiting on the pool
            signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
        time.sleep(0.02)

    with pytest.raises(KeyboardInterrupt):
        side_by_side(job, [(i,) for i in range(200)], 2)
    at_raise = len(started)  # the jobs started before the caller saw the Ctrl-C
    time.sleep(0.3)
    # none starts once side_by_side has raised; on a loaded machine the caller may see
    # the signal a few jobs late, but long before the 2 s the jobs would take
    assert len(started) == at_raise < 200
