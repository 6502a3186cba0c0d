"""K-sparse weights: the batched support QP, support choice, the CasADi problem."""

import itertools
from pathlib import Path

import numpy as np
import pytest

from hsis_nlp.backends import solve
from hsis_nlp.errors import ProblemError
from hsis_nlp.stages.per_vertex import homogeneous, stacked_positions
from hsis_nlp.stages.sparse_weights import (
    _kernel_inputs,
    drop_one, exchange_supports, greedy_supports, handle_gram, removal_scores,
    solve_on_support, sparse_weights, sparse_weights_problem, support_weights, swap_supports)


def _random_rig(N=40, P=3, H=6, seed=0):
    rng = np.random.default_rng(seed)
    rest = rng.normal(size=(N, 3))
    X = np.tile(np.eye(3, 4).reshape(-1), P)[:, None] + 0.3 * rng.normal(size=(12 * P, H))
    vb = homogeneous(rest)
    w = rng.dirichlet(np.ones(H) * 0.5, size=N)
    G = np.einsum("nc,rch->nrh", vb, X.reshape(3 * P, 4, H))
    Y = np.einsum("nrh,nh->nr", G, w) + 0.05 * rng.normal(size=(N, 3 * P))
    poses = Y.reshape(N, P, 3).transpose(1, 0, 2)
    return rest, poses, X, vb, Y


def _brute_force(Qi, qi, ci, S):
    """Exact simplex QP on support S by enumerating every face."""
    best = np.inf
    for r in range(1, len(S) + 1):
        for F in itertools.combinations(S, r):
            F = list(F)
            k = len(F)
            K = np.zeros((k + 1, k + 1))
            K[:k, :k] = Qi[np.ix_(F, F)]
            K[:k, k] = K[k, :k] = 1
            sol = np.linalg.lstsq(K, np.r_[qi[F], 1.0], rcond=None)[0][:k]
            if (sol >= -1e-12).all():
                w = np.zeros(len(qi))
                w[F] = sol
                best = min(best, w @ Qi @ w - 2 * qi @ w + ci)
    return best


def test_support_qp_is_exact_and_k_sparse():
    rest, poses, X, vb, Y = _random_rig()
    Q, q, c = handle_gram(X, vb, Y)
    rng = np.random.default_rng(1)
    S = np.array([rng.choice(6, 3, replace=False) for _ in range(40)])
    sw = solve_on_support(Q, q, c, S)
    assert (sw.weights >= 0).all()
    np.testing.assert_allclose(sw.weights.sum(axis=1), 1.0, atol=1e-12)
    assert ((sw.weights > 0).sum(axis=1) <= 3).all()
    mask = np.zeros((40, 6), bool)
    np.put_along_axis(mask, S, True, axis=1)
    assert (sw.weights[~mask] == 0).all()
    for i in range(40):
        assert sw.energy[i] == pytest.approx(_brute_force(Q[i], q[i], c[i], S[i]), rel=1e-9,
                                             abs=1e-12)


def test_support_qp_handles_singular_supports_warm_starts_and_one_handle():
    rest, poses, X, vb, Y = _random_rig(N=30, H=9, seed=7)
    X = X.copy()
    X[:, 8] = X[:, 7]  # two identical handles: Q_SS singular on supports holding both
    Q, q, c = handle_gram(X, vb, Y)
    rng = np.random.default_rng(8)
    S = np.array([np.r_[7, 8, rng.choice(7, 4, replace=False)] for _ in range(30)])
    w0 = rng.normal(size=(30, 9))  # off the simplex: projected
    sw = solve_on_support(Q, q, c, S, w0=w0)
    assert np.isfinite(sw.energy).all() and (sw.weights >= 0).all()
    np.testing.assert_allclose(sw.weights.sum(axis=1), 1.0, atol=1e-12)
    for i in range(30):
        assert sw.energy[i] == pytest.approx(_brute_force(Q[i], q[i], c[i], S[i]), rel=1e-8,
                                             abs=1e-10)
    one = solve_on_support(Q, q, c, S[:, :1])
    np.testing.assert_array_equal(one.weights[np.arange(30), S[:, 0]], 1.0)
    np.testing.assert_allclose(one.energy, Q[np.arange(30), S[:, 0], S[:, 0]]
                               - 2 * q[np.arange(30), S[:, 0]] + c, rtol=1e-12)


