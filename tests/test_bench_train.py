"""python -m pipeline.bench train at a small scale: every figure it reports, the optimizer's
A/B (csrc/adam.cpp's loop against torch's step) included."""

import argparse
import math

import pytest

from pipeline.bench import train as bench_train
from pipeline.models import optimizer


def _args(**kw) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_train.add_arguments(parser)
    args = parser.parse_args([])
    for k, v in kw.items():
        setattr(args, k, v)
    return args


def test_bench_train_reports_every_figure():
    r = bench_train.run(_args(scale=0.03, epochs=1, seeds=0))
    for key in ("epoch_s", "plain_epoch_s", "plain_epoch_s_torch_adam", "ms_per_step", "paper_training_min",
                "adam_step_ms_e1", "adam_step_ms_e1_torch", "adam_step_ms_e3", "adam_step_ms_e3_torch"):
        assert math.isfinite(r[key]) and r[key] > 0, key
    assert r["steps_per_epoch"] == -(-r["train_windows"] // r["batch_size"])
    assert r["adam_loop_epoch_speedup"] == pytest.approx(r["plain_epoch_s_torch_adam"] / r["plain_epoch_s"])
    for E in (1, 3):
        assert r[f"adam_loop_speedup_e{E}"] == pytest.approx(r[f"adam_step_ms_e{E}_torch"] / r[f"adam_step_ms_e{E}"])
    assert r["adam_loop"] == optimizer.kernel_exact()
    text = bench_train.describe(r)
    assert "optimizer step" in text and "with torch's Adam step" in text
