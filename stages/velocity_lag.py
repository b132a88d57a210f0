"""DVC stage `velocity_lag`: the arm's velocity lag c, fitted once on the training split.

The identified damping law (LSTM-DL's prior, and the `damping_law_identified` baselines)
lets the knife's step follow the command through s_n = c s_{n-1} + (1 - c) dt u_{n-1}. The
lag belongs to the robot, not to a model or a seed: one number per data set
(pipeline/models/lstm_dl.py, fit_velocity_lag). The train, evaluate and mpc stages read it
here instead of each fitting it again.

Writes metrics/velocity_lag.json: velocity_lag (c), time_constant_ms (-dt / ln c), fit_windows.
"""

import sys
from pathlib import Path

import torch

from pipeline.atomic import atomic_write_json
from pipeline.config import load_params
from pipeline.errors import ArgumentParser, cli
from pipeline.models.lstm_dl import DEFAULT_VELOCITY_LAG, fit_split_velocity_lag


@cli
def main() -> None:
    ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    params = load_params()
    torch.set_num_threads(params.train.num_threads)  # the number of the train stage's own fit
    record = fit_split_velocity_lag(Path("data/blocks"), params.preprocess.history_blocks, params.train.horizon,
                                    1.0 / params.sim.control_hz)
    atomic_write_json(DEFAULT_VELOCITY_LAG, record)
    print(f"velocity lag c = {record['velocity_lag']} (tau = {record['time_constant_ms']} ms), "
          f"fitted on {record['fit_windows']} training windows")


if __name__ == "__main__":
    sys.exit(main())
