"""Prediction error and candidate ranking of one model variant (or a baseline).

    python stages/evaluate.py NAME                      # every seed of models/NAME
    python stages/evaluate.py --baseline const_velocity
    python stages/evaluate.py --baseline damping_law    # u = Ka (f_s - f_r), the trial's Ka
    python stages/evaluate.py --baseline damping_law_lagged      # block h gets block h-1's f_r
    python stages/evaluate.py --baseline damping_law_identified  # Ka per window, metrics/velocity_lag.json's lag

Writes metrics/evaluate/<name>.json and plots/evaluate/<name>.csv; the ranking Spearman
uses data/ranking/states.npz (the ranking stage) when it exists.
"""

import argparse
import sys
from pathlib import Path

import torch

from pipeline.config import load_params
from pipeline.errors import ArgumentParser, cli
from pipeline.evaluation.horizon import BASELINES, evaluate_variant
from pipeline.models.lstm_dl import DEFAULT_VELOCITY_LAG, read_velocity_lag


@cli
def main() -> None:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("name", nargs="?", help="model variant (a key of params.models)")
    group.add_argument("--baseline", choices=BASELINES, help="evaluate a baseline predictor instead")
    args = parser.parse_args()
    name = args.baseline or args.name
    params = load_params()
    torch.set_num_threads(params.train.num_threads)
    states = Path("data/ranking/states.npz")
    lag = read_velocity_lag(DEFAULT_VELOCITY_LAG) if name == "damping_law_identified" else None  # the velocity_lag stage's
    metrics = evaluate_variant(
        params, name, "data/blocks", "models", f"metrics/evaluate/{name}.json", f"plots/evaluate/{name}.csv",
        ranking_states=states if states.exists() else None, velocity_lag=lag,
    )
    key = f"test_mse_h{params.evaluate.test_horizon}_mm2"
    print(f"{name}: test MSE (H={params.evaluate.test_horizon}) {metrics[key]} mm^2; "
          f"per regime {metrics.get('test_mse_mm2')}; ranking Spearman {metrics.get('ranking_spearman')}")


if __name__ == "__main__":
    sys.exit(main())
