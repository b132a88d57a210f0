"""Prediction error of one model variant (or the constant-velocity baseline).

    python stages/evaluate.py NAME                      # every seed of models/NAME
    python stages/evaluate.py --baseline const_velocity

Writes metrics/evaluate/<name>.json and plots/evaluate/<name>.csv.
"""

import argparse
import sys

import torch

from pipeline.config import load_params
from pipeline.errors import ArgumentParser, cli
from pipeline.evaluation.horizon import BASELINES, evaluate_variant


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
    metrics = evaluate_variant(
        params, name, "data/blocks", "models", f"metrics/evaluate/{name}.json", f"plots/evaluate/{name}.csv"
    )
    key = f"test_mse_h{params.evaluate.test_horizon}_mm2"
    print(f"{name}: test MSE (H={params.evaluate.test_horizon}) {metrics[key]} mm^2")


if __name__ == "__main__":
    sys.exit(main())
