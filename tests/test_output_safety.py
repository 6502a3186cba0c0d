"""Issue 10, points 1-2: no user file lost, every output path checked before the work.

Every refusal exits 2 with a message naming the path, before any stage runs
(``hsis_nlp.pipeline.skin`` and the back-ends are replaced by a function that
fails the test), and writes nothing.
"""

import json
import os
from pathlib import Path

import pytest

from hsis_nlp.cli import main
from hsis_nlp.synthetic import make_animation, write_animation

RECORD = ".hsis-written.json"  # hsis_nlp.output.RECORD (imported in the tests: fails alone)
PROBLEMS = Path(__file__).resolve().parents[1] / "problems"


@pytest.fixture
def anim_files(tmp_path):
    anim = make_animation(n_handles=3, n_poses=4, shape="tube", resolution=8, seed=1)
    return write_animation(tmp_path / "anim", anim)


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if a stage or a solve starts."""
    import hsis_nlp.backends as backends
    import hsis_nlp.pipeline as pipeline

    def boom(*a, **k):
        raise AssertionError("the work started before the output paths were checked")

    monkeypatch.setattr(pipeline, "skin", boom)
    monkeypatch.setattr(backends, "solve", boom)


def _tree(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(Path(folder).rglob("*"))
            if p.is_file()}


def _skin(paths, out, *extra):
    return main(["skin", str(paths.rest), str(Path(paths.rest).parent / "poses"), "-H", "3",
                 "-o", str(out), "-q", "--mves-time-limit", "20", *extra])


# ---------------------------------------------------------------------------
# point 1: data loss


def test_write_poses_never_deletes_the_input_poses(tmp_path, capsys):
    """The issue's case: -o proj --write-poses with the input poses in proj/poses."""
    anim = make_animation(n_handles=3, n_poses=4, shape="tube", resolution=8, seed=1)
    proj = tmp_path / "proj"
    paths = write_animation(proj, anim)
    (proj / "poses" / "NOTES.txt").write_text("notes\n")
    before = _tree(proj)
    code = main(["skin", str(paths.rest), str(proj / "poses"), "-H", "3", "-o", str(proj),
                 "-q", "--write-poses"])
    err = capsys.readouterr().err
    assert code == 2
    assert "input folder is never an output folder" in err and str(proj) in err
    assert _tree(proj) == before  # nothing deleted, nothing written


def test_write_poses_keeps_a_users_file_in_out_poses(anim_files, tmp_path, capsys):
    out = tmp_path / "out"
    (out / "poses").mkdir(parents=True)
    (out / "poses" / "NOTES.txt").write_text("mine\n")
    assert _skin(anim_files, out, "--write-poses") == 0
    assert (out / "poses" / "NOTES.txt").read_text() == "mine\n"
    assert len(list((out / "poses").glob("*.obj"))) == 4
    # a second run replaces hsis's own files (the record lists them)
    assert _skin(anim_files, out, "--write-poses") == 0
    rec = json.loads((out / RECORD).read_text())["files"]
    assert {"rig.npz", "report.json", "poses/0001.obj"} <= set(rec)
    assert "poses/NOTES.txt" not in rec


def test_a_users_file_of_an_output_name_is_refused(anim_files, tmp_path, capsys, no_work):
    out = tmp_path / "out"
    out.mkdir()
    (out / "rig.npz").write_bytes(b"my own rig")
    assert _skin(anim_files, out) == 2
    err = capsys.readouterr().err
    assert "rig.npz already exists and was not written by hsis" in err
    assert (out / "rig.npz").read_bytes() == b"my own rig"
    assert sorted(p.name for p in out.iterdir()) == ["rig.npz"]


def test_a_file_hsis_wrote_but_the_user_changed_is_refused(anim_files, tmp_path, capsys):
    out = tmp_path / "out"
    assert _skin(anim_files, out) == 0
    (out / "report.json").write_text("edited by hand\n")
    assert _skin(anim_files, out) == 2
    assert "report.json already exists" in capsys.readouterr().err
    assert (out / "report.json").read_text() == "edited by hand\n"


def test_compare_out_keeps_a_users_table(tmp_path, capsys, no_work):
    out = tmp_path / "cmp"
    out.mkdir()
    (out / "table.md").write_text("mine\n")
    code = main(["compare", str(PROBLEMS / "tube-h3-weights.json"), "--solvers", "ipopt",
                 "--out", str(out), "--no-plots"])
    assert code == 2
    assert "table.md already exists" in capsys.readouterr().err
    assert (out / "table.md").read_text() == "mine\n"


def test_solve_out_keeps_a_users_file(tmp_path, capsys, no_work):
    target = tmp_path / "result.json"
    target.write_text("{}\n")
    code = main(["solve", str(PROBLEMS / "tube-h3-weights.json"), "--out", str(target)])
    assert code == 2
    assert "result.json already exists" in capsys.readouterr().err
    assert target.read_text() == "{}\n"


def test_solve_out_never_replaces_the_problem_it_reads(anim_files, tmp_path, capsys,
                                                      monkeypatch):
    # --save-problems wrote the manifest and its NPZ, so the folder's record lists them:
    # still inputs of this solve, never its output
    probs = tmp_path / "probs"
    assert _skin(anim_files, tmp_path / "out", "--save-problems", str(probs)) == 0
    manifest = sorted(probs.glob("mves*.json"))[0]
    npz = manifest.with_suffix(".npz")
    before = {f: f.read_bytes() for f in (manifest, npz)}
    import hsis_nlp.backends as backends

    monkeypatch.setattr(backends, "solve", lambda *a, **k: pytest.fail("solve started"))
    capsys.readouterr()
    for target in (npz, manifest):
        assert main(["solve", str(manifest), "--out", str(target)]) == 2
        assert f"--out {target}: is an input" in capsys.readouterr().err
    assert {f: f.read_bytes() for f in (manifest, npz)} == before


def test_save_problems_keeps_a_users_file(anim_files, tmp_path, capsys, no_work):
    pdir = tmp_path / "probs"
    pdir.mkdir()
    (pdir / "closest_flat-H_3.json").write_text("mine\n")
    assert _skin(anim_files, tmp_path / "out", "--save-problems", str(pdir)) == 2
    assert "closest_flat-H_3.json already exists" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_save_problems_names_are_the_ones_checked(anim_files, tmp_path, capsys):
    """The names checked before the work are the names written (a rerun replaces them)."""
    pdir = tmp_path / "probs"
    assert _skin(anim_files, tmp_path / "out", "--save-problems", str(pdir)) == 0
    written = sorted(p.name for p in pdir.iterdir() if p.name != RECORD)
    rec = json.loads((pdir / RECORD).read_text())["files"]
    assert sorted(rec) == written and len(written) == 6
    assert _skin(anim_files, tmp_path / "out", "--save-problems", str(pdir)) == 0


# ---------------------------------------------------------------------------
# point 2: every output path is checked before the first stage


def test_out_naming_a_file(anim_files, tmp_path, capsys, no_work):
    f = tmp_path / "afile"
    f.write_text("x")
    assert _skin(anim_files, f) == 2
    err = capsys.readouterr().err
    assert f"-o {f}: is a file, not a folder" in err and "Traceback" not in err
    assert f.read_text() == "x"


def test_out_under_proc(anim_files, capsys, no_work):
    assert _skin(anim_files, "/proc/hsis-out") == 2
    err = capsys.readouterr().err
    assert "-o /proc/hsis-out: cannot write in /proc" in err


def test_out_under_a_file(anim_files, tmp_path, capsys, no_work):
    f = tmp_path / "afile"
    f.write_text("x")
    assert _skin(anim_files, f / "sub") == 2
    assert "is a file, so the folder cannot be made" in capsys.readouterr().err


def test_save_problems_naming_a_file(anim_files, tmp_path, capsys, no_work):
    f = tmp_path / "afile"
    f.write_text("x")
    assert _skin(anim_files, tmp_path / "out", "--save-problems", str(f)) == 2
    assert f"--save-problems {f}: is a file" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_solve_out_naming_a_folder(tmp_path, capsys, no_work):
    assert main(["solve", str(PROBLEMS / "tube-h3-weights.json"), "--out", str(tmp_path)]) == 2
    assert f"--out {tmp_path}: is a folder; give a file name" in capsys.readouterr().err


def test_compare_out_naming_a_file(tmp_path, capsys, no_work):
    f = tmp_path / "afile"
    f.write_text("x")
    code = main(["compare", str(PROBLEMS / "tube-h3-weights.json"), "--solvers", "ipopt",
                 "--out", str(f)])
    assert code == 2
    assert f"--out {f}: is a file, not a folder" in capsys.readouterr().err


def test_compare_out_into_the_problems_folder(tmp_path, capsys, no_work):
    import shutil

    for ext in (".json", ".npz"):
        shutil.copy(PROBLEMS / f"tube-h3-weights{ext}", tmp_path)
    code = main(["compare", str(tmp_path / "tube-h3-weights.json"), "--solvers", "ipopt",
                 "--out", str(tmp_path), "--no-plots"])
    assert code == 2
    assert "input folder is never an output folder" in capsys.readouterr().err


def test_hsis_cache_naming_a_file(tmp_path, capsys, monkeypatch, no_work):
    f = tmp_path / "cachefile"
    f.write_text("x")
    monkeypatch.setenv("HSIS_CACHE", str(f))
    recipe = tmp_path / "r.json"
    recipe.write_text(json.dumps({"format": "hsis_nlp.recipe", "format_version": 1,
                                  "stage": "closest_flat", "dataset": "cat-poses",
                                  "n_handles": 4}))
    assert main(["solve", str(recipe)]) == 2
    err = capsys.readouterr().err
    assert "HSIS_CACHE" in err and str(f) in err and "is a file" in err


# ---------------------------------------------------------------------------
# the module itself


def test_batch_writes_all_or_nothing(tmp_path):
    from hsis_nlp.output import RECORD, OutputDir

    out = OutputDir(tmp_path / "o")
    with pytest.raises(KeyboardInterrupt):
        with out.batch() as b:
            b.write_text("a.txt", "a")
            b.write_bytes("sub/b.bin", b"b")
            raise KeyboardInterrupt
    assert not (tmp_path / "o" / "a.txt").exists()
    assert [p for p in (tmp_path / "o").rglob("*") if p.is_file()] == []
    with out.batch() as b:
        b.write_text("a.txt", "a")
        b.write_bytes("sub/b.bin", b"b")
    assert (tmp_path / "o" / "a.txt").read_text() == "a" and out.owns("sub/b.bin")
    assert sorted(p.name for p in (tmp_path / "o").rglob("*")) == [RECORD, "a.txt", "b.bin",
                                                                     "sub"]


def test_stale_files_hsis_wrote_are_replaced_not_the_users(tmp_path):
    from hsis_nlp.output import OutputDir

    out = OutputDir(tmp_path)
    with out.batch() as b:
        for n in ("1", "2", "3"):
            b.write_text(f"poses/{n}.obj", n)
    (tmp_path / "poses" / "mine.obj").write_text("user")
    with out.batch(replace_stale=["poses"]) as b:
        b.write_text("poses/1.obj", "new")
    assert sorted(p.name for p in (tmp_path / "poses").iterdir()) == ["1.obj", "mine.obj"]


def test_atomic_open_leaves_nothing_on_error(tmp_path):
    from hsis_nlp.output import atomic_open

    target = tmp_path / "f.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_open(target) as f:
            f.write("half")
            raise RuntimeError
    assert target.read_text() == "old" and os.listdir(tmp_path) == ["f.txt"]


