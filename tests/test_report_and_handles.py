"""The report's readable summary, and the automatic handle count (handles="auto")."""

import json
import re

import pytest

from hsis_nlp import HsisError, skin
from hsis_nlp.cli import main
from hsis_nlp.pipeline import UNIT
from hsis_nlp.synthetic import make_animation, write_animation

FAST = dict(refine=False, flat_options={"max_iter": 200})


@pytest.fixture(scope="module")
def anim():
    return make_animation(n_handles=4, n_poses=5, shape="tube", resolution=8, seed=5)


def test_summary_comes_first_and_agrees_with_what_was_printed(anim):
    said = []
    rig, rep = skin(anim, handles=4, progress=lambda s, m: said.append((s, m)), **FAST)
    assert next(iter(rep)) == "summary"
    s = rep["summary"]
    assert s["unit"] == UNIT and s["e_rms"] == rep["e_rms"] and s["handles"] == 4
    assert s["handle_kind"] == "affine" and s["influences"] == rep["weights_per_vertex"]
    assert set(s["seconds"]) == set(rep["stages"]) | {"total"}
    # each figure is rounded to 1 ms, so their sum may pass the rounded total by 0.5 ms each
    stages = [v for k, v in s["seconds"].items() if k != "total"]
    assert sum(stages) <= s["seconds"]["total"] + 5e-4 * len(s["seconds"])
    assert f"E_RMS {rep['e_rms']:.4f}" in s["result"]
    # solver internals are under their stage
    assert "max_time" in rep["stages"]["closest_flat"]["solver_options"]
    assert "mu_strategy" in rep["stages"]["mves"]["solver_options"]["ipopt"]
    assert rep["options"]["flat_options"] == {"max_iter": 200}  # the user's, not the merged
    # the log volume printed last is the report's
    rounds = [m for st, m in said if st == "mves" and "log volume" in m]
    printed = float(re.search(r"log volume (-?[\d.]+)", rounds[-1]).group(1))
    assert printed == pytest.approx(rep["stages"]["mves"]["log_volume"], abs=1e-4)


def test_auto_handles_picks_the_smallest_h_whose_flat_reaches_the_target(anim):
    target = 0.05  # the ground truth has 4 handles: 3 cannot reach it, 4 can
    rig, rep = skin(anim, handles="auto", target_e_rms=target, **FAST)
    auto = rep["auto_handles"]
    tried = {int(h): e for h, e in auto["flat_e_rms"].items()}
    H = auto["chosen"]
    assert H == rig.n_handles == rep["n_handles"] == 4
    assert tried[H] <= target and tried[H - 1] > target
    assert all(e > target for h, e in tried.items() if h < H)
    assert rep["e_rms"] <= target
    assert "choosing H" in rep["summary"]["seconds"] and "H=4" in rep["summary"]["handles_chosen"]


def test_auto_handles_errors(anim, tmp_path, capsys):
    with pytest.raises(HsisError, match="target"):
        skin(anim, handles="auto")
    with pytest.raises(HsisError, match="only with handles='auto'"):
        skin(anim, handles=3, target_e_rms=1.0)
    paths = write_animation(tmp_path / "a", anim)
    poses = str(paths.poses[0].parent)
    assert main(["skin", str(paths.rest), poses, "-H", "auto", "-o", str(tmp_path / "o")]) == 2
    assert "--target-erms" in capsys.readouterr().err
    assert main(["skin", str(paths.rest), poses, "-H", "3", "--target-erms", "1",
                 "-o", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists()


def test_cli_report_says_how_to_reproduce(anim, tmp_path, capsys):
    paths = write_animation(tmp_path / "a", anim)
    out = tmp_path / "out"
    argv = ["skin", str(paths.rest), str(paths.poses[0].parent), "-H", "auto",
            "--target-erms", "0.05", "-o", str(out), "-q", "--no-pictures", "--no-refine"]
    assert main(argv) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["summary"]["command"] == "hsis " + " ".join(argv)
    assert rep["summary"]["inputs"]["rest"] == str(paths.rest)
    text = capsys.readouterr().out
    assert "handles chosen: H=4" in text and UNIT in text
