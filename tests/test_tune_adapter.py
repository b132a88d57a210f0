"""Optuna's private API that the worker loop needs, checked against the installed Optuna.

Every use of it goes through :mod:`pipeline.tune.adapter`; if an Optuna release renames or
changes one of these, a test here fails with the name of what changed.
"""

from __future__ import annotations

import inspect
import re
import time
from importlib import metadata

import optuna
import pytest
from optuna.trial import TrialState

from pipeline.config import PROJECT_ROOT
from pipeline.tune import adapter
from pipeline.tune.storage import open_storage


def test_installed_optuna_is_in_the_pinned_range():
    major = int(metadata.version("optuna").split(".")[0])
    assert major == adapter.SUPPORTED_MAJOR, f"optuna {metadata.version('optuna')}: the adapter supports " \
                                             f"{adapter.SUPPORTED_MAJOR}.x; re-check pipeline/tune/adapter.py"
    pin = re.search(r'"optuna>=([\d.]+),<(\d+)"', (PROJECT_ROOT / "pyproject.toml").read_text())
    assert pin, "pyproject.toml: optuna has no major-version range"
    assert int(pin.group(1).split(".")[0]) == adapter.SUPPORTED_MAJOR == int(pin.group(2)) - 1


def test_private_names_exist_with_the_expected_signatures():
    from optuna.storages import _heartbeat

    assert "storage" in inspect.signature(_heartbeat.is_heartbeat_enabled).parameters, \
        "optuna.storages._heartbeat.is_heartbeat_enabled(storage) changed"
    assert list(inspect.signature(_heartbeat.get_heartbeat_thread).parameters)[:2] == ["trial_id", "storage"], \
        "optuna.storages._heartbeat.get_heartbeat_thread(trial_id, storage) changed"
    assert callable(getattr(optuna.storages, "fail_stale_trials", None)), "optuna.storages.fail_stale_trials gone"
    study = optuna.create_study()
    assert isinstance(study._storage, optuna.storages.BaseStorage), "Study._storage changed"
    trial = study.ask()
    assert isinstance(trial._trial_id, int), "Trial._trial_id changed"


@pytest.fixture
def rdb_study(tmp_path):
    storage = open_storage(f"sqlite:///{tmp_path / 's.db'}")
    return optuna.create_study(study_name="s", storage=storage)


def test_heartbeat_is_recorded_while_a_trial_runs(rdb_study):
    study = rdb_study
    assert adapter.heartbeat_enabled(study)
    trial = study.ask()
    storage = adapter.storage_of(study)
    with adapter.heartbeat(study, trial):
        time.sleep(0.2)
    adapter.fail_stale(study)  # a fresh heartbeat: not stale
    assert storage.get_trial(adapter.trial_id(trial)).state == TrialState.RUNNING


def test_hand_back_sets_waiting_and_a_later_ask_takes_it(rdb_study):
    study = rdb_study
    trial = study.ask()
    adapter.hand_back(study, trial)
    assert study.get_trials()[0].state == TrialState.WAITING
    again = study.ask()
    assert again.number == trial.number


def test_stale_trials_of_a_killed_worker_fail(tmp_path):
    storage = optuna.storages.RDBStorage(f"sqlite:///{tmp_path / 's.db'}", heartbeat_interval=1, grace_period=1)
    study = optuna.create_study(study_name="s", storage=storage)
    trial = study.ask()
    with adapter.heartbeat(study, trial):  # one beat, then the "worker" dies
        pass
    time.sleep(2.5)
    adapter.fail_stale(study)
    assert study.get_trials()[0].state == TrialState.FAIL
