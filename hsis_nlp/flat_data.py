"""The closest flat's vertex data in parts, whose shares of each product run side by side.

What a variable-projection point of the closest flat costs is three
products over the ``N`` vertices (:mod:`hsis_nlp.backends.varpro`): the
linear part of the Gram matrices ``F^T Y^T`` (4H, N), with the compiled
batched solve of each vertex's coordinates, then the ALS normal matrix
``S = K K^T`` and ``K Y`` (4H, 3P). Each is a column block or a sum over
the vertices, so the vertices are split into contiguous parts and each
part's share is computed on its own thread of the package's pool
(:func:`hsis_nlp.threads.side_by_side`: numpy's BLAS and the ctypes kernel
release the GIL; the workers' kernels share the caller's OpenMP threads),
the sums added in part order.

The number of parts depends on the data's size alone (:func:`part_count`),
not on the cores: a solve gives the same result on one thread as on two,
and only its speed depends on the machine. Small data stays in one part:
there the thread hand-offs cost what the parallel products save (TUNING.md).
"""

import numpy as np

from . import threads
from .bilinear import FlatConstants, _compiled_kernels, _gram_coef, _gram_schur_solve, \
    _handles_from_normal, _in_orthonormal_gauge, _kron_rows, _normal_terms, flat_constants

#: the parts of a large enough vertex set (the cores of the machines this is tuned on)
PARTS = 2
#: fewer values of the deformed positions than this per part (vertices x columns, the
#: columns being 3P or the principal coordinates worked on): one part (see TUNING.md)
MIN_PART_ENTRIES = 650_000
#: fewer vertices than this per part: one part
MIN_PART_VERTICES = 500


def part_count(N, columns):
    """The parts :class:`FlatData` splits ``N`` vertices with ``columns`` values each into.

    Parameters
    ----------
    N, columns : int

    Returns
    -------
    int
        :data:`PARTS` when each part gets at least :data:`MIN_PART_ENTRIES`
        values and :data:`MIN_PART_VERTICES` vertices, else 1.
    """
    big = N * columns >= PARTS * MIN_PART_ENTRIES and N >= PARTS * MIN_PART_VERTICES
    return PARTS if big else 1


class FlatData:
    """Homogeneous rest positions and deformed positions of a flat problem, in parts.

    Parameters
    ----------
    vb : (N, 4) float array
    Y : (N, 3P) float array
    constants : FlatConstants, optional
        :func:`~hsis_nlp.bilinear.flat_constants` of ``vb``, ``Y``.
    parts : int, optional
        Default :func:`part_count` of ``Y``'s shape.

    Attributes
    ----------
    vb, Y, cst
        The whole data and its constants.
    parts : list of (vb_j, Y_j, cst_j)
        Contiguous row blocks (views of ``vb`` and ``Y``) and their constants.
    workers : int
        Threads the parts run on (:func:`hsis_nlp.threads.pool_threads`).
    """

    def __init__(self, vb, Y, constants=None, parts=None):
        self.vb, self.Y = vb, Y
        self.cst = flat_constants(vb, Y) if constants is None else constants
        N = vb.shape[0]
        n = part_count(N, Y.shape[1]) if parts is None else max(1, min(int(parts), N))
        if n == 1:
            self.parts = [(vb, Y, self.cst)]
        else:
            cuts = np.linspace(0, N, n + 1).round().astype(int)
            self.parts = [(vb[a:b], Y[a:b], FlatConstants(
                np.ascontiguousarray(self.cst.vbT[:, a:b]),
                np.ascontiguousarray(self.cst.vvT[:, a:b]), self.cst.yy[a:b]))
                for a, b in zip(cuts[:-1], cuts[1:])]
        if len(self.parts) > 1:  # loaded here, not first in a worker (see threads)
            _compiled_kernels()
        self.workers = threads.pool_threads(len(self.parts))

    def _run(self, fn, jobs):
        """``[fn(*job) for job in jobs]`` (one job a part), side by side on the workers."""
        return threads.side_by_side(fn, jobs, self.workers)

    def solve(self, W, ridge):
        """Each part's rows ``[1, z, 1]`` and energies on the flat ``W`` (12P, H).

        :func:`~hsis_nlp.bilinear._gram_schur_solve` of each part, the
        coefficients of the quadratic part computed once.

        Returns
        -------
        rows : list of (H+1, N_j) float arrays
        energies : list of (N_j,) float arrays
        """
        # the quadratic part's coefficients once for every part (the compiled path's input)
        coef = _gram_coef(W) if _compiled_kernels() is not None else None
        out = self._run(_gram_schur_solve, [(W, vb, Y, cst, ridge, coef)
                                            for vb, Y, cst in self.parts])
        return [o[0] for o in out], [o[1] for o in out]

    def flat_solve(self, W, ridge=1e-12):
        """:func:`~hsis_nlp.bilinear._flat_solve` by parts: each part's rows ``[1, z, 1]``
        (H+1, N_j) in the gauge of ``W`` (12P, H), and its energies (N_j,) clipped at 0
        (solved in the orthonormal gauge, :func:`~hsis_nlp.bilinear._in_orthonormal_gauge`).
        """
        return _in_orthonormal_gauge(W, lambda Wg: self.solve(Wg, ridge))

    def handles(self, rows, ridge=1e-12):
        """:func:`~hsis_nlp.bilinear.handles_given_coefficients` of each part's rows
        ``[1, z, ...]`` (H+1, N_j): the least-squares flat ``W`` (12P, H) for them
        (:meth:`normal_terms`, ``S`` ridged by ``ridge`` times its mean diagonal)."""
        return _handles_from_normal(*self.normal_terms(rows), ridge)

    def normal_terms(self, rows):
        r"""``S = sum_i K_i K_i^T`` (4H, 4H) and ``K Y = sum_i K_i y_i^T`` (4H, 3P).

        ``K_i = vbar_i (x) [1; z_i]`` (4H,), each part's sums added in part
        order.

        Parameters
        ----------
        rows : list of (H+1, N_j) float arrays
            Per part, the rows ``[1, z, 1]`` as :meth:`solve` returns them.

        Returns
        -------
        S : (4H, 4H) float array
        KY : (4H, 3P) float array
        """
        sums = self._run(_normal_part, [(cst.vbT, Y, r) for (_, Y, cst), r
                                        in zip(self.parts, rows)])
        S, KY = sums[0]
        for s, ky in sums[1:]:  # each worker's arrays are its own
            S += s
            KY += ky
        return S, KY


def _normal_part(vbT, Y, rows):
    """One part's ``(K K^T, K Y)`` from ``vbT`` (4, N_j), ``Y`` (N_j, 3P) and its rows
    ``[1, z, 1]`` (H+1, N_j)."""
    return _normal_terms(_kron_rows(vbT, rows[:-1]), Y)


def total_energy(energies, tail=0.0):
    """``E = sum_i max(e_i, 0) + tail`` of each part's per-vertex energies (N_j,) (a list),
    the parts added in order."""
    return float(sum(np.maximum(e, 0.0).sum() for e in energies)) + tail