def test_greedy_and_swaps_never_lose_and_find_good_supports():
    rest, poses, X, vb, Y = _random_rig(seed=2)
    Q, q, c = handle_gram(X, vb, Y)
    g = greedy_supports(Q, q, c, 2)
    assert g.support.shape == (40, 2)
    sw = swap_supports(Q, q, c, g)
    assert (sw.energy <= g.energy + 1e-12).all()
    # the best support of size 2 by exhaustive search: greedy + swaps reach it on most vertices
    best = np.array([min(_brute_force(Q[i], q[i], c[i], list(S))
                         for S in itertools.combinations(range(6), 2)) for i in range(40)])
    assert (sw.energy >= best - 1e-9).all()
    assert np.mean(sw.energy <= best * (1 + 1e-9) + 1e-12) >= 0.8
    # the chosen supports are much better than the largest dense weights
    dense = solve_on_support(Q, q, c, np.tile(np.arange(6), (40, 1)))
    top = np.argsort(-dense.weights, axis=1)[:, :2]
    assert sw.energy.sum() < solve_on_support(Q, q, c, top).energy.sum()


def test_exchange_takes_the_best_one_for_one_exchange_when_every_candidate_is_solved():
    rest, poses, X, vb, Y = _random_rig(N=60, H=7, seed=6)
    Q, q, c = handle_gram(X, vb, Y)
    N, H, K = 60, 7, 3
    cur = solve_on_support(Q, q, c, np.tile(np.arange(K), (N, 1)))
    # every exchange of a member for a non-member, solved on its own
    best = cur.energy.copy()
    for r in range(K):
        for h in range(K, H):
            S = np.tile(np.arange(K), (N, 1))
            S[:, r] = h
            best = np.minimum(best, solve_on_support(Q, q, c, S).energy)
    full = exchange_supports(Q, q, c, cur, n_exact=H - K + 1)
    np.testing.assert_allclose(full.energy, best, rtol=1e-9, atol=1e-12)
    assert (best < cur.energy - 1e-9).any()  # the exchanges do help here
    # screened (one candidate per leaving member): never worse than the current support
    one = exchange_supports(Q, q, c, cur, n_exact=1)
    assert (one.energy <= cur.energy + 1e-12).all() and (one.energy >= best - 1e-9).all()
    assert ((one.weights > 0).sum(axis=1) <= K).all()
    for i in range(N):  # the weights are the support's QP solution
        assert len(set(one.support[i])) == K
        np.testing.assert_allclose(one.energy[i], _brute_force(Q[i], q[i], c[i],
                                                               list(one.support[i])),
                                   rtol=1e-9, atol=1e-12)
    via = sparse_weights(Q, q, c, K, current=cur, greedy=False, exchange=True)
    assert (via.energy <= one.energy + 1e-12).all()


def test_sparse_weights_keeps_the_current_support_where_it_is_better():
    rest, poses, X, vb, Y = _random_rig(seed=3)
    Q, q, c = handle_gram(X, vb, Y)
    cur = solve_on_support(Q, q, c, np.tile(np.arange(3), (40, 1)))
    new = sparse_weights(Q, q, c, 3, current=cur, greedy=True, swaps=1)
    assert (new.energy <= cur.energy + 1e-12).all()
    assert ((new.weights > 0).sum(axis=1) <= 3).all()
    with pytest.raises(ProblemError, match="current support"):
        sparse_weights(Q, q, c, 2, current=cur)


def test_removal_scores_bound_the_gain_of_adding_a_handle():
    rest, poses, X, vb, Y = _random_rig(seed=4)
    Q, q, c = handle_gram(X, vb, Y)
    S = np.tile([0, 1], (40, 1))
    cur = solve_on_support(Q, q, c, S)
    score = removal_scores(Q, q, cur.weights)
    for j in range(2, 6):
        gain = cur.energy - solve_on_support(Q, q, c, np.c_[S, np.full(40, j)]).energy
        assert (score[:, j] <= gain + 1e-9).all()
        assert (score[:, j] >= 0).all()


def test_drop_one_removes_the_cheapest_member():
    rest, poses, X, vb, Y = _random_rig(seed=5)
    Q, q, c = handle_gram(X, vb, Y)
    cur = solve_on_support(Q, q, c, np.tile(np.arange(4), (40, 1)))
    d = drop_one(Q, q, c, cur)
    assert d.support.shape == (40, 3)
    for a in range(4):
        rest_of = np.tile(np.delete(np.arange(4), a), (40, 1))
        assert (d.energy <= solve_on_support(Q, q, c, rest_of).energy + 1e-12).all()


