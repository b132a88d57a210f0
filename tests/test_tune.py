"""``python -m pipeline.tune``: spaces, bad input, the worker loop, real train studies
(pruning, resume, exact trial counts with two worker processes on SQLite) and exporting /
applying the best parameters."""

from __future__ import annotations

import io
import math
import os
import shlex
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import List

import optuna
import pytest
import yaml
from optuna.trial import TrialState

from conftest import make_blocks_dir
from pipeline.config import PROJECT_ROOT, load_params, to_dict
from pipeline.tune.cli import main
from pipeline.tune.export import (ExportError, apply_to_params, dvc_command, format_value, nested_fragment,
                                  round_trip_yaml, write_best)
from pipeline.tune.runner import run_worker
from pipeline.tune.spaces import SpaceError, load_space, to_overrides


def make_project(root: Path, blocks: bool = True) -> Path:
    """A project copy: params.yaml, conf/ (test profile, tune spaces) and tiny blocks."""
    root.mkdir(parents=True, exist_ok=True)
    shutil.copy(PROJECT_ROOT / "params.yaml", root / "params.yaml")
    shutil.copytree(PROJECT_ROOT / "conf", root / "conf")
    if blocks:
        make_blocks_dir(root / "data", trials={"train": 3, "val": 2, "test": 1}, blocks_per_trial=20)
    return root


@pytest.fixture
def project(tmp_path: Path) -> Path:
    return make_project(tmp_path / "proj")


def write_space(path: Path, body: str) -> Path:
    path.write_text(textwrap.dedent(body))
    return path


def tune(project: Path, *args: str) -> int:
    return main(["--root", str(project), "--profile", "test", *args])


def finished(storage: str, study: str) -> List[optuna.trial.FrozenTrial]:
    s = optuna.load_study(study_name=study, storage=storage)
    return s.get_trials(states=(TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL))


# ------------------------------------------------------------------ spaces and bad input
@pytest.mark.parametrize("entry, message", [
    ("models.{model}.lr: {type: gaussian, low: 1.0e-5, high: 1.0e-3}", "type 'gaussian' is not one of"),
    ("models.{model}.lr: {type: float, low: 1.0e-3, high: 1.0e-5}", "low (0.001) must be below high"),
    ("models.{model}.learning_rate: {type: float, low: 1.0e-5, high: 1.0e-3}", "is not a params key"),
    ("models.{model}.lr: {type: float, low: 0.0, high: 1.0e-3}", "is not valid params"),
    ("models.{model}.lr: {type: float, low: 1.0e-5, high: 1.0e-3, scale: 2}", "unknown field(s) ['scale']"),
])
def test_malformed_space_is_one_clear_error_and_writes_nothing(project, capsys, entry, message):
    space = write_space(project / "bad.yaml", f"direction: minimize\nspace:\n  {entry}\n")
    before = sorted(p.relative_to(project) for p in project.rglob("*"))
    assert tune(project, "train", "--model", "lstm", "--space", str(space)) == 2
    err = capsys.readouterr().err
    assert str(space) in err and message in err and "Traceback" not in err
    assert err.count("\n") == 1
    assert sorted(p.relative_to(project) for p in project.rglob("*")) == before


def test_space_loads_per_arch_and_skips_unset_gamma(project):
    base = load_params(project, profiles=["test"])
    path = project / "conf" / "tune" / "train.yaml"
    lr_c = load_space(path, "train", "lstm_lr_c", base, project, profiles=["test"])
    assert [d.key for d in lr_c.dimensions] == [
        "models.lstm_lr_c.lr", "models.lstm_lr_c.weight_decay", "models.lstm_lr_c.gamma"]
    plain = load_space(path, "train", "lstm", base, project, profiles=["test"])
    assert [d.key for d in plain.dimensions] == ["models.lstm.lr", "models.lstm.weight_decay"]
    rnn = load_space(path, "train", "rnn", base, project, profiles=["test"])
    assert {d.key for d in rnn.dimensions} == {f"models.rnn.stages.{i}.{k}" for i in range(3)
                                               for k in ("lr", "weight_decay")}
    mpc = load_space(project / "conf" / "tune" / "mpc.yaml", "mpc", "lstm", base, project, profiles=["test"])
    assert {d.key.split(".")[-1] for d in mpc.dimensions} == {"c_cut", "c_cut_linear", "c_saw", "c_v", "d", "eps", "strokes"}


