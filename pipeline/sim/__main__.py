"""``python -m pipeline.sim trial --object CLASS [--no-saw] [--seed N] [--set key=value ...] [--gui] [--render FILE.gif]``
``python -m pipeline.sim replay TRIAL.npz [--object CLASS] [--json] [--plot out.png] [--set key=value ...]``

``python -m pipeline.sim tracking [--object CLASS ...] [--no-saw] [--timeout S] [--json] [--set key=value ...]``

``trial`` runs one tracking trial with the class's gains on a sampled object and prints one
JSON object (outcome, time to the board, peak force, mean descent, max torque ratio, ...).
``tracking`` runs the tracking controller at each class's own gains on the closed loop's
objects (``mpc.trials_per_class`` per class) and prints docs/materials.md's table (or JSON).
``replay`` drives the simulated knife with a real recording's f_r(t) and Ka
(pipeline/data/replay.py) and prints one JSON object ``{real, sim, rmse_p_z_mm, rmse_f_z_n}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import List, Optional

import numpy as np

from pipeline.config import PROJECT_ROOT, ParamsError, load_params
from pipeline.errors import ArgumentParser, cli


def _parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="python -m pipeline.sim", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("trial", help="run one tracking trial and print its summary as JSON")
    t.add_argument("--object", required=True, help="class name (a key of classes: in params.yaml)")
    t.add_argument("--no-saw", action="store_true", help="descend without sawing")
    t.add_argument("--seed", type=int, default=0, help="seed of the object's size and the sensor noise")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="params override (repeatable)")
    t.add_argument("--gui", action="store_true", help="show the pybullet GUI")
    t.add_argument("--render", metavar="FILE.gif", help="write an animated GIF (CPU renderer, a frame every 0.1 s)")
    t.add_argument("--root", default=str(PROJECT_ROOT), help="project root holding params.yaml")
    k = sub.add_parser("tracking", help="the tracking controller at each class's gains on the MPC's objects")
    k.add_argument("--object", action="append", metavar="CLASS", help="a class (repeatable; default: every class)")
    k.add_argument("--no-saw", action="store_true", help="descend without sawing")
    k.add_argument("--timeout", type=float, default=60.0, metavar="S", help="simulated seconds per trial (default 60)")
    k.add_argument("--json", action="store_true", help="print the per-class summary as JSON instead of the table")
    k.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="params override (repeatable)")
    k.add_argument("--root", default=str(PROJECT_ROOT), help="project root holding params.yaml")
    r = sub.add_parser("replay", help="replay a real recording's f_r(t) and Ka in the simulator")
    r.add_argument("trial_file", metavar="TRIAL.npz", help="a trial imported with python -m pipeline.recordings import")
    r.add_argument("--object", help="class to simulate (default: the recording's class)")
    r.add_argument("--json", action="store_true", help="print the JSON object on one line (default: indented)")
    r.add_argument("--plot", metavar="OUT.png", help="write p_z(t) and f_z(t), real vs simulated")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="params override (repeatable)")
    r.add_argument("--root", default=str(PROJECT_ROOT), help="project root holding params.yaml")
    return parser


def _replay(args: argparse.Namespace, params) -> int:
    from pipeline.data.trial import TrialFormatError, load_trial
    from pipeline.data import replay

    if args.plot and not args.plot.lower().endswith(".png"):
        print(f"error: --plot {args.plot}: the file must end in .png", file=sys.stderr)
        return 2
    try:
        trial = load_trial(args.trial_file)
        name = args.object or trial.object_class
        if name not in params.classes:
            raise ValueError(f"classes.{name}: no such class for {args.trial_file} "
                             f"(have {', '.join(params.classes)}); use --object")
        replay.recording_ka(trial, args.trial_file)
    except (TrialFormatError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        r = replay.run_replay(params, trial, name, where=args.trial_file)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = replay.compare(r)
    if args.plot:
        from pipeline.evaluation.figures import replay_figure

        replay_figure(r, args.plot)
        out["plot"] = args.plot
    print(json.dumps(out, sort_keys=True, indent=None if args.json else 2))
    return 0


def _tracking(args: argparse.Namespace, params) -> int:
    from pipeline.evaluation.class_gains import class_gain_summary, markdown_table

    unknown = [c for c in args.object or [] if c not in params.classes]
    if unknown:
        print(f"error: classes.{unknown[0]}: no such class (have {', '.join(params.classes)})", file=sys.stderr)
        return 2
    if not args.timeout > 0:
        print(f"error: --timeout {args.timeout}: must be > 0 simulated seconds", file=sys.stderr)
        return 2
    summary = class_gain_summary(params, args.object, saw=not args.no_saw, timeout_s=args.timeout)
    print(json.dumps(summary, sort_keys=True) if args.json else markdown_table(summary), end="\n" if args.json else "")
    return 0


@cli
def main(argv: Optional[List[str]] = None) -> int:
    args = _parser().parse_args(argv)
    try:
        params = load_params(args.root, overrides=args.set)
    except ParamsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.command == "replay":
        return _replay(args, params)
    if args.command == "tracking":
        return _tracking(args, params)
    if args.object not in params.classes:
        print(f"error: classes.{args.object}: no such class (have {', '.join(params.classes)})", file=sys.stderr)
        return 2
    if args.render and not args.render.lower().endswith(".gif"):
        print(f"error: --render {args.render}: the file must end in .gif", file=sys.stderr)
        return 2
    # Imported here so a bad command line fails fast, before pybullet starts.
    from pipeline.sim.env import CuttingEnv
    from pipeline.sim.objects import sample_size
    from pipeline.data.tracking import run_tracking_trial

    cls = params.classes[args.object]
    size = sample_size(cls, np.random.default_rng(args.seed))
    with CuttingEnv(params.sim, gui=args.gui) as env:
        recorder = None
        if args.render:
            from pipeline.sim.render import GifRecorder

            recorder = GifRecorder(env.client, (params.sim.knife_x, params.sim.knife_y, env.board_z + 0.04))
        trial = run_tracking_trial(params, args.object, cls.gains.cls, size, args.seed, saw=not args.no_saw,
                                   env=env, on_step=(lambda o: recorder.maybe_grab(o.t)) if recorder else None)
        if recorder is not None:
            recorder.save(args.render)
    m = trial.meta
    out = {k: m[k] for k in ("class", "outcome", "time_to_board_s", "peak_force_z_n", "mean_descent_mm_s",
                             "max_torque_ratio", "seed", "saw", "size")}
    out["steps"] = len(trial)
    out["duration_s"] = float(trial.t[-1])
    if args.render:
        out["render"] = args.render
    print(json.dumps(out, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
