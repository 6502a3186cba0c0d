"""Issue 10, point 3: Ctrl-C stops every back-end and every command promptly.

Each test runs ``hsis`` in a subprocess on a problem that would take far
longer than the test (iteration limits of 1e8, tolerances of 1e-300), waits
until the back-end's ``solve`` has started (a wrapper prints a line to
stderr), lets it run for a second more (inside the native solver: CasADi's
IPOPT, nlopt's C loop), sends SIGINT and checks: exit code 130, "hsis:
interrupted", within a few seconds, and no output file.
"""

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hsis_nlp.synthetic import make_animation, write_animation

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
#: seconds from SIGINT to the exit allowed here (a loaded 2-core machine); measured < 1 s
GRACE = 5.0

DRIVER = r"""
import importlib, os, sys
import hsis_nlp.backends as B
if os.environ.get("HSIS_TEST_FLAT_PARTS"):  # every flat in two parts, on two pool threads
    import hsis_nlp.flat_data as fd, hsis_nlp.threads as th
    fd.MIN_PART_ENTRIES = fd.MIN_PART_VERTICES = 1
    th.pool_threads = lambda jobs: min(jobs, 2)
for name, mod in B.BACKENDS.items():
    m = importlib.import_module(mod)
    def wrap(*a, _orig=m.solve, _name=name, **k):
        sys.stderr.write(f"SOLVING {_name}\n"); sys.stderr.flush()
        return _orig(*a, **k)
    m.solve = wrap
from hsis_nlp.cli import main
sys.exit(main(sys.argv[1:]))
"""

