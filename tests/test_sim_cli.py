"""``python -m pipeline.sim trial``: one JSON object, clear errors with exit code 2."""

import json

import numpy as np
import pytest

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.sim.__main__ import main
from pipeline.sim.objects import sample_size


def test_trial_prints_one_json_object(capsys):
    rc = main(["trial", "--object", "cake", "--seed", "2", "--set", "sim.collect_timeout_s=0.3"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("outcome", "time_to_board_s", "peak_force_z_n", "mean_descent_mm_s", "max_torque_ratio"):
        assert key in out
    assert out["outcome"] == "timeout" and out["steps"] == 61


@pytest.mark.parametrize("argv, message", [
    (["trial", "--object", "durian"], "classes.durian"),
    (["trial", "--object", "cake", "--set", "sim.no_such_key=1"], "sim.no_such_key"),
    (["trial", "--object", "cake", "--set", "sim.substeps=0"], "sim.substeps"),
    (["trial", "--object", "cake", "--render", "out.png"], "--render"),
])
def test_bad_input_is_one_message_exit_2(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_sample_size_within_ranges():
    params = load_params(PROJECT_ROOT, profiles=["test"])
    cls = params.classes["pepper"]
    sizes = [sample_size(cls, np.random.default_rng(s)) for s in range(20)]
    for key in ("width", "height", "length", "wall"):
        lo, hi = getattr(cls.size, key)
        vals = [s[key] for s in sizes]
        assert lo <= min(vals) and max(vals) <= hi and max(vals) > min(vals)
    assert sample_size(cls, np.random.default_rng(3)) == sample_size(cls, np.random.default_rng(3))


def test_tracking_table_runs_the_mpc_objects_at_the_class_gains(capsys):
    """``tracking``: one row per class over plan_trials' objects, from the trials themselves."""
    from pipeline.data.tracking import run_tracking_trial
    from pipeline.evaluation.closed_loop import plan_trials

    over = ["mpc.trials_per_class=2"]
    argv = ["tracking", "--object", "cake", "--object", "lemon", "--timeout", "0.3"]
    assert main([*argv, "--json", *(a for o in over for a in ("--set", o))]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert list(summary) == ["cake", "lemon"]
    params = load_params(PROJECT_ROOT, overrides=over)
    for name, row in summary.items():
        metas = [run_tracking_trial(params, name, params.classes[name].gains.cls, s.size, s.seed, timeout_s=0.3).meta
                 for s in plan_trials(params, [name])]
        assert row["trials"] == 2 and row["successes"] == 0 and row["time_to_board_s"] is None  # 0.3 s: no cut
        assert row["peak_force_z_n"] == [min(m["peak_force_z_n"] for m in metas),
                                         max(m["peak_force_z_n"] for m in metas)]
        assert row["max_torque_ratio"] == max(m["max_torque_ratio"] for m in metas)
    assert main([*argv, "--set", over[0]]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| class | success |") and [r.split(" | ")[1] for r in table[2:]] == ["0/2", "0/2"]


@pytest.mark.parametrize("argv, message", [
    (["tracking", "--object", "durian"], "classes.durian"),
    (["tracking", "--timeout", "0"], "--timeout"),
])
def test_tracking_bad_input_is_one_message_exit_2(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
