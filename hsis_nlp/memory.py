"""Peak memory of a skinning run, estimated before it starts.

The largest arrays of :func:`hsis_nlp.skin` scale with the input: Stage 1
holds two (N, 12P) arrays at its peak (the ring sums and the per-vertex
transformations; the flat's start then needs only a (12P, 12P) or (N, N)
Gram matrix beside the transformations), the input itself is held in a few
forms (the poses, their normalised copy, the stacked (N, 3P) targets and
Stage 1's temporaries of that size), and the MVES, weights and refinement
need O(N H^2) (per-vertex Gram terms in vertex blocks). The
coefficients below were measured (see TUNING.md); the estimate is for a
warning before a run that would not fit, not a bound.
"""

from pathlib import Path

#: resident memory of the imports (casadi, pymeshlab, scipy) and interpreter
BASE_MIB = 140.0
#: (N, 12P) float arrays alive at the peak of Stage 1 (see TUNING.md)
PER_VERTEX_ARRAYS = 2.0
#: (P, N, 3) float copies of the input alive at that peak (see TUNING.md)
INPUT_COPIES = 6.0
#: (N, H, H) float arrays (MVES and weight Gram terms, flat kernels)
GRAM_ARRAYS = 3.0


def estimate_peak_mib(n_vertices, n_poses, n_handles):
    """Estimated peak resident memory of ``skin`` in MiB (float).

    .. math:: M \\approx M_0 + 8 N (a \\cdot 12 P + b \\cdot 3 P + c H^2) / 2^{20}

    Parameters
    ----------
    n_vertices, n_poses, n_handles : int
        N, P and H.
    """
    N, P, H = int(n_vertices), int(n_poses), int(n_handles)
    floats = N * (PER_VERTEX_ARRAYS * 12 * P + INPUT_COPIES * 3 * P + GRAM_ARRAYS * H * H)
    return BASE_MIB + 8.0 * floats / 2 ** 20


def available_mib(meminfo="/proc/meminfo"):
    """Memory the machine can give a new process now (``MemAvailable``), MiB; None if unknown."""
    try:
        for line in Path(meminfo).read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return float(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def memory_warning(n_vertices, n_poses, n_handles, available=None):
    """A warning (str) when the estimate exceeds the memory available, else None.

    Parameters
    ----------
    n_vertices, n_poses, n_handles : int
    available : float, optional
        MiB; default :func:`available_mib`.
    """
    need = estimate_peak_mib(n_vertices, n_poses, n_handles)
    have = available_mib() if available is None else float(available)
    if have is None or need <= have:
        return None
    return (f"memory: this run needs about {need:,.0f} MiB (estimated for N={n_vertices} "
            f"vertices, P={n_poses} poses, H={n_handles}) but {have:,.0f} MiB are available; "
            "it may be killed or swap: close other programs, or skin fewer poses (a subset "
            "of the frames) or a decimated mesh")
