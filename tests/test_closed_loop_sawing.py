"""The closed loop end to end on the real simulator: data from the test profile's trials, a
trained LSTM-lr-c, and the MPC cutting a stiff object by sawing (slow: 0.5-3 min, by load)."""


import numpy as np
import pytest

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.data.collect import collect_class
from pipeline.data.preprocess import preprocess
from pipeline.evaluation.closed_loop import run_closed_loop
from pipeline.models.train import train_variant

STIFF = "eggplant"


@pytest.mark.slow
def test_a_trained_model_cuts_a_stiff_object_by_sawing(tmp_path):
    # the test profile's trials (20 s long, so they reach the board), more epochs than the profile
    # (which only checks the plumbing); measured: success after 17.9 s, 12 reversals, 4.4 mm lateral/mm
    params = load_params(PROJECT_ROOT, profiles=["test"], overrides=[
        "sim.collect_timeout_s=20.0", "train.horizon=3", "train.epochs_per_horizon=6", "train.final_epochs=12",
        "mpc.horizon=5", "mpc.timeout_s=60.0", "mpc.sampling.strokes=6"])
    for name in params.classes:
        collect_class(params, name, tmp_path / "data" / "trials" / name, progress=False)
    blocks = tmp_path / "data" / "blocks"
    preprocess(params, tmp_path / "data" / "trials", blocks)
    model_dir = tmp_path / "models" / "lstm_lr_c" / "seed0"
    train_variant(params, "lstm_lr_c", blocks, model_dir, seed=0, resume=False, cache_dir=tmp_path / "cache")
    (r,) = run_closed_loop(params, "mpc", model_dir, classes=[STIFF], trials_per_class=1, workers=1,
                           stats_path=blocks / "stats.json")
    assert r.outcome == "success", (r.outcome, r.p_z[-1], r.saw_reversals, float(np.abs(r.f_r_y).mean()), float(r.f_r_z.mean()))
    # sawing: strokes back and forth in contact, not one sweep
    assert r.saw_reversals >= 2, r.saw_reversals
    assert r.lateral_travel_per_mm is not None and r.lateral_travel_per_mm > 0.5
    assert np.abs(r.f_r_y).mean() > 2.0  # the lateral force was commanded, not dither