SLOW_IPOPT = ["--option", "max_iter=100000000", "--option", "tol=1e-300"]
#: IPOPT's own loop (the case CasADi swallowed); the exact Hessian of creature-h5-flat takes
#: 17-24 s of native code to build, where the CLI's watchdog ends the run instead
LBFGS = ["--option", "hessian_approximation=limited-memory"]
SLOW_NLOPT = ["--option", "maxeval=100000000", "--option", "ftol_rel=0", "--option",
              "xtol_rel=0", "--option", "ftol_abs=0"]


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _interrupt(argv, backend, sig=signal.SIGINT, wait=1.0, cwd=None, env=None):
    """Run hsis ``argv``, send ``sig`` ``wait`` s after ``backend`` starts; (code, stderr, delay)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), **(env or {}))
    # a job started in the background of a non-interactive shell (as CI may start the suite)
    # inherits SIGINT ignored, and so would hsis: give it the disposition a terminal gives
    proc = subprocess.Popen([sys.executable, "-c", DRIVER, *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=cwd,
                            preexec_fn=_default_sigint)
    lines = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stderr], daemon=True).start()
    err = []
    deadline = time.monotonic() + 120
    try:
        while True:
            try:
                line = lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                raise AssertionError(f"{backend} never started: {''.join(err)}") from None
            err.append(line)
            if line.strip() == f"SOLVING {backend}":
                break
        time.sleep(wait)
        assert proc.poll() is None, f"hsis ended before the signal: {''.join(err)}"
        t = time.monotonic()
        proc.send_signal(sig)
        code = proc.wait(timeout=60)
        delay = time.monotonic() - t
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    time.sleep(0.1)
    while not lines.empty():
        err.append(lines.get())
    return code, "".join(err), delay


def _assert_interrupted(code, err, delay):
    assert code == 130, err
    assert "hsis: interrupted" in err
    assert delay < GRACE, f"took {delay:.1f} s to stop"
    assert "Traceback" not in err


@pytest.mark.slow
@pytest.mark.parametrize("solver, problem, options", [
    ("ipopt", "creature-h5-flat", SLOW_IPOPT + LBFGS),
    ("nlopt:LD_LBFGS", "creature-h5-flat", SLOW_NLOPT),
    ("alternating", "creature-h5-flat", SLOW_IPOPT),
    ("barrier", "creature-h5-mves", SLOW_IPOPT),
])
def test_sigint_stops_hsis_solve(tmp_path, solver, problem, options):
    out = tmp_path / "result.json"
    code, err, delay = _interrupt(
        ["solve", str(PROBLEMS / f"{problem}.json"), "--solver", solver, *options,
         "--out", str(out)], solver.partition(":")[0])
    _assert_interrupted(code, err, delay)
    assert "NonIpopt_Exception_Thrown" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def animation(tmp_path_factory):
    anim = make_animation(n_handles=5, n_poses=6, shape="creature", seed=2)
    return write_animation(tmp_path_factory.mktemp("anim"), anim)


def _skin_argv(paths, out, *extra):
    return ["skin", str(paths.rest), str(Path(paths.rest).parent / "poses"), "-H", "5",
            "-o", str(out), *extra]


@pytest.mark.slow
def test_sigint_during_ipopt_in_hsis_skin(animation, tmp_path):
    out = tmp_path / "out"
    code, err, delay = _interrupt(
        _skin_argv(animation, out, "--flat-solver", "ipopt", "--flat-option",
                   "max_iter=100000000", "--flat-option", "tol=1e-300"), "ipopt")
    _assert_interrupted(code, err, delay)
    assert not out.exists()


@pytest.fixture(scope="module")
def noisy_animation(tmp_path_factory):
    # varpro stops by itself at the rounding level of E, on the exact animation within
    # 0.2 s: with noise and 8 handles its flat takes about 2 s on this machine
    anim = make_animation(n_handles=8, n_poses=12, shape="creature", seed=2, noise=0.001)
    return write_animation(tmp_path_factory.mktemp("noisy"), anim)


@pytest.mark.slow
@pytest.mark.parametrize("parts", [False, True], ids=["one part", "parts on threads"])
@pytest.mark.parametrize("solver", ["alternating", "varpro"])
def test_sigint_during_the_structured_flat_in_hsis_skin(animation, noisy_animation, tmp_path,
                                                         solver, parts):
    # parts: the flat's vertices split as on long or large animations (hsis_nlp.flat_data),
    # SIGINT arriving while the main thread waits on the pool's workers
    out = tmp_path / "out"
    paths, wait = (animation, 1.0) if solver == "alternating" else (noisy_animation, 0.5)
    code, err, delay = _interrupt(
        _skin_argv(paths, out, "-H", "8" if solver == "varpro" else "5", "--flat-solver", solver,
                   "--flat-option", "max_iter=100000000", "--flat-option", "tol=0",
                   "--flat-option", "max_time=1e9"), solver, wait=wait,
        env={"HSIS_TEST_FLAT_PARTS": "1"} if parts else None)
    _assert_interrupted(code, err, delay)
    assert not out.exists()


@pytest.mark.slow
def test_sigterm_during_hsis_skin_writes_nothing(animation, tmp_path):
    out = tmp_path / "out"
    code, err, delay = _interrupt(
        _skin_argv(animation, out, "--flat-solver", "ipopt", "--flat-option",
                   "max_iter=100000000", "--flat-option", "tol=1e-300"), "ipopt",
        sig=signal.SIGTERM)
    assert code == -signal.SIGTERM and delay < GRACE
    assert not out.exists()


@pytest.mark.slow
def test_sigint_during_hsis_compare(tmp_path):
    out = tmp_path / "cmp"
    code, err, delay = _interrupt(
        ["compare", str(PROBLEMS / "creature-h5-flat.json"), "--solvers",
         "ipopt[max_iter=100000000;tol=1e-300;hessian_approximation=limited-memory],"
         "nlopt:LD_LBFGS", "--out", str(out)], "ipopt")
    _assert_interrupted(code, err, delay)
    assert "nlopt" not in err.split("SOLVING ipopt")[1]  # no later solve started
    assert not out.exists()


@pytest.mark.slow
def test_sigint_during_an_exact_hessian_build_that_was_announced(tmp_path):
    # the user's own exact Hessian on a flat whose build is slow (creature-h5-flat: about
    # 10 s of native CasADi code before IPOPT starts): a warning first, and Ctrl-C still
    # stops it at once
    out = tmp_path / "result.json"
    code, err, delay = _interrupt(
        ["solve", str(PROBLEMS / "creature-h5-flat.json"), "--solver", "ipopt", "--option",
         "hessian_approximation=exact", "--out", str(out)], "ipopt")
    _assert_interrupted(code, err, delay)
    assert "hsis: warning: closest flat: building CasADi's exact Hessian" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []
