"""benchmarks/run.py --repeat: the plan interleaves the methods, the table keeps medians."""

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parent.parent / "benchmarks" / "run.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_run", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(method, seconds, repeat, threads=None, ok=True):
    r = {"dataset": "cat-poses", "handles": 10, "method": method, "repeat": repeat,
         "ok": ok, "method_seconds": seconds, "process_seconds": seconds + 1.0,
         "peak_mib": 100.0, "e_rms": 1.0, "max_distance": 2.0, "weights_per_vertex": 4,
         "bones": 10, "check": "ok", "stages": {"closest_flat": {"seconds": seconds / 2}}}
    if threads is not None:
        r.update(nnz=4, omp_threads=threads)
    return r


def test_plan_takes_turns_between_the_methods(bench):
    runs = bench.plan([("cat-poses", 10)], ["hsis", "dembones-4"], [1, 2], repeat=2)
    assert [(r["method"], r.get("omp_threads"), r["repeat"]) for r in runs] == [
        ("hsis", None, 1), ("dembones-4", 1, 1), ("dembones-4", 2, 1),
        ("hsis", None, 2), ("dembones-4", 1, 2), ("dembones-4", 2, 2)]
    assert len({bench.run_key(r) for r in runs}) == 6
    # a run of an older JSON (no repeat) is the first of its kind
    old = dict(runs[0])
    del old["repeat"]
    assert bench.run_key(old) == bench.run_key(runs[0])


def test_table_keeps_each_median_and_the_ratio_uses_them(bench):
    runs = [_run("hsis", 5.0, 1), _run("dembones-4", 4.0, 1, 1), _run("dembones-4", 9.0, 1, 2),
            _run("hsis", 3.0, 2), _run("dembones-4", 6.0, 2, 1), _run("dembones-4", 2.0, 2, 2),
            _run("hsis", 4.0, 3), _run("dembones-4", 5.0, 3, 1), _run("dembones-4", 3.0, 3, 2),
            _run("hsis", 1.0, 4, ok=False)]
    kept = bench.kept_runs(runs)
    # 3, 4, 5 and a failure (slower than any that finished): the lower middle, 4
    assert kept[("cat-poses", 10, "hsis")] is runs[6]
    # medians 5.0 (one thread) and 3.0 (two): the two-thread median run
    assert kept[("cat-poses", 10, "dembones-4")] is runs[8]
    rows = {r["method"]: r for r in bench.summarise(runs, {})}
    assert rows["hsis"]["seconds"] == 4.0 and rows["dembones-4"]["seconds"] == 3.0
    assert rows["hsis"]["time_over_dembones4"] == pytest.approx(4.0 / 3.0)
    assert "median of 4 (3.0-5.0 s), 1 not finished" in rows["hsis"]["settings"]
    assert "OMP 2 thr, median of 3 (2.0-9.0 s)" in rows["dembones-4"]["settings"]
    assert "1 thr 5.0 s, median of 3 (4.0-6.0 s)" in rows["dembones-4"]["settings"]
    stage_rows = [line for line in bench.stage_table(runs).splitlines() if "| hsis |" in line]
    assert len(stage_rows) == 1 and "| 4.0 |" in stage_rows[0]


def test_one_run_each_is_the_table_of_before(bench):
    runs = [_run("hsis", 5.0, 1), _run("dembones-4", 4.0, 1, 1), _run("dembones-4", 9.0, 1, 2)]
    rows = {r["method"]: r for r in bench.summarise(runs, {})}
    assert rows["hsis"]["settings"] == bench.METHODS["hsis"]
    assert rows["dembones-4"]["settings"] == f"{bench.METHODS['dembones-4']}, OMP 1 thr (2 thr 9.0 s)"


def test_a_setting_whose_runs_were_stopped_is_not_kept_for_the_one_that_finished(bench):
    stopped = [_run("dembones-4", 0.0, k, 2, ok=False) for k in (2, 3)]
    for r in stopped:
        r.update(timed_out=True, process_seconds=16.0)
    runs = [_run("dembones-4", 10.0, k, 1) for k in (1, 2, 3)] + [_run("dembones-4", 9.0, 1, 2)]
    runs += stopped
    kept = bench.kept_runs(runs)[("cat-poses", 10, "dembones-4")]
    assert kept["omp_threads"] == 1 and kept["method_seconds"] == 10.0
    row = bench.summarise(runs, {})[0]
    assert "OMP 1 thr, median of 3 (10.0-10.0 s)" in row["settings"]
    assert "(2 thr stopped at 16 s, median of 3 (9.0-9.0 s), 2 not finished)" in row["settings"]


def test_resume_refuses_a_plan_that_would_drop_earlier_runs(bench, shared_data, tmp_path,
                                                            capsys):
    import json

    runs = [_run("dembones-4", 3.0, repeat, threads=1) for repeat in (1, 2)]
    path = tmp_path / "b.json"
    path.write_text(json.dumps({"runs": runs, "machine": bench.machine_info(),
                                "argv": ["--repeat", "2"]}))
    before = path.read_bytes()
    args = ["--cases", "cat-poses:10", "--methods", "dembones-4", "--threads", "1",
            "--resume", "--out", str(tmp_path), "--name", "b"]
    with pytest.raises(SystemExit) as stop:
        bench.main(args + ["--repeat", "1"])  # would keep run 1 and lose run 2
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "holds 1 runs that this command does not plan" in err
    assert "cat-poses H=10 dembones-4 OMP 1, run 2" in err and "wrote it (--repeat 2)" in err
    assert path.read_bytes() == before and not (tmp_path / "b.md").exists()
    # the plan that holds every run: nothing to run, the file re-rendered, the command
    # recorded being this one (without --resume), which the file's runs now all fit
    assert bench.main(args + ["--repeat", "2"]) == 0
    out = json.loads(path.read_text())
    assert len(out["runs"]) == 2
    assert out["argv"] == [a for a in args if a != "--resume"] + ["--repeat", "2"]
    assert (tmp_path / "b.md").exists()
