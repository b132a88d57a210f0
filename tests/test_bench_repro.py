"""``python -m pipeline.bench repro``: stage times from DVC's output, and a real run."""

import argparse
import itertools

import pytest

from pipeline.config import PROJECT_ROOT, load_params

from pipeline.bench import repro


def test_stage_times_from_dvc_output():
    ticks = itertools.count(0.0, 1.0)  # the clock advances 1 s per reading
    lines = [
        "Running stage 'collect@banana':\n", "> python stages/collect.py banana\n",
        "Generating lock file 'dvc.lock'\n",
        "Running stage 'collect@cake':\n", "> python stages/collect.py cake\n",
        "Running stage 'preprocess':\n", "Updating lock file 'dvc.lock'\n",
    ]
    stages, total, startup = repro.stage_times(iter(lines), lambda: next(ticks))
    # readings: start 0, banana 1, cake 2, preprocess 3, end 4
    assert stages == [("collect@banana", 1.0), ("collect@cake", 1.0), ("preprocess", 1.0)]
    assert total == 4.0 and startup == 1.0  # DVC's own start, before its first stage
    assert repro.group_times(stages) == {"collect": 2.0, "preprocess": 1.0}


def test_no_stage_run():
    stages, total, startup = repro.stage_times(iter(["Data and pipelines are up to date.\n"]), iter([0.0, 2.5]).__next__)
    assert stages == [] and total == 2.5 and startup == 2.5


@pytest.mark.slow
def test_repro_bench_on_the_test_profile(tmp_path):
    args = argparse.Namespace(profile=["test"], keep=str(tmp_path / "copy"), log=str(tmp_path / "dvc.log"))
    r = repro.run(args)
    assert r["order"][0].startswith("collect@") and "report" in r["order"]
    n_classes = len(load_params(PROJECT_ROOT, profiles=["test"]).classes)
    assert len([s for s in r["order"] if s.startswith("collect@")]) == n_classes
    # DVC's own start-up before the first stage is apart (~1 s idle; that they add up to the
    # run is test_stage_times_from_dvc_output's)
    assert 0 < r["startup_s"] < 10
    assert all(s > 0 for s in r["stages"].values())
    assert "report" in repro.describe(r)
    assert (tmp_path / "copy" / "reports" / "report.md").exists()


def test_parallel_stage_times_from_the_runner_s_output():
    lines = [
        "repro [    1.7 s] 3 of 3 stages to run, 2 cores\n",
        "repro [    1.7 s] start collect@banana (1 core)\n", "repro [    1.7 s] start collect@cake (1 core)\n",
        "repro [    5.8 s] done collect@cake in 4.1 s\n", "repro [    8.9 s] done collect@banana in 7.2 s\n",
        "repro [    8.9 s] start preprocess (2 cores)\n", "repro [   20.0 s] done preprocess in 11.1 s\n",
        "repro [   21.0 s] Data and pipelines are up to date.\n",
    ]
    times, cores, order, total = repro.parallel_stage_times(iter(lines), iter([0.0, 21.5]).__next__)
    assert order == ["collect@banana", "collect@cake", "preprocess"]
    assert times == {"collect@cake": 4.1, "collect@banana": 7.2, "preprocess": 11.1}
    assert cores == {"collect@banana": 1, "collect@cake": 1, "preprocess": 2} and total == 21.5
