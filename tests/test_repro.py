"""``python -m pipeline.repro``: the scheduler's order and cores, and real ``dvc repro -s``
runs side by side on a small DVC project."""

from __future__ import annotations

import dataclasses
import io
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from pipeline import repro
from pipeline.config import PROJECT_ROOT, MAX_WORKERS_ENV, ParamsError, load_params


def graph(upstream, pending=None):
    order = list(upstream)
    return repro.StageGraph(order, {s: set(u) for s, u in upstream.items()}, set(order if pending is None else pending))


def test_independent_stages_start_together_with_one_core_each_then_a_lone_stage_gets_all():
    s = repro.Scheduler(graph({"a": [], "b": [], "c": ["a", "b"]}), jobs=2)
    assert s.launches() == [("a", 1), ("b", 1)]
    assert s.launches() == []  # both cores busy
    s.finish("a", True)
    assert s.launches() == []  # c waits for b; the free core idles
    s.finish("b", True)
    assert s.launches() == [("c", 2)]
    s.finish("c", True)
    assert s.done() and s.finished == {"a", "b", "c"}


def test_the_stage_with_more_downstream_starts_first_then_dvc_yaml_order():
    # x has nothing below it, y has z below it: y first though x comes first in dvc.yaml
    s = repro.Scheduler(graph({"x": [], "w": [], "y": [], "z": ["y"]}), jobs=1)
    assert s.ready() == ["y", "x", "w"]
    assert s.launches() == [("y", 1)]


def test_cores_are_shared_among_the_ready_stages():
    s = repro.Scheduler(graph({"a": [], "b": []}), jobs=3)
    assert s.launches() == [("a", 1), ("b", 2)]  # 3 // 2, then the 2 left for the last
    s = repro.Scheduler(graph({"a": [], "b": [], "c": [], "d": []}), jobs=2)
    assert s.launches() == [("a", 1), ("b", 1)]


def test_a_failed_stage_starts_nothing_more_and_the_running_ones_finish():
    s = repro.Scheduler(graph({"a": [], "b": [], "c": [], "d": ["a"]}), jobs=2)
    assert s.launches() == [("a", 1), ("b", 1)]
    s.finish("a", False)
    assert s.launches() == [] and not s.done()  # b still runs
    s.finish("b", True)
    assert s.done() and s.failed == {"a"} and "c" not in s.finished and "d" not in s.finished


def test_stages_that_are_up_to_date_count_as_done():
    s = repro.Scheduler(graph({"a": [], "b": ["a"], "c": ["b"]}, pending=["b", "c"]), jobs=2)
    assert s.launches() == [("b", 2)]


def test_a_cycle_and_bad_jobs_are_refused():
    with pytest.raises(repro.UserError, match="cycle"):
        graph({"a": ["b"], "b": ["a"]}).topological()
    with pytest.raises(repro.UserError, match="--jobs"):
        repro.Scheduler(graph({"a": []}), jobs=0)


def test_the_max_workers_variable_caps_every_stage_s_workers(monkeypatch):
    configured = load_params(PROJECT_ROOT, overrides=["train.workers=3"])
    monkeypatch.setenv(MAX_WORKERS_ENV, "1")
    p = load_params(PROJECT_ROOT, overrides=["train.workers=3"])
    assert (p.collect.workers, p.train.workers, p.mpc.workers) == (1, 1, 1)
    assert dataclasses.replace(p, collect=configured.collect, train=configured.train, mpc=configured.mpc) == configured
    monkeypatch.setenv(MAX_WORKERS_ENV, "2")  # a cap, not a setting: 3 -> 2, 2 stays
    p = load_params(PROJECT_ROOT, overrides=["train.workers=3"])
    assert (p.collect.workers, p.train.workers, p.mpc.workers) == (configured.collect.workers, 2, configured.mpc.workers)
    for bad in ("0", "two"):
        monkeypatch.setenv(MAX_WORKERS_ENV, bad)
        with pytest.raises(ParamsError, match=MAX_WORKERS_ENV):
            load_params(PROJECT_ROOT)


