"""The closed-loop GIF: one per sawing class, from the recorded trajectory, same bytes for
the same trajectory."""

import numpy as np
import pytest
from PIL import Image

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.evaluation.animation import FRAMES, frame_indices, write_trial_gifs
from pipeline.evaluation.closed_loop import TrialResult


def _result(cls, trial, n=400):
    t = np.arange(n) * 0.005
    return TrialResult(
        class_name=cls, role="seen", trial=trial, seed=trial, size={"width": 0.06, "height": 0.05},
        controller="mpc", outcome="success", time_s=float(t[-1]), time_to_cut_s=float(t[-1]), mean_cost=1.0,
        saw_amplitude_mm=5.0, n_decisions=8, decision_ms_median=1.0, wall_s=0.1, t=t,
        p_y=0.01 * np.sin(2 * np.pi * t), p_z=0.06 - 0.03 * t, f_r_y=3 * np.cos(2 * np.pi * t),
        f_r_z=5 + t, 
    )


def test_one_gif_per_sawing_class_with_deterministic_bytes(tmp_path):
    params = load_params(PROJECT_ROOT, profiles=["test"])
    assert params.report.sawing_classes == ["cake", "eggplant"]
    results = [_result("cake", 1), _result("cake", 0), _result("banana", 0)]  # no eggplant trial
    paths = write_trial_gifs(results, params, tmp_path / "a")
    assert [p.name for p in paths] == ["cake.gif"]
    with Image.open(paths[0]) as im:
        assert im.format == "GIF" and im.n_frames == FRAMES
        first = np.asarray(im.convert("RGB")).copy()
        im.seek(im.n_frames - 1)
        last = np.asarray(im.convert("RGB"))
    assert (first != last).any()  # the knife moved
    assert paths[0].stat().st_size < 400_000
    again = write_trial_gifs(results, params, tmp_path / "b")
    assert again[0].read_bytes() == paths[0].read_bytes()
    other = write_trial_gifs([_result("cake", 0, n=300)], params, tmp_path / "c")
    assert other[0].read_bytes() != paths[0].read_bytes()


def test_frames_cover_the_trial():
    idx = frame_indices(1000)
    assert idx[0] == 0 and idx[-1] == 999 and len(idx) == FRAMES
    assert list(frame_indices(3)) == [0, 1, 2]
    with pytest.raises(ValueError, match="no recorded trajectory"):
        from pipeline.evaluation.animation import trial_gif
        r = _result("cake", 0)
        r.t = np.zeros(0)
        trial_gif(r, "box", 0.2, 0.04, "/nonexistent/x.gif")


def test_the_report_embeds_the_gifs_of_the_mpc_stage(tmp_path):
    from test_report import make_run

    from pipeline.evaluation import report as rp

    params = load_params(PROJECT_ROOT, profiles=["test"])
    make_run(tmp_path, np.random.default_rng(0))
    write_trial_gifs([_result("cake", 0)], params, tmp_path / "plots" / "mpc" / "lstm_lr_c")
    md = rp.write_report(params, tmp_path, "reports").read_text()
    assert "![LSTM-lr-c: cake](lstm_lr_c_cake.gif)" in md and "eggplant.gif" not in md
    assert (tmp_path / "reports" / "lstm_lr_c_cake.gif").read_bytes() == (
        tmp_path / "plots" / "mpc" / "lstm_lr_c" / "cake.gif").read_bytes()