@pytest.mark.parametrize("solver", ["ipopt", "nlopt:LD_SLSQP"])
def test_problem_agrees_with_the_batched_solver(solver):
    rest, poses, X, vb, Y = _random_rig(N=25, seed=6)
    Q, q, c = handle_gram(X, vb, stacked_positions(poses))
    g = swap_supports(Q, q, c, greedy_supports(Q, q, c, 3))
    prob = sparse_weights_problem(rest, poses, X, g.support)
    res = solve(prob, solver, {"tol": 1e-12} if solver == "ipopt" else {"ftol_rel": 1e-14})
    assert res.constraint_violation < 1e-8
    assert res.objective == pytest.approx(g.energy.sum(), rel=1e-6)
    u = prob.blocks["weights"].take(res.x).T
    np.testing.assert_allclose(support_weights(g.support, u, 6), g.weights, atol=1e-4)


def test_problem_refuses_bad_supports():
    rest, poses, X, vb, Y = _random_rig(N=10)
    with pytest.raises(ProblemError, match="repeats"):
        sparse_weights_problem(rest, poses, X, np.tile([0, 0], (10, 1)))
    with pytest.raises(ProblemError, match="0..5"):
        sparse_weights_problem(rest, poses, X, np.tile([0, 7], (10, 1)))
    with pytest.raises(ProblemError, match="int array"):
        sparse_weights_problem(rest, poses, X, np.zeros((10, 2)))


def test_the_kernels_refuse_arrays_they_cannot_write_in_place():
    from hsis_nlp.stages import support_qp

    rest, poses, X, vb, Y = _random_rig(N=50, P=2, H=5, seed=3)
    Q, q, c = handle_gram(X, vb, Y)
    QT, qT, c = _kernel_inputs(Q, q, c)
    S, U, E = support_qp.greedy(QT, qT, c, 2, 2)
    with pytest.raises(TypeError, match="S: expected a writeable C-contiguous int64"):
        support_qp.swap(QT, qT, c, S.astype(np.int32), U, E, 2)
    with pytest.raises(TypeError, match="U: expected"):
        support_qp.exchange(QT, qT, c, S, np.asfortranarray(np.tile(U, 2))[:, :2], E, 2)
    with pytest.raises(ValueError, match="K must be in 1..5"):
        support_qp.greedy(QT, qT, c, 6, 2)


def test_without_a_compiler_a_shippable_run_is_refused_before_it_starts(monkeypatch, tmp_path):
    from hsis_nlp import skin
    from hsis_nlp.errors import KernelError
    from hsis_nlp.stages import kernels

    monkeypatch.setenv("HSIS_CACHE", str(tmp_path))  # an empty cache: nothing to load
    monkeypatch.setenv("HSIS_CC", "none")
    monkeypatch.setattr(kernels, "_library", None)
    rest, poses, X, vb, Y = _random_rig(N=50, P=2, H=5, seed=3)
    faces = np.array([[0, 1, 2]])
    for options in ({"max_influences": 4}, {"rigid": True}):
        with pytest.raises(KernelError, match="need a C compiler.*apt install gcc.*HSIS_CC"):
            skin(rest, faces, poses, handles=3, progress=lambda *a: pytest.fail("work began"),
                 **options)
    monkeypatch.setenv("HSIS_CC", "no-such-cc-here")
    with pytest.raises(KernelError, match="HSIS_CC='no-such-cc-here' is not a command"):
        kernels.require_compiler()
    monkeypatch.setenv("HSIS_CC", "none")
    with pytest.raises(KernelError, match="could not be built"):
        kernels.load()
    monkeypatch.setattr(kernels, "_failed", None)
    assert kernels.available() is None and kernels._failed  # not tried again
    assert not kernels.would_compile()
    # the dense pipeline runs on: its flat solves fall back to numpy
    rig, report = skin(rest, faces, poses, handles=3, refine=False)
    assert np.isfinite(report["e_rms"])
    assert not list(tmp_path.rglob("*.so"))


