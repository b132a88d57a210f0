"""The only place that touches Optuna's private API (pinned ``optuna>=5,<6`` in pyproject).

The worker loop (:mod:`pipeline.tune.runner`) runs trials with ``ask``/``tell`` and needs
three things ``Study.optimize`` does internally but Optuna does not expose:

* the study's storage (``study._storage``) and a trial's storage id (``trial._trial_id``);
* the heartbeat thread of a running trial (``optuna.storages._heartbeat``), so that a
  killed worker's trial is found stale and failed by the next worker;
* setting a trial back to WAITING (``BaseStorage.set_trial_state_values``, public on the
  storage but reached only through the private ``study._storage``).

``tests/test_tune_adapter.py`` checks each of these against the installed Optuna, so an
upgrade that changes them fails there, loudly, instead of somewhere in a study.
"""

from __future__ import annotations

import contextlib
from typing import ContextManager

import optuna
from optuna.storages import BaseStorage
from optuna.storages import _heartbeat
from optuna.trial import TrialState

SUPPORTED_MAJOR = 5  # pyproject: optuna>=5,<6


def storage_of(study: optuna.Study) -> BaseStorage:
    """The storage a study reads and writes."""
    return study._storage


def trial_id(trial: optuna.Trial) -> int:
    """The storage's id of a live trial (not its ``number``)."""
    return trial._trial_id


def heartbeat_enabled(study: optuna.Study) -> bool:
    """True when the study's storage records heartbeats (``RDBStorage(heartbeat_interval=...)``)."""
    return bool(_heartbeat.is_heartbeat_enabled(storage_of(study)))


def heartbeat(study: optuna.Study, trial: optuna.Trial) -> ContextManager[None]:
    """Record the trial's heartbeat in a thread while the block runs (a no-op when disabled)."""
    if not heartbeat_enabled(study):
        return contextlib.nullcontext()
    return _heartbeat.get_heartbeat_thread(trial_id(trial), storage_of(study))


def hand_back(study: optuna.Study, trial: optuna.Trial) -> None:
    """Return a just-asked trial to WAITING untouched (a later ``ask`` picks it up)."""
    storage_of(study).set_trial_state_values(trial_id(trial), TrialState.WAITING)


def fail_stale(study: optuna.Study) -> None:
    """Mark RUNNING trials without a recent heartbeat FAIL (killed workers' trials)."""
    if heartbeat_enabled(study):
        optuna.storages.fail_stale_trials(study)
