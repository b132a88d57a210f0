"""Closed-loop cutting trials with the MPC for one model variant, or a baseline controller.

    python stages/mpc.py NAME                    # MPC with models/NAME
    python stages/mpc.py --baseline tracking     # the tracking controller, collect.general_gains
    python stages/mpc.py --baseline oracle       # the planner scored by the simulator (slow)
    python stages/mpc.py --baseline push         # constant pushes f_r = (X stiffness, 0, F), F in mpc.push.forces
    python stages/mpc.py --baseline damping_law  # the MPC with the damping-law model (no learning)
    python stages/mpc.py --baseline damping_law_identified  # ... with Ka identified, the lag fitted (LSTM-DL's prior)

A model variant runs once per seed of train.seeds (models/NAME/seed<s>): mean ± std over seeds.

Writes metrics/mpc/<name>.json and plots/mpc/<name>/ (trajectories.csv, trials.json, and <class>.gif
of the first trial of every class of report.sawing_classes).
"""

import argparse
import json
import sys

import torch

from pipeline.config import load_params
from pipeline.errors import ArgumentParser, cli
from pipeline.evaluation.closed_loop import run_mpc_stage, run_push_stage


@cli
def main() -> None:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("name", nargs="?", help="model variant (a key of params.models)")
    group.add_argument("--baseline", choices=("tracking", "oracle", "push", "damping_law", "damping_law_identified"), help="run a baseline controller instead")
    args = parser.parse_args()
    params = load_params()
    if args.name is not None and args.name not in params.models:
        parser.error(f"models.{args.name}: no such model variant (known: {', '.join(params.models)})")
    torch.set_num_threads(params.train.num_threads)
    if args.baseline == "push":
        metrics = run_push_stage(params)
        print(f"push: best force per class {json.dumps(metrics['best_force'], sort_keys=True)}")
        return
    name = args.baseline or args.name
    metrics = run_mpc_stage(params, name, controller=args.baseline or "mpc")
    print(f"{name}: {json.dumps(metrics['overall'])}")


if __name__ == "__main__":
    sys.exit(main())
