"""The worker loop: finish trials of one study until it holds exactly ``n_trials``.

``n_trials`` counts the study's trials in total (COMPLETE + PRUNED + FAIL, across every
worker and every earlier run), not trials of this process; re-running a finished study
does nothing.  Several workers (processes, machines) can share one RDB storage:

1. before asking, a worker counts the study's finished and RUNNING trials and stops at
   ``n_trials``;
2. it asks for a trial (Optuna numbers trials under a row lock on the study, so numbers
   are unique and every lower-numbered trial is already visible);
3. if the trials ranked before it (finished or running, lower number) already fill
   ``n_trials``, it lost the race for the last slot: it hands the trial back (state
   WAITING, no parameters sampled, nothing run) and stops.  A later run that asks for
   more trials picks a WAITING trial up first.

So the study never finishes more than ``n_trials`` trials and no slot is lost: a worker
only stops when the slots are taken by trials that finish.  A worker killed hard leaves
its trial RUNNING; with heartbeats it is marked FAIL once stale (and so counts), by the
next worker that starts.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
import optuna
from optuna.trial import FrozenTrial, TrialState

from pipeline.tune import adapter  # Optuna's private API: only through this

COUNTED = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL, TrialState.RUNNING)
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)

Objective = Callable[[optuna.Trial], float]
Report = Callable[[FrozenTrial, optuna.Study], None]


@dataclass
class WorkerResult:
    """What one worker did."""

    ran: List[int] = field(default_factory=list)  # trial numbers this worker finished
    handed_back: Optional[int] = None  # a trial returned to WAITING (lost the last slot)
    stopped_by: str = "n_trials"  # n_trials | timeout


def counts(study: optuna.Study) -> Dict[str, int]:
    """Trials per state name (complete, pruned, fail, running, waiting)."""
    out = {s.name.lower(): 0 for s in (*FINISHED, TrialState.RUNNING, TrialState.WAITING)}
    for t in study.get_trials(deepcopy=False):
        out[t.state.name.lower()] = out.get(t.state.name.lower(), 0) + 1
    return out


def trial_seed(seed: int, number: int) -> int:
    """The sampler seed of trial ``number``: a hash of (seed, number), so trial numbers
    (unique across workers) never share a stream, even when workers share ``seed``."""
    return int(np.random.SeedSequence([seed, number]).generate_state(1)[0])


def _slots_taken(study: optuna.Study, below: Optional[int] = None) -> int:
    trials = study.get_trials(deepcopy=False, states=COUNTED)
    return sum(1 for t in trials if below is None or t.number < below)


def run_worker(study: optuna.Study, objective: Objective, n_trials: int,
               timeout_s: Optional[float] = None, seed: Optional[int] = None,
               make_sampler: Optional[Callable[[Optional[int]], optuna.samplers.BaseSampler]] = None,
               on_trial: Optional[Report] = None) -> WorkerResult:
    """Run trials of ``study`` until it holds ``n_trials`` (see the module docstring).

    ``seed`` and ``make_sampler``: trial ``n`` samples with ``make_sampler(trial_seed(seed, n))``,
    so a single worker is reproducible and parallel workers do not draw the same points.
    An exception in ``objective`` fails that trial (recorded, the loop goes on); a NaN or
    infinite value fails it too.  An interrupt (KeyboardInterrupt, SystemExit) fails the
    running trial and raises KeyboardInterrupt.
    """
    with warnings.catch_warnings():
        # heartbeats with ask/tell are what optimize() does internally; optuna flags them
        warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
        warnings.filterwarnings("ignore", message="Heartbeat of storage is supposed to be used")
        return _loop(study, objective, n_trials, timeout_s, seed, make_sampler, on_trial)


def _loop(study: optuna.Study, objective: Objective, n_trials: int, timeout_s: Optional[float],
          seed: Optional[int], make_sampler: Optional[Callable[[Optional[int]], optuna.samplers.BaseSampler]],
          on_trial: Optional[Report]) -> WorkerResult:
    result = WorkerResult()
    start = time.monotonic()
    while True:
        adapter.fail_stale(study)  # a killed worker's RUNNING trial -> FAIL
        if _slots_taken(study) >= n_trials:
            return result
        if timeout_s is not None and time.monotonic() - start >= timeout_s:
            result.stopped_by = "timeout"
            return result
        trial = study.ask()
        if _slots_taken(study, below=trial.number) >= n_trials:
            # lost the race for the last slot: give it back untouched (no params sampled)
            adapter.hand_back(study, trial)
            result.handed_back = trial.number
            return result
        if make_sampler is not None:
            # the sampler draws lazily at suggest time, so it can be set per trial here
            study.sampler = make_sampler(None if seed is None else trial_seed(seed, trial.number))
        state, value = _run_one(study, trial, objective)
        frozen = study.tell(trial, value, state=state, skip_if_finished=True)
        result.ran.append(frozen.number)
        if on_trial is not None:
            on_trial(frozen, study)


def _run_one(study: optuna.Study, trial: optuna.Trial, objective: Objective) -> Tuple[TrialState, Optional[float]]:
    with adapter.heartbeat(study, trial):
        try:
            value = float(objective(trial))
        except optuna.TrialPruned:
            return TrialState.PRUNED, None
        except (KeyboardInterrupt, SystemExit) as exc:
            # Lightning turns Ctrl-C during fit into sys.exit(1): either way the worker stops,
            # and the trial is recorded as failed rather than left RUNNING
            trial.set_user_attr("fail_reason", "interrupted")
            study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
            raise KeyboardInterrupt from exc
        except Exception as exc:  # noqa: BLE001 - a failed trial is data, the study goes on
            trial.set_user_attr("fail_reason", f"{type(exc).__name__}: {exc}"[:2000])
            return TrialState.FAIL, None
    if not math.isfinite(value):
        trial.set_user_attr("fail_reason", f"objective returned {value}")
        return TrialState.FAIL, None
    return TrialState.COMPLETE, value
