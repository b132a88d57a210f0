"""Replay of a real recording in the simulator, on a tiny synthetic recording the test writes (conftest.write_recording)."""

import json

import numpy as np
import pytest

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.sim.__main__ import main
from pipeline.data.replay import compare, run_replay

from conftest import write_recording


def test_replay_compares_real_and_sim(tmp_path):
    params = load_params(PROJECT_ROOT, profiles=["test"])
    from pipeline.data.trial import load_trial

    trial = load_trial(write_recording(tmp_path / "rec.npz"))
    r = run_replay(params, trial)
    assert r.class_name == "potato" and r.ka == 0.005
    assert r.size["height"] >= 0.003 + 0.005  # at least the descent + the margin
    out = compare(r)
    assert set(out["real"]) == set(out["sim"]) == {"peak_force_z_n", "mean_force_z_n", "mean_descent_mm_s",
                                                   "duration_s", "outcome"}
    assert out["real"]["duration_s"] == pytest.approx(1.495)
    assert out["real"]["peak_force_z_n"] == pytest.approx(3.0)
    assert out["real"]["mean_descent_mm_s"] == pytest.approx(2.0, rel=0.01)
    # The simulated knife is driven into the potato by the recording's f_r: it presses and descends.
    assert out["sim"]["peak_force_z_n"] > 1.0
    assert out["sim"]["mean_descent_mm_s"] > 0.1
    assert np.isfinite(out["rmse_p_z_mm"]) and np.isfinite(out["rmse_f_z_n"])


def test_replay_cli_json_and_plot(tmp_path, capsys):
    rec = write_recording(tmp_path / "rec.npz")
    png = tmp_path / "replay.png"
    rc = main(["replay", str(rec), "--object", "cheese", "--json", "--plot", str(png), "--root", str(PROJECT_ROOT),
               "--set", "sim.collect_timeout_s=6.0"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["class"] == "cheese" and {"real", "sim", "rmse_p_z_mm", "rmse_f_z_n"} <= set(out)
    assert png.exists() and png.stat().st_size > 1000


@pytest.mark.parametrize("case", ["missing", "garbage", "no_ka", "unknown_class"])
def test_replay_bad_input_is_one_line_exit_2(tmp_path, capsys, case):
    path = tmp_path / "rec.npz"
    if case == "garbage":
        path.write_text("not a trial")
    elif case == "no_ka":
        write_recording(path, ka=None)
    elif case == "unknown_class":
        write_recording(path, cls="unknown")
    rc = main(["replay", str(path), "--root", str(PROJECT_ROOT)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and str(path) in err[0] and "Traceback" not in err[0]