def test_budget_key_must_be_a_params_key(project):
    base = load_params(project, profiles=["test"])
    space = write_space(project / "b.yaml", """\
        budget: {train.epochz: 3}
        space:
          models.{model}.lr: {type: float, low: 1.0e-5, high: 1.0e-3, log: true}
        """)
    with pytest.raises(SpaceError, match=r"budget entry 'train.epochz': not a params key"):
        load_space(space, "train", "lstm", base, project, profiles=["test"])


def test_list_entries_override_one_stage_and_keep_the_rest(project):
    base = load_params(project, profiles=["test"])
    overrides = to_overrides({"models.rnn.stages.1.lr": 3.5e-4, "models.lstm.lr": 2e-3}, base)
    p = load_params(project, overrides=overrides, profiles=["test"])
    rnn, base_rnn = p.models["rnn"], base.models["rnn"]
    assert rnn.stages[1].lr == 3.5e-4 and p.models["lstm"].lr == 2e-3
    assert rnn.stages[0] == base_rnn.stages[0] and rnn.stages[2] == base_rnn.stages[2]
    assert rnn.stages[1].weight_decay == base_rnn.stages[1].weight_decay
    assert rnn.stages[1].epochs == base_rnn.stages[1].epochs == 1  # the test profile's


def test_unknown_model_and_missing_blocks(project, tmp_path, capsys):
    assert tune(project, "train", "--model", "transformer") == 2
    err = capsys.readouterr().err
    assert "--model: 'transformer' is not a model variant" in err and "lstm_lr_c" in err
    bare = make_project(tmp_path / "bare", blocks=False)
    assert tune(bare, "train", "--model", "lstm") == 2
    assert "run `dvc repro preprocess` first" in capsys.readouterr().err
    assert tune(bare, "mpc", "--model", "lstm") == 2
    assert "models/lstm: no trained model" in capsys.readouterr().err
    assert not (project / "optuna").exists() and not (bare / "optuna").exists()


def test_unreachable_postgres_is_exit_2_without_traceback(project, capsys):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"postgresql://tune:secret@127.0.0.1:{port}/tune"
    assert tune(project, "train", "--model", "lstm", "--storage", url) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --storage: cannot reach postgresql://tune:***@127.0.0.1:{port}/tune")
    assert "secret" not in err and err.count("\n") == 1
    assert tune(project, "train", "--model", "lstm", "--storage", "mysql://u@h/db") == 2
    assert "use sqlite:///FILE or postgresql://" in capsys.readouterr().err
    assert not (project / "optuna").exists()


# ------------------------------------------------------------------ the worker loop
def test_failed_and_nan_trials_are_recorded_and_the_study_goes_on(tmp_path):
    storage = f"sqlite:///{tmp_path / 's.db'}"
    study = optuna.create_study(study_name="s", storage=storage)

    def objective(trial):
        x = trial.suggest_float("x", -1, 1)
        if trial.number == 1:
            raise RuntimeError("loss is NaN at epoch 3")
        return float("nan") if trial.number == 2 else x * x

    seen = []
    result = run_worker(study, objective, 4, on_trial=lambda t, s: seen.append((t.number, t.state)))
    assert seen == [(0, TrialState.COMPLETE), (1, TrialState.FAIL), (2, TrialState.FAIL), (3, TrialState.COMPLETE)]
    assert result.ran == [0, 1, 2, 3]
    assert "loss is NaN" in study.trials[1].user_attrs["fail_reason"]
    # re-running a full study does nothing more
    assert run_worker(study, objective, 4).ran == []
    assert len(study.trials) == 4