def test_check_output_file_allows_its_own_file(tmp_path):
    from hsis_nlp.errors import OutputError
    from hsis_nlp.output import RECORD, check_output_file, write_output_file

    assert RECORD == ".hsis-written.json"

    p = tmp_path / "r.json"
    write_output_file(p, "1")
    check_output_file(p)  # hsis wrote it: may be replaced
    write_output_file(p, "2")
    assert p.read_text() == "2"
    p.write_text("user")
    with pytest.raises(OutputError, match="not written by hsis"):
        check_output_file(p)


def test_python_dash_m_exits_with_the_code(tmp_path):
    """``python -m hsis_nlp`` exits 2 on a refusal, like ``hsis`` (it exited 0)."""
    import subprocess
    import sys

    f = tmp_path / "afile"
    f.write_text("x")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    r = subprocess.run([sys.executable, "-m", "hsis_nlp", "solve",
                        str(PROBLEMS / "tube-h3-weights.json"), "--out", str(tmp_path)],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and "is a folder; give a file name" in r.stderr


def test_a_full_disk_is_an_error_message_and_leaves_no_output(anim_files, tmp_path, capsys,
                                                             monkeypatch):
    import errno

    import hsis_nlp.pictures as pictures

    def full(path_of, *a, **k):
        path_of("regions.png").write_bytes(b"half")  # a part written, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device", str(path_of("regions.png")))

    monkeypatch.setattr(pictures, "write_pictures", full)
    out = tmp_path / "out"
    assert _skin(anim_files, out) == 1
    err = capsys.readouterr().err
    assert "hsis: error: No space left on device (" in err and "free some space" in err
    assert "Traceback" not in err
    assert not out.exists()  # nor the folder the run made for its files


@pytest.mark.parametrize("argv, words", [
    (["solve", str(PROBLEMS / "tube-h3-weights.json"), "--out", ""],
     "--out: got an empty name; give a file name"),
    (["compare", str(PROBLEMS / "tube-h3-weights.json"), "--solvers", "ipopt", "--out", ""],
     "--out: got an empty name; give a folder"),
    (["export", "rest.obj", "rig.npz", "-o", ""], "-o: got an empty name; give a file name"),
])
def test_an_empty_output_name_is_refused_not_ignored(argv, words, capsys, no_work):
    assert main(argv) == 2
    assert words in capsys.readouterr().err


def test_skin_with_an_empty_output_name_writes_nothing_here(anim_files, tmp_path, capsys,
                                                           no_work, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _skin(anim_files, "") == 2
    assert "-o: got an empty name; give a folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["anim"]


def test_a_failed_batch_removes_the_folders_it_made_not_others(tmp_path):
    from hsis_nlp.output import OutputDir

    (tmp_path / "o" / "keep").mkdir(parents=True)
    out = OutputDir(tmp_path / "o" / "new")
    with pytest.raises(RuntimeError):
        with out.batch() as b:
            b.write_text("poses/1.obj", "x")
            b.write_text("a.txt", "a")
            raise RuntimeError("stop")
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == [
        "o", "o/keep"]


def test_poses_written_earlier_and_read_now_are_inputs_not_stale(anim_files, tmp_path):
    # the second run reads OUT/poses (written by the first) and writes no poses: they are
    # its inputs, never removed as an earlier run's stale outputs
    out = tmp_path / "out"
    assert _skin(anim_files, out, "--write-poses") == 0
    before = {p.name: p.read_bytes() for p in (out / "poses").iterdir()}
    assert main(["skin", str(anim_files.rest), str(out / "poses"), "-H", "3", "-o", str(out),
                 "-q", "--mves-time-limit", "20"]) == 0
    assert {p.name: p.read_bytes() for p in (out / "poses").iterdir()} == before


@pytest.mark.parametrize("where", ["the record", "the second file"])
def test_a_batch_stopped_midway_leaves_files_hsis_still_owns(tmp_path, monkeypatch, where):
    import errno

    import hsis_nlp.output as output

    out = output.OutputDir(tmp_path)
    with out.batch() as b:
        b.write_text("a.txt", "a1")
        b.write_text("b.txt", "b1")
    real_replace, real_record = os.replace, output.OutputDir._write_record
    calls = []

    def replace(src, dst):
        calls.append(dst)
        if where == "the second file" and len(calls) == 2:
            raise KeyboardInterrupt
        return real_replace(src, dst)

    def record(self, files):
        if where == "the record":
            raise OSError(errno.ENOSPC, "No space left on device", str(self.path / RECORD))
        return real_record(self, files)

    monkeypatch.setattr(output.os, "replace", replace)
    monkeypatch.setattr(output.OutputDir, "_write_record", record)
    with pytest.raises((OSError, KeyboardInterrupt)):
        with out.batch() as b:
            b.write_text("a.txt", "a2")
            b.write_text("b.txt", "b2")
    monkeypatch.undo()
    if where == "the record":  # nothing replaced before the record was written
        assert [(tmp_path / n).read_text() for n in ("a.txt", "b.txt")] == ["a1", "b1"]
    assert out.owns("a.txt") and out.owns("b.txt")  # old or new content: hsis's either way
    with out.batch() as b:  # so the rerun is not refused
        b.write_text("a.txt", "a3")
        b.write_text("b.txt", "b3")
    assert [(tmp_path / n).read_text() for n in ("a.txt", "b.txt")] == ["a3", "b3"]
    assert out.record()["a.txt"] == output.file_sha256(tmp_path / "a.txt")


def test_a_hand_edited_record_never_reaches_outside_the_folder(tmp_path):
    # an entry with '..' (or a sub-folder that is a symlink to elsewhere) owns nothing:
    # stale-output removal never deletes a file outside OUT
    from hsis_nlp.output import OutputDir, file_sha256

    victim = tmp_path / "victim.txt"
    victim.write_text("mine")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "1.obj").write_text("pose")
    o = tmp_path / "o"
    o.mkdir()
    (o / "poses").symlink_to(elsewhere)
    (o / RECORD).write_text(json.dumps({"format": "hsis_nlp.written", "format_version": 1,
                                        "files": {"poses/../../victim.txt": file_sha256(victim),
                                                  "poses/1.obj": file_sha256(elsewhere / "1.obj"),
                                                  "/etc/passwd": "0" * 64}}))
    out = OutputDir(o)
    assert set(out.record()) == {"poses/1.obj"}
    with out.batch(replace_stale=["poses"]) as b:
        b.write_text("a.txt", "a")
    assert victim.read_text() == "mine" and (elsewhere / "1.obj").read_text() == "pose"


def test_reruns_through_a_symlinked_poses_folder_are_not_refused(anim_files, tmp_path):
    # stale files behind a symlinked folder stay, and stay hsis's: a later run may replace them
    from hsis_nlp.output import OutputDir

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "poses").symlink_to(elsewhere)
    out = OutputDir(tmp_path / "o")
    for names in (["1", "2"], ["1"], ["1", "2"]):
        with out.batch(replace_stale=["poses"]) as b:
            for n in names:
                b.write_text(f"poses/{n}.obj", n)
    assert sorted(p.name for p in elsewhere.iterdir()) == ["1.obj", "2.obj"]


def test_a_pose_name_with_a_backslash_is_hsis_s_on_the_next_run(tmp_path):
    from hsis_nlp.output import OutputDir

    out = OutputDir(tmp_path / "o")
    for text in ("a", "b"):
        with out.batch() as b:
            b.write_text("poses/p\\1.obj", text)
    assert (tmp_path / "o" / "poses" / "p\\1.obj").read_text() == "b"
