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