def test_a_corrupt_cached_kernel_library_is_built_again(monkeypatch, tmp_path):
    import json

    from hsis_nlp import compiled
    from hsis_nlp.output import file_sha256
    from hsis_nlp.stages import kernels, support_qp

    monkeypatch.setenv("HSIS_CACHE", str(tmp_path))
    monkeypatch.setattr(kernels, "_library", None)
    assert not kernels.cached()
    # a library that passes its checksum but does not load (never loaded in this process)
    so, record, _ = compiled._paths("kernels", kernels.SOURCE.read_text(), compiled.compiler(),
                                    None, kernels.variants()[0])
    so.parent.mkdir(parents=True)
    so.write_bytes(b"not a library")
    record.write_text(json.dumps({"sha256": file_sha256(so)}))
    assert kernels.cached()  # a file check: it is there
    rest, poses, X, vb, Y = _random_rig(N=50, P=2, H=5, seed=3)
    QT, qT, c = _kernel_inputs(*handle_gram(X, vb, Y))
    S, U, E = support_qp.greedy(QT, qT, c, 5, 5)  # built again, then run
    assert so.read_bytes() != b"not a library"
    assert kernels.threads() >= 1
    np.testing.assert_allclose(U.sum(axis=1), 1.0)


def test_a_compile_is_said_before_it_starts_and_a_cached_load_is_not(monkeypatch):
    import io

    from hsis_nlp import pipeline
    from hsis_nlp.progress import Progress
    from hsis_nlp.stages import kernels

    kernels.load()
    assert kernels.cached() and not kernels.would_compile()
    out = io.StringIO()  # not a terminal: plain lines, a message held until the next one
    log = pipeline.StageLog(Progress(out, interval=0.0))
    written = []
    monkeypatch.setattr(kernels, "load", lambda: written.append(out.getvalue()))
    pipeline._load_kernels(log)
    assert "compiling" not in written[-1]
    monkeypatch.setattr(kernels, "would_compile", lambda: True)
    pipeline._load_kernels(log)
    # on the screen before the (long) compile starts, not with the next line after it
    assert "compiling the C kernels" in written[-1]