def test_a_worker_that_loses_the_last_slot_hands_its_trial_back(tmp_path):
    storage = f"sqlite:///{tmp_path / 's.db'}"
    study = optuna.create_study(study_name="s", storage=storage)
    rival = optuna.load_study(study_name="s", storage=storage)  # another worker on the storage
    own_ask = study.ask

    def racing_ask(*args, **kwargs):
        if len(study.get_trials()) == 2:  # the rival asks between our count and our ask
            rival.ask()
        return own_ask(*args, **kwargs)

    study.ask = racing_ask
    calls = []

    def objective(trial):
        calls.append(trial.number)
        return trial.suggest_float("x", 0, 1)

    result = run_worker(study, objective, 3)
    # 0 and 1 ran here; the rival's trial 2 holds the last slot, so trial 3 is handed back
    assert calls == [0, 1] and result.handed_back == 3
    states = [t.state for t in study.get_trials()]
    assert states == [TrialState.COMPLETE, TrialState.COMPLETE, TrialState.RUNNING, TrialState.WAITING]
    assert study.trials[3].params == {}  # nothing was sampled or run for it
    # a later run asking for one more trial takes the waiting one first
    study.ask = own_ask
    assert run_worker(study, objective, 4).ran == [3]


@pytest.mark.parametrize("interrupt", [KeyboardInterrupt, SystemExit])  # Lightning: Ctrl-C -> sys.exit(1)
def test_an_interrupted_run_keeps_its_trials_and_resumes(tmp_path, interrupt):
    storage = f"sqlite:///{tmp_path / 's.db'}"
    study = optuna.create_study(study_name="s", storage=storage)

    def interrupted(trial):
        if trial.number == 2:
            raise interrupt(1)
        return trial.suggest_float("x", 0, 1)

    with pytest.raises(KeyboardInterrupt):
        run_worker(study, interrupted, 5)
    stored = optuna.load_study(study_name="s", storage=storage)
    assert [t.state for t in stored.trials] == [TrialState.COMPLETE, TrialState.COMPLETE, TrialState.FAIL]
    assert stored.trials[2].user_attrs["fail_reason"] == "interrupted"
    assert run_worker(stored, lambda t: t.suggest_float("x", 0, 1), 5).ran == [3, 4]


def test_timeout_stops_starting_new_trials(tmp_path):
    import time

    study = optuna.create_study(study_name="s", storage=f"sqlite:///{tmp_path / 's.db'}")

    def objective(trial):
        time.sleep(0.3)
        return trial.suggest_float("x", 0, 1)

    result = run_worker(study, objective, 50, timeout_s=0.5)
    assert result.stopped_by == "timeout" and 1 <= len(result.ran) <= 3
    assert len(study.get_trials(states=(TrialState.COMPLETE,))) == len(result.ran)


RACE_WORKER = """
import sys, optuna
from pipeline.tune.runner import run_worker
from pipeline.tune.storage import open_storage
study = optuna.create_study(study_name="race", storage=open_storage(sys.argv[1]), load_if_exists=True)
run_worker(study, lambda t: t.suggest_float("x", 0, 1), int(sys.argv[2]), seed=0,
           make_sampler=lambda s: optuna.samplers.RandomSampler(seed=s))
"""