def _stage(out: str, deps=(), fail: bool = False) -> dict:
    """A stage writing the CUTTING_DYNAMICS_MAX_WORKERS it was given (after its deps' texts)."""
    code = (f"import os, sys; text = ''.join(open(d).read() for d in {list(deps)!r}); "
            f"open({out!r}, 'w').write(text + os.environ.get({MAX_WORKERS_ENV!r}, '-'))"
            + ("; sys.exit(3)" if fail else ""))
    stage = {"cmd": f"{shlex.quote(sys.executable)} -c {shlex.quote(code)}", "outs": [out]}
    if deps:
        stage["deps"] = list(deps)
    return stage


def _project(root: Path, stages: dict) -> Path:
    root.mkdir()
    subprocess.run([sys.executable, "-m", "dvc", "init", "--no-scm", "-q"], cwd=root, check=True)
    subprocess.run([sys.executable, "-m", "dvc", "config", "core.analytics", "false"], cwd=root, check=True)
    (root / "dvc.yaml").write_text(yaml.safe_dump({"stages": stages}, sort_keys=False))
    return root


def test_real_stages_side_by_side_then_up_to_date(tmp_path):
    root = _project(tmp_path / "p", {"a": _stage("a.txt"), "b": _stage("b.txt"),
                                     "c": _stage("c.txt", ["a.txt", "b.txt"])})
    out = io.StringIO()
    r = repro.run(root, jobs=2, out=out)
    assert r["failed"] == [] and sorted(r["order"]) == ["a", "b", "c"] and r["order"][-1] == "c"
    # a and b ran at once on one core each, c alone on both
    assert (root / "c.txt").read_text() == "112"
    assert r["cores"] == {"a": 1, "b": 1, "c": 2}
    assert "up to date" in out.getvalue()
    lock = yaml.safe_load((root / "dvc.lock").read_text())
    assert list(lock["stages"]) == ["a", "b", "c"]  # dvc.yaml's order, as dvc repro writes it
    status = subprocess.run([sys.executable, "-m", "dvc", "status"], cwd=root, capture_output=True, text=True)
    assert "up to date" in status.stdout
    out = io.StringIO()
    again = repro.run(root, jobs=2, out=out)
    assert again["order"] == [] and again["failed"] == [] and "up to date" in out.getvalue()


def test_a_failing_stage_stops_its_downstream_keeps_the_others_and_shows_its_log(tmp_path):
    root = _project(tmp_path / "p", {"bad": _stage("bad.txt", fail=True), "good": _stage("good.txt"),
                                     "below": _stage("below.txt", ["bad.txt"])})
    out = io.StringIO()
    r = repro.run(root, jobs=2, out=out)
    assert r["failed"] == ["bad"] and "below" not in r["order"]
    assert "FAILED bad (exit" in out.getvalue() and (root / repro.LOG_DIR / "bad.log").exists()
    lock = yaml.safe_load((root / "dvc.lock").read_text())
    assert list(lock["stages"]) == ["good"]  # the stage that ran beside it is committed


def test_ctrl_c_stops_the_running_stage_and_keeps_what_finished(tmp_path):
    wait = "import time; [time.sleep(0.1) for _ in range(600)]"  # 60 s unless stopped
    root = _project(tmp_path / "p", {"quick": _stage("quick.txt"),
                                     "slow": {"cmd": f"{shlex.quote(sys.executable)} -c {shlex.quote(wait)}",
                                              "deps": ["quick.txt"], "outs": ["slow.txt"]}})
    env = dict(os.environ, PYTHONPATH=str(PROJECT_ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.repro", "--jobs", "2"], cwd=root, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = []
    for line in proc.stdout:  # until the slow stage has started
        lines.append(line)
        if "start slow" in line:
            break
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGINT)  # the runner alone: the stages run in groups of their own, it forwards
    rest, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, "".join(lines) + rest
    lock = yaml.safe_load((root / "dvc.lock").read_text())
    assert list(lock["stages"]) == ["quick"] and not (root / "slow.txt").exists()
