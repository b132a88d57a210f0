"""``python -m pipeline.tune {train,mpc} --model NAME`` / ``calibrate --object CLASS``: run (or resume) an Optuna study.

All input (params, model name, search space, prerequisites, storage) is checked before
anything is written; a problem is one line on stderr and exit code 2.  Progress is a line
per finished trial; the end prints a summary and exports the best parameters
(``optuna/<study>-best.yaml`` and ``optuna/<study>-best.sh``), ``--apply`` writes them into
``params.yaml``.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import optuna
from optuna.trial import FrozenTrial, TrialState

from pipeline.config import Params, ParamsError, load_params
from pipeline.errors import ArgumentParser, cli
from pipeline.tune.export import ExportError, apply_to_params, dvc_command, format_value, write_best
from pipeline.tune.objectives import OBJECTIVES, PREREQUISITES, PrerequisiteError
from pipeline.tune.runner import counts, run_worker
from pipeline.tune.spaces import KINDS, Space, SpaceError, default_space_file, load_space
from pipeline.tune.storage import (StorageError, default_storage_url, display_url, open_storage,
                                   probe)

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


class UsageError(RuntimeError):
    """Bad command-line input."""


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="python -m pipeline.tune", description=__doc__.split("\n\n")[0])
    p.add_argument("kind", choices=KINDS, help="train: lr / weight decay / gamma vs validation MSE; "
                   "mpc: cost weights vs closed-loop time to cut; "
                   "calibrate: a class's material constants vs the replay error of its recordings")
    p.add_argument("--model", help="the model variant (a key of params.yaml models; train and mpc)")
    p.add_argument("--object", help="the class whose material is calibrated (calibrate; its recordings are "
                   "data/recordings/<object>/*.npz)")
    p.add_argument("--n-trials", type=int, default=None,
                   help="finished trials the study should hold in total, over all workers and runs "
                        "(default: n_trials of the space file)")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds after which this worker starts no new trial")
    p.add_argument("--storage", default=None,
                   help="RDB URL (default sqlite:///optuna/<study>.db in the project); "
                        "postgresql://user@host:port/db for several machines")
    p.add_argument("--study", default=None, help="study name (default <kind>-<model>)")
    p.add_argument("--seed", type=int, default=None, help="TPE sampler seed (trial n samples with a seed derived from (seed, n))")
    p.add_argument("--space", type=Path, default=None, help="search-space file (default conf/tune/<kind>.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="extra params override for every trial (repeatable)")
    p.add_argument("--profile", dest="profiles", action="append", default=[], metavar="NAME",
                   help="merge conf/NAME.yaml onto params.yaml (repeatable), e.g. test")
    p.add_argument("--apply", action="store_true", help="write the best values into params.yaml")
    p.add_argument("--root", type=Path, default=Path("."), help="project root (default: cwd)")
    return p


def _short(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _print_trial(trial: FrozenTrial, study: optuna.Study) -> None:
    """One progress line per finished trial: number, state, value, params, best so far."""
    value = trial.value
    if value is None and trial.intermediate_values:
        value = trial.intermediate_values[max(trial.intermediate_values)]
    try:
        best = study.best_trial
        best_txt = f"best {best.value:.6g} (trial {best.number})"
    except ValueError:
        best_txt = "best -"
    params = " ".join(f"{k}={_short(v)}" for k, v in trial.params.items())
    vtxt = "-" if value is None else f"{value:.6g}"
    extra = ""
    if trial.state == TrialState.PRUNED:
        extra = f" at step {max(trial.intermediate_values) if trial.intermediate_values else '-'}"
    if trial.state == TrialState.FAIL:
        extra = f" ({trial.user_attrs.get('fail_reason', 'failed')})"
    if "success_rate" in trial.user_attrs:  # mpc: what the value is made of
        extra += f" (success {trial.user_attrs['success_rate']:.0%} of {trial.user_attrs.get('trials', '?')})"
    print(f"[tune] trial {trial.number:3d} {trial.state.name:8s} value {vtxt}{extra} | {best_txt} | {params}",
          flush=True)


def _check_n(n: Optional[int]) -> None:
    if n is not None and n < 1:
        raise UsageError(f"--n-trials: must be >= 1, got {n}")


def prepare(args: argparse.Namespace) -> Tuple[Path, Space, Params, Callable[[optuna.Trial], float], str, str]:
    """Check every input, cheapest first; nothing is written.  Returns (root, space, the
    budgeted base params, objective, study name, storage URL)."""
    _check_n(args.n_trials)
    if args.timeout is not None and args.timeout <= 0:
        raise UsageError(f"--timeout: must be > 0 seconds, got {args.timeout}")
    root: Path = args.root.resolve()
    base_overrides: List[str] = list(args.overrides)
    base = load_params(root, overrides=base_overrides, profiles=args.profiles)
    if args.kind == "calibrate":
        if args.object not in base.classes:
            raise UsageError(f"--object: '{args.object}' is not a class (have {', '.join(base.classes)})")
        args.model = args.object  # the study's target: the space's {object}, the default study name
    elif args.model not in base.models:
        raise UsageError(f"--model: '{args.model}' is not a model variant (have {', '.join(base.models)})")
    space_file = args.space if args.space is not None else default_space_file(root, args.kind)
    if not space_file.is_absolute():
        space_file = (Path.cwd() / space_file)
    space = load_space(space_file, args.kind, args.model, base, root, base_overrides, args.profiles)
    # the base the trials vary, with the budget applied (list entries are taken from it)
    budgeted = load_params(root, overrides=base_overrides + space.budget_overrides(), profiles=args.profiles)
    PREREQUISITES[args.kind](root, args.model)  # cheap checks before the heavy imports
    study_name = args.study or f"{args.kind}-{args.model}"
    url = args.storage or default_storage_url(root, study_name)
    probe(url)
    objective = OBJECTIVES[args.kind](space, root, budgeted, base_overrides, args.profiles)
    return root, space, budgeted, objective, study_name, url


def summarize(study: optuna.Study) -> Dict[str, Any]:
    c = counts(study)
    out: Dict[str, Any] = {"study": study.study_name, "counts": c}
    try:
        best = study.best_trial
    except ValueError:
        return out
    out.update(best_value=best.value, best_trial=best.number, best_params=dict(best.params))
    return out


@cli
def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    for name in ("lightning.pytorch", "lightning.fabric"):
        logging.getLogger(name).setLevel(logging.WARNING)
    try:
        root, space, _budgeted, objective, study_name, url = prepare(args)
        storage = open_storage(url)
        study = optuna.create_study(
            study_name=study_name, storage=storage, load_if_exists=True, direction=space.direction,
            sampler=space.make_sampler(args.seed), pruner=space.make_pruner())
    except (ParamsError, SpaceError, PrerequisiteError, StorageError, UsageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if study.direction.name.lower() != space.direction:
        print(f"error: study '{study_name}' in {display_url(url)} has direction "
              f"{study.direction.name.lower()}, the space file says {space.direction}", file=sys.stderr)
        return EXIT_BAD_INPUT
    _record_setup(study, args, space)
    n_trials = args.n_trials or space.n_trials
    before = counts(study)
    print(f"[tune] study '{study_name}' in {display_url(url)}: {sum(before[s] for s in ('complete', 'pruned', 'fail'))}"
          f" of {n_trials} trials finished; tuning {', '.join(d.key for d in space.dimensions)}", flush=True)
    signal.signal(signal.SIGTERM, _interrupt)  # `kill` stops like Ctrl-C: the trial is recorded
    try:
        worker = run_worker(study, objective, n_trials, timeout_s=args.timeout, seed=args.seed,
                            make_sampler=space.make_sampler, on_trial=_print_trial)
    except KeyboardInterrupt:
        print("[tune] interrupted; finished trials are stored, re-run the command to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    if worker.stopped_by == "timeout":
        print(f"[tune] --timeout {args.timeout:g} s reached; this worker starts no more trials", flush=True)
    summary = summarize(study)
    c = summary["counts"]
    running = f", {c['running']} running" if c["running"] else ""
    print(f"[tune] {study_name}: {c['complete']} complete, {c['pruned']} pruned, {c['fail']} failed"
          f"{running} (this worker ran {len(worker.ran)})")
    if "best_value" not in summary:
        print("[tune] no complete trial yet: nothing to export")
        return 0
    print(f"[tune] best value {summary['best_value']:.6g} (trial {summary['best_trial']})")
    for k, v in summary["best_params"].items():
        print(f"[tune]   {k} = {format_value(v)}")
    values = dict(summary["best_params"])
    try:
        frag, cmd = write_best(root, study_name, values, summary["best_value"])
        print(f"[tune] wrote {frag.relative_to(root)} and {cmd.relative_to(root)}")
        print(f"[tune] apply with: {dvc_command(values)}")
        if args.apply:
            for line in apply_to_params(root, values):
                print(f"[tune] params.yaml {line}")
    except ExportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _record_setup(study: optuna.Study, args: argparse.Namespace, space: Space) -> None:
    """Store what the study tunes (for the dashboard; a resumed run with another space warns)."""
    setup = {"kind": args.kind, "model": args.model, "space": {d.key: [d.type, d.low, d.high, d.log, list(d.choices)]
                                                            for d in space.dimensions},
             "budget": space.budget, "overrides": list(args.overrides), "profiles": list(args.profiles)}
    old = study.user_attrs.get("setup")
    if old is None:
        study.set_user_attr("setup", setup)
    elif json.dumps(old, sort_keys=True) != json.dumps(setup, sort_keys=True):
        print("[tune] warning: this study was started with another space/budget/overrides; "
              "its trials are not all comparable", file=sys.stderr)