def race_workers(url: str, n: int, workers: int = 4) -> List[optuna.trial.FrozenTrial]:
    """``workers`` processes on one study with an instant objective (all time in the race
    for slots), the same seed each; returns the study's trials."""
    from pipeline.tune.storage import normalize_url

    procs = [subprocess.Popen([sys.executable, "-c", RACE_WORKER, url, str(n)], stderr=subprocess.PIPE, text=True)
             for _ in range(workers)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err[-3000:]
    return optuna.load_study(study_name="race", storage=normalize_url(url)).get_trials()


def test_racing_worker_processes_on_sqlite_finish_exactly_n(tmp_path):
    trials = race_workers(f"sqlite:///{tmp_path / 'race.db'}", 30)
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    assert len(done) == 30 and sorted(t.number for t in done) == list(range(30))
    assert all(t.state == TrialState.WAITING for t in trials if t.number >= 30)  # handed back
    assert len({t.params["x"] for t in done}) == 30  # same --seed, still no repeated point


# ------------------------------------------------------------------ real train studies
def test_train_study_runs_resumes_and_exports(project, capsys):
    assert tune(project, "train", "--model", "lstm_lr_c", "--n-trials", "2", "--seed", "3") == 0
    out = capsys.readouterr().out
    assert out.count("COMPLETE value") == 2 and "best value" in out
    storage = f"sqlite:///{project / 'optuna' / 'train-lstm_lr_c.db'}"
    trials = finished(storage, "train-lstm_lr_c")
    assert [t.state for t in trials] == [TrialState.COMPLETE] * 2
    assert all(math.isfinite(t.value) and t.value > 0 for t in trials)
    assert set(trials[0].params) == {"models.lstm_lr_c.lr", "models.lstm_lr_c.weight_decay", "models.lstm_lr_c.gamma"}
    # the fragment holds exactly the best values, nested; the command applies them
    best = min(trials, key=lambda t: t.value)
    frag = yaml.safe_load((project / "optuna" / "train-lstm_lr_c-best.yaml").read_text())
    assert frag == {"models": {"lstm_lr_c": {k.split(".")[-1]: v for k, v in best.params.items()}}}
    assert (project / "optuna" / "train-lstm_lr_c-best.sh").read_text().strip().endswith(dvc_command(best.params))
    # the same command again: the study is complete, nothing more runs
    assert tune(project, "train", "--model", "lstm_lr_c", "--n-trials", "2") == 0
    assert "COMPLETE value" not in capsys.readouterr().out
    assert len(finished(storage, "train-lstm_lr_c")) == 2
    # a larger budget resumes the same study
    assert tune(project, "train", "--model", "lstm_lr_c", "--n-trials", "3") == 0
    assert len(finished(storage, "train-lstm_lr_c")) == 3


def test_unpromising_trials_are_pruned_through_lightning(project, capsys):
    space = write_space(project / "prune.yaml", """\
        pruner: {type: median, n_startup_trials: 1, n_warmup_steps: 0}
        budget: {train.final_epochs: 3}
        space:
          models.{model}.lr: {type: float, low: 1.0e-7, high: 1.0e-2, log: true}
        """)
    storage = f"sqlite:///{project / 'prune.db'}"
    study = optuna.create_study(study_name="p", storage=storage)
    study.enqueue_trial({"models.lstm.lr": 1.0e-2})  # learns: the median to beat
    study.enqueue_trial({"models.lstm.lr": 1.0e-7})  # cannot learn in 3 epochs
    assert tune(project, "train", "--model", "lstm", "--space", str(space), "--storage", storage,
                "--study", "p", "--n-trials", "2") == 0
    t0, t1 = optuna.load_study(study_name="p", storage=storage).trials
    assert t0.state == TrialState.COMPLETE and len(t0.intermediate_values) == 4  # 1 + 3 epochs
    assert t1.state == TrialState.PRUNED and len(t1.intermediate_values) < 4
    assert "PRUNED" in capsys.readouterr().out


@pytest.mark.slow  # ~20 s on a busy 2-core machine; the racing test above covers SQLite fast
def test_two_worker_processes_on_sqlite_finish_exactly_n_trials(project):
    n = 4
    cmd = [sys.executable, "-m", "pipeline.tune", "train", "--model", "lstm", "--root", str(project),
           "--profile", "test", "--n-trials", str(n)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    workers = [subprocess.Popen(cmd + ["--seed", str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=env) for i in range(2)]
    outs = [w.communicate(timeout=240) for w in workers]
    for w, (out, err) in zip(workers, outs):
        assert w.returncode == 0, err[-3000:]
    storage = f"sqlite:///{project / 'optuna' / 'train-lstm.db'}"
    trials = finished(storage, "train-lstm")
    assert len(trials) == n
    assert sorted(t.number for t in trials) == list(range(n))
    assert sum(out.count("[tune] trial ") for out, _ in outs) == n  # a progress line per trial


# ------------------------------------------------------------------ export and --apply
def test_apply_changes_only_the_tuned_values(project):
    before = (project / "params.yaml").read_text()
    values = {"models.lstm_lr_c.lr": 2.345e-4, "models.rnn.stages.1.weight_decay": 1e-05,
              "mpc.cost.c_v": 3.0e-06}
    changed = apply_to_params(project, values)
    after = (project / "params.yaml").read_text()
    # the whole file, byte for byte: the three values, nothing else (comments, order, flow style kept)
    lines = before.splitlines(keepends=True)
    lr = lines.index("    lr: 1.49e-3\n", next(i for i, ln in enumerate(lines) if ln.startswith("  lstm_lr_c:")))
    stage = [i for i, ln in enumerate(lines) if ln.startswith("      - {lr: ")][1]  # rnn's 2nd stage
    c_v = next(i for i, ln in enumerate(lines) if ln.startswith("    c_v: "))
    expected = list(lines)
    expected[lr] = "    lr: 0.0002345\n"
    expected[stage] = lines[stage].replace("weight_decay: 5.0e-4", "weight_decay: 1.0e-05")
    expected[c_v] = "    c_v: 3.0e-06" + lines[c_v][len("    c_v: 1.0e-6"):]
    assert lines[stage].startswith("      - {lr: 1.0e-4, weight_decay: 5.0e-4, epochs: 20}")
    assert after == "".join(expected)
    assert changed == ["models.lstm_lr_c.lr: 0.00149 -> 0.0002345", "models.rnn.stages.1.weight_decay: 0.0005 -> 1.0e-05",
                       "mpc.cost.c_v: 1.0e-06 -> 3.0e-06"]
    p = load_params(project)
    assert p.models["lstm_lr_c"].lr == 2.345e-4 and p.models["rnn"].stages[1].weight_decay == 1e-05
    assert p.mpc.cost.c_v == 3.0e-06 and p.models["rnn"].stages[0].weight_decay == 5.0e-4
    with pytest.raises(ExportError, match="'mpc.cost.nope' is not written"):
        apply_to_params(project, {"mpc.cost.nope": 1.0})
    with pytest.raises(ExportError, match="'mpc.cost' is a section"):
        apply_to_params(project, {"mpc.cost": 1.0})
    assert (project / "params.yaml").read_text() == after  # refused: the file is untouched


def test_params_yaml_round_trips_byte_for_byte():
    """--apply dumps the whole file: ruamel must write params.yaml back as it is (a flow
    mapping wrapped by hand over two lines would be joined: keep each on one line)."""
    text = (PROJECT_ROOT / "params.yaml").read_text()
    rt = round_trip_yaml()
    buf = io.StringIO()
    rt.dump(rt.load(text), buf)
    assert buf.getvalue() == text


def test_dvc_command_and_fragment_mean_the_same_as_apply(project, tmp_path):
    from dvc.utils.hydra import apply_overrides

    values = {"models.rnn.stages.2.lr": 7.5e-4, "mpc.cost.d": 0.0125, "models.lstm.weight_decay": 1e-06}
    base = load_params(project)
    via_dvc = tmp_path / "params.yaml"
    shutil.copy(project / "params.yaml", via_dvc)
    args = shlex.split(dvc_command(values))[4::2]  # the -S values
    apply_overrides(via_dvc, args)
    dvc_params = load_params(tmp_path)
    frag = tmp_path / "frag.yaml"
    frag.write_text(yaml.safe_dump(nested_fragment(values, to_dict(base))))
    frag_params = load_params(project, profiles=[str(frag)])
    apply_to_params(project, values)
    applied = load_params(project)
    assert dvc_params == frag_params == applied
    assert applied.models["rnn"].stages[2].lr == 7.5e-4
    assert applied.models["rnn"].stages[0] == base.models["rnn"].stages[0]


def test_fragment_lists_come_from_params_yaml_not_the_trial_profile(project):
    # trials ran with the test profile (1 epoch per rnn stage); the fragment goes onto params.yaml
    frag, cmd = write_best(project, "train-rnn", {"models.rnn.stages.0.lr": 1.5e-3}, 0.2)
    stages = yaml.safe_load(frag.read_text())["models"]["rnn"]["stages"]
    file_stages = load_params(project).models["rnn"].stages
    assert stages[0] == {"lr": 1.5e-3, "weight_decay": file_stages[0].weight_decay, "epochs": file_stages[0].epochs}
    assert [s["epochs"] for s in stages] == [s.epochs for s in file_stages] != [1, 1, 1]
    assert cmd.read_text().splitlines()[-1] == "dvc exp run -S models.rnn.stages.0.lr=0.0015"


def test_format_value_keeps_floats_exact_and_yaml_readable():
    for v in (1e-05, 2.345e-4, 0.1, 3.0, 1e20):
        text = format_value(v)
        assert float(yaml.safe_load(text)) == v and isinstance(yaml.safe_load(text), float)
    assert format_value(True) == "true" and format_value(7) == "7"


# ------------------------------------------------------------------ the mpc objective
def _result(outcome: str, time_to_cut: float | None):
    from pipeline.evaluation.closed_loop import TrialResult

    return TrialResult(class_name="cake", role="seen", trial=0, seed=0, size={}, controller="mpc",
                       outcome=outcome, time_s=time_to_cut or 4.0, time_to_cut_s=time_to_cut,
                       mean_cost=1.0, saw_amplitude_mm=3.0, n_decisions=10, decision_ms_median=1.0, wall_s=0.1)


def test_closed_loop_score_is_time_to_cut_with_failures_penalized():
    from pipeline.tune.objectives import closed_loop_score

    results = [_result("success", 2.0), _result("success", 4.0), _result("timeout", None),
               _result("torque_limit", None)]
    score = closed_loop_score(results, timeout_s=10.0, failure_penalty=2.0)
    assert score["score"] == pytest.approx((2.0 + 4.0 + 20.0 + 20.0) / 4)
    assert score["success_rate"] == 0.5 and score["time_to_cut_s"] == pytest.approx(3.0)
    # a faster success lowers the score, a failure raises it above any success
    assert closed_loop_score(results[:1], 10.0, 2.0)["score"] < closed_loop_score(results[:2], 10.0, 2.0)["score"]
    assert closed_loop_score(results[2:3], 10.0, 1.0)["score"] == 10.0


def test_mpc_study_runs_the_closed_loop_on_seen_classes_only(project):
    from pipeline.models.train import train_variant

    params = load_params(project, profiles=["test"])
    train_variant(params, "lstm", project / "data" / "blocks", project / "models" / "lstm" / "seed0",
                  seed=0, resume=False, cache_dir=project / ".cache")
    space = write_space(project / "mpc.yaml", """\
        pruner: {type: none}
        objective: {failure_penalty: 3.0}
        budget: {mpc.trials_per_class: 1, mpc.timeout_s: 1.0, mpc.workers: 1}
        space:
          mpc.cost.c_cut: {type: float, low: 0.1, high: 10.0, log: true}
          mpc.cost.d: {type: float, low: 0.01, high: 0.04}
        """)
    assert tune(project, "mpc", "--model", "lstm", "--space", str(space), "--n-trials", "1") == 0
    (trial,) = optuna.load_study(study_name="mpc-lstm",
                                 storage=f"sqlite:///{project / 'optuna' / 'mpc-lstm.db'}").trials
    seen = [c for c, cfg in params.classes.items() if cfg.split == "seen"]
    assert len(seen) < len(params.classes) and trial.user_attrs["trials"] == len(seen)
    rate, t_cut = trial.user_attrs["success_rate"], trial.user_attrs["time_to_cut_s"] or 0.0
    assert trial.value == pytest.approx(rate * t_cut + (1 - rate) * 1.0 * 3.0)
    assert set(trial.params) == {"mpc.cost.c_cut", "mpc.cost.d"}
