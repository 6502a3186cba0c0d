"""Progress lines: one per stage, plain when not a terminal, warnings standing out."""

import io

from hsis_nlp import skin
from hsis_nlp.progress import Progress
from hsis_nlp.synthetic import make_animation


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_plain_progress_of_a_skin_run_reads_as_progress():
    anim = make_animation(n_handles=3, n_poses=4, shape="tube", resolution=8, seed=1)
    out = io.StringIO()
    skin(anim, handles=3, progress=Progress(out, interval=0.0))
    text = out.getvalue()
    lines = text.splitlines()
    # every stage ends with one line: its name and its time
    for stage in ("per vertex", "closest flat", "mves", "weights", "refine"):
        assert any(ln.startswith(f"{stage:<13}") and " s  " in ln for ln in lines), stage
    # normal operation is not worded as a failure
    assert "iteration_limit" not in text and "(loose)" not in text
    # a warm-up number says it is the subsample's, a full one that it is all vertices'
    assert "on all vertices" in text


def test_live_progress_updates_one_line_and_warnings_stand_out():
    out = _Tty()
    p = Progress(out)
    assert p.live
    p.start("closest_flat")
    for k in range(1, 11):
        p.count("closest flat", k, 10, f"E_RMS ~ {1.0 / k:.4f} on all vertices")
    p.warn("closest flat", "something to know")
    p.finish("closest_flat", 1.25)
    text = out.getvalue()
    assert "\r" in text  # updated in place
    assert "\033[1;33mwarning:\033[0m something to know" in text
    assert "closest flat      1.2 s  E_RMS ~ 0.1000 on all vertices" in text
    quiet = io.StringIO()
    p = Progress(quiet, live=False, interval=3600)
    for k in range(1, 11):
        p.count("refine", k, 10, "x")
    assert len(quiet.getvalue().splitlines()) == 2  # the first and the last, not ten
