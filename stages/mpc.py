"""Closed-loop cutting trials with the MPC for one model variant, or a baseline controller.

    python stages/mpc.py NAME                    # MPC with models/NAME
    python stages/mpc.py --baseline tracking     # the tracking controller, collect.general_gains
    python stages/mpc.py --baseline oracle       # the planner scored by the simulator (slow)

Writes metrics/mpc/<name>.json and plots/mpc/<name>/ (trajectories.csv, trials.json, and <class>.gif
of the first trial of every class of report.sawing_classes).
"""

import argparse
import json

import torch

from pipeline.config import load_params
from pipeline.evaluation.closed_loop import run_mpc_stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("name", nargs="?", help="model variant (a key of params.models)")
    group.add_argument("--baseline", choices=("tracking", "oracle"), help="run a baseline controller instead")
    args = parser.parse_args()
    params = load_params()
    if args.name is not None and args.name not in params.models:
        parser.error(f"models.{args.name}: no such model variant (known: {', '.join(params.models)})")
    torch.set_num_threads(params.train.num_threads)
    name = args.baseline or args.name
    metrics = run_mpc_stage(params, name, controller=args.baseline or "mpc")
    print(f"{name}: {json.dumps(metrics['overall'])}")


if __name__ == "__main__":
    main()
