"""Train one model variant for every seed of ``train.seeds``.

    python stages/train.py NAME

Writes models/NAME/seed<s>/{model.pt,curve.csv} and plots/train/NAME/seed<s>/ (each seed's
DVCLive directory: metrics.json and plots/metrics/*.tsv, read by dvc exp show / dvc plots).
The seeds train in ``train.workers`` processes. A variant with ``velocity_lag: true`` (lstm_dl)
takes the lag of metrics/velocity_lag.json (the velocity_lag stage).
"""

import sys

import torch

from pipeline.config import load_params
from pipeline.errors import ArgumentParser, cli
from pipeline.models.lstm_dl import DEFAULT_VELOCITY_LAG, read_velocity_lag
from pipeline.models.train import train_seeds


@cli
def main() -> None:
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name", help="model variant (a key of params.models)")
    name = parser.parse_args().name
    params = load_params()
    torch.set_num_threads(params.train.num_threads)
    cfg = params.models.get(name)  # an unknown name: train_seeds says so
    lag = read_velocity_lag(DEFAULT_VELOCITY_LAG) if cfg is not None and cfg.velocity_lag else None  # the stage's
    results = train_seeds(params, name, "data/blocks", f"models/{name}", f"plots/train/{name}", velocity_lag=lag)
    for seed, r in results.items():
        print(f"{name} seed {seed}: val_loss (H={params.train.horizon}) {r['val_loss']:.4f} "
              f"after {r['epochs']} epochs in {r['seconds']:.1f} s"
              + (f"; prior's velocity lag c = {r['velocity_lag']}" if "velocity_lag" in r else ""))


if __name__ == "__main__":
    sys.exit(main())