def test_stage4_weights_in_c_match_the_batched_numpy_solver(monkeypatch):
    from hsis_nlp.stages import kernels
    from hsis_nlp.stages.weights import solve_weights_gram

    def both(Q, q, **kw):
        compiled = solve_weights_gram(Q, q, **kw)
        with monkeypatch.context() as m:
            m.setattr(kernels, "available", lambda: None)
            plain = solve_weights_gram(Q, q, **kw)
        return compiled, plain

    assert kernels.available() is not None
    rng = np.random.default_rng(11)
    for N, H in ((1, 1), (7, 2), (300, 6), (203, 17)):  # 203: a last block of 3 vertices
        G = rng.standard_normal((N, 9, H))
        if H > 2:
            G[: N // 3, :, 1] = G[: N // 3, :, 0]  # singular Q_i
        y = rng.standard_normal((N, 9)) * 2.0
        Q, q = np.einsum("nrh,nrk->nhk", G, G), np.einsum("nrh,nr->nh", G, y)
        for start in (None, rng.dirichlet(np.ones(H), N), rng.standard_normal((N, H))):
            (wc, sc, dc), (wn, sn, dn) = both(Q, q, w0=start)
            assert dc.all() and dn.all()
            # the same errors; the same weights where Q_i is regular (the singular ones
            # split the weight of two equal handles by round-off)
            ec = np.einsum("nh,nhk,nk->n", wc, Q, wc) - 2 * np.einsum("nh,nh->n", q, wc)
            en = np.einsum("nh,nhk,nk->n", wn, Q, wn) - 2 * np.einsum("nh,nh->n", q, wn)
            np.testing.assert_allclose(ec, en, rtol=1e-10, atol=1e-10)
            regular = slice(N // 3, None) if H > 2 else slice(None)
            np.testing.assert_allclose(wc[regular], wn[regular], atol=1e-9)
            assert abs(sc - sn) <= 1  # the same sweeps, but for a tie broken by round-off
    # a sweep limit: the vertices it stops are not converged, on both paths alike
    G = rng.standard_normal((100, 12, 10))
    y = rng.standard_normal((100, 12))
    Q, q = np.einsum("nrh,nrk->nhk", G, G), np.einsum("nrh,nr->nh", G, y)
    (wc, sc, dc), (wn, sn, dn) = both(Q, q, max_sweeps=2)
    assert sc == sn == 2 and not dc.all()
    np.testing.assert_array_equal(dc, dn)
    np.testing.assert_allclose(wc, wn, atol=1e-9)
    np.testing.assert_allclose(wc.sum(axis=1), 1.0)


_NON_FINITE_PROBE = """
import numpy as np
from hsis_nlp.stages import support_qp
rng = np.random.default_rng(0)
N, H, K = 40, 8, 4
A = rng.standard_normal((N, 17, H))
QT = np.ascontiguousarray(np.einsum("nph,npg->hgn", A, A))
y = rng.standard_normal((N, 17))
qT = np.ascontiguousarray(np.einsum("nph,np->hn", A, y))
c = (y * y).sum(axis=1)
QT[:, :, 5] = np.nan  # one vertex's normal equations
qT[:, 6] = np.inf  # another's
c[7] = np.nan
S, U, E = support_qp.greedy(QT, qT, c, K, 2)
assert ((S >= 0) & (S < H)).all(), S[5:8]
assert all(len(set(s)) == K for s in S.tolist()), S[5:8]
support_qp.swap(QT, qT, c, S, U, E, 2)
support_qp.exchange(QT, qT, c, S, U, E, 1)
assert ((S >= 0) & (S < H)).all(), S[5:8]
print("ok")
"""


def test_non_finite_normal_equations_leave_valid_supports_and_the_heap_intact():
    # a vertex whose QPs are all NaN used to leave handle -1 in its support (and the C
    # kernel wrote before its work array): run in a child, so that a crash is a failure
    import subprocess
    import sys

    from pathlib import Path

    # from the repository root, so that the child imports this tree whether or not it is
    # installed (a full local run without the package installed failed to import it)
    out = subprocess.run([sys.executable, "-c", _NON_FINITE_PROBE], capture_output=True,
                         text=True, timeout=300, cwd=Path(__file__).resolve().parent.parent)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_the_kernels_refuse_n_exact_below_one():
    from hsis_nlp.stages import support_qp

    rest, poses, X, vb, Y = _random_rig(N=50, P=2, H=5, seed=3)
    QT, qT, c = _kernel_inputs(*handle_gram(X, vb, Y))
    with pytest.raises(ValueError, match="n_exact must be at least 1"):
        support_qp.greedy(QT, qT, c, 3, 0)
    S, U, E = support_qp.greedy(QT, qT, c, 3, 1)
    for move in (support_qp.swap, support_qp.exchange):
        with pytest.raises(ValueError, match="n_exact must be at least 1"):
            move(QT, qT, c, S, U, E, 0)


def test_the_kernels_refuse_shapes_they_would_misread():
    # the C kernels take H and N from the arrays and index by them: a subset of the
    # vertices' supports with every vertex's QT, or Q batch-first, gave errors of inf
    from hsis_nlp.stages import support_qp

    rest, poses, X, vb, Y = _random_rig(N=30, P=2, H=6, seed=4)
    Q, q, c = handle_gram(X, vb, Y)
    QT, qT, c = _kernel_inputs(Q, q, c)
    S, U, E = support_qp.greedy(QT, qT, c, 3, 2)
    with pytest.raises(ValueError, match=r"expected S of shape \(30, 1, 3\)"):
        support_qp.solve_supports(QT, qT, c, S[:10, None], np.ascontiguousarray(U[:10, None]))
    with pytest.raises(ValueError, match="batch-last"):
        support_qp.greedy(np.ascontiguousarray(Q), qT, c, 3, 2)
    with pytest.raises(ValueError, match="expected c of shape"):
        support_qp.greedy(QT, qT, c[:-1], 3, 2)
    with pytest.raises(ValueError, match="expected U of shape"):
        support_qp.solve_supports(QT, qT, c, S[:, None], np.ones((30, 1, 2)))
    with pytest.raises(ValueError, match="expected U of shape"):
        support_qp.screening_scores(QT, qT, S, U[:, :2])
    with pytest.raises(ValueError, match="outside 0..5"):
        support_qp.swap(QT, qT, c, np.where(S == S[0, 0], 6, S), U, E, 2)
    with pytest.raises(ValueError, match="expected E of shape"):
        support_qp.exchange(QT, qT, c, S, U, E[:-1].copy(), 1)


def test_a_compiler_without_openmp_builds_once_and_then_loads_its_serial_build(
        monkeypatch, tmp_path):
    import os
    import shutil

    from hsis_nlp.stages import kernels

    log = tmp_path / "calls.log"
    cc = tmp_path / "cc-without-openmp"
    cc.write_text(f"#!/bin/sh\necho \"$*\" >> {log}\n"
                  "for a in \"$@\"; do [ \"$a\" = -fopenmp ] && exit 1; done\n"
                  f"exec {shutil.which('gcc') or shutil.which('cc')} \"$@\"\n")
    os.chmod(cc, 0o755)
    monkeypatch.setenv("HSIS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("HSIS_CC", str(cc))
    monkeypatch.setattr(kernels, "_library", None)
    kernels.load()
    assert kernels.threads() == 1
    # each -fopenmp build failed (with the vector flags too, where the CPU has them), then
    # the serial one was built
    runs = len(kernels.variants())
    assert len(log.read_text().splitlines()) == runs
    monkeypatch.setattr(kernels, "_library", None)  # as a new process
    assert not kernels.would_compile()
    kernels.load()
    assert len(log.read_text().splitlines()) == runs  # no compiler run: the cached serial build


def test_a_failing_compiler_stops_a_shippable_run_at_the_flat_stage(monkeypatch, tmp_path):
    from hsis_nlp import skin
    from hsis_nlp.errors import KernelError
    from hsis_nlp.stages import kernels

    monkeypatch.setenv("HSIS_CACHE", str(tmp_path))
    monkeypatch.setenv("HSIS_CC", "false")  # a compiler that is there and fails
    monkeypatch.setattr(kernels, "_library", None)
    monkeypatch.setattr(kernels, "_failed", None)
    rest, poses, X, vb, Y = _random_rig(N=50, P=2, H=5, seed=3)
    faces = np.array([[0, 1, 2]])
    stages = []
    with pytest.raises(KernelError, match="could not be built.*false failed"):
        skin(rest, faces, poses, handles=3, max_influences=2,
             progress=lambda stage, *a: stages.append(stage))
    assert stages[-1] == "closest flat" and "mves" not in stages  # not after the dense rig
    said = []
    skin(rest, faces, poses, handles=3, refine=False,
         progress=lambda stage, *a: said.append((stage, *a)))
    assert any(s == "closest flat" and "numpy in place of the C kernels" in str(a)
               for s, *a in said)


def test_a_cache_that_cannot_be_written_leaves_the_dense_run_to_numpy(monkeypatch, tmp_path):
    from hsis_nlp import skin
    from hsis_nlp.errors import KernelError
    from hsis_nlp.stages import kernels

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("HSIS_CACHE", str(blocker / "cache"))  # mkdir: NotADirectoryError
    monkeypatch.setattr(kernels, "_library", None)
    monkeypatch.setattr(kernels, "_failed", None)
    rest, poses, X, vb, Y = _random_rig(N=50, P=2, H=5, seed=3)
    faces = np.array([[0, 1, 2]])
    rig, report = skin(rest, faces, poses, handles=3, refine=False)
    assert np.isfinite(report["e_rms"])
    with pytest.raises(KernelError, match="could not be built.*Not a directory"):
        skin(rest, faces, poses, handles=3, max_influences=2)


def test_the_vector_build_is_tried_first_only_where_the_cpu_has_it(monkeypatch):
    from hsis_nlp.stages import kernels

    monkeypatch.setattr(kernels, "_cpu_has_vector_flags", lambda: True)
    v = kernels.variants()
    assert v[0] == kernels.FLAGS + kernels.VECTOR_FLAGS and v[1:] == (kernels.FLAGS,
                                                                       kernels.FLAGS_SERIAL)
    monkeypatch.setattr(kernels, "_cpu_has_vector_flags", lambda: False)
    assert kernels.variants() == (kernels.FLAGS, kernels.FLAGS_SERIAL)
    # this machine's answer agrees with what its CPU lists
    monkeypatch.undo()
    flags = open("/proc/cpuinfo").read() if Path("/proc/cpuinfo").exists() else ""
    assert kernels._cpu_has_vector_flags() == (" avx2" in flags and " fma" in flags)


def test_a_newly_preferred_build_is_built_beside_a_cached_plain_one(monkeypatch, tmp_path):
    # an install from before the vector build: its plain OpenMP build in the cache
    from hsis_nlp import compiled
    from hsis_nlp.stages import kernels

    monkeypatch.setenv("HSIS_CACHE", str(tmp_path))
    monkeypatch.setattr(kernels, "_library", None)
    monkeypatch.setattr(kernels, "_cpu_has_vector_flags", lambda: False)
    kernels.load()
    source = kernels.SOURCE.read_text()
    assert compiled.is_cached("kernels", source, flags=kernels.FLAGS)
    monkeypatch.setattr(kernels, "_library", None)  # as a new process on a CPU with AVX2
    monkeypatch.setattr(kernels, "_cpu_has_vector_flags", lambda: True)
    vector = kernels.FLAGS + kernels.VECTOR_FLAGS
    assert kernels.would_compile()  # said before the compile starts
    kernels.load()
    assert compiled.is_cached("kernels", source, flags=vector)
    monkeypatch.setattr(kernels, "_library", None)
    assert not kernels.would_compile()

