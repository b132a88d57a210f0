"""Closed-loop trials: trial plan, metrics, outputs, and worker independence on the real sim."""

import csv
import dataclasses
import json

import numpy as np
import pytest
import torch

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.mpc.cost import cutting_cost
from pipeline.data.normalize import Normalizer
from pipeline.evaluation.closed_loop import (
    METRIC_KEYS, TRAJECTORY_COLUMNS, ClosedLoopJob, TrialResult, plan_trials, realized_cost, run_closed_loop,
    run_closed_loop_jobs, run_mpc_stage, saw_amplitude_mm, summarize, trial_table, write_trajectories,
)
from pipeline.models.io import save_model
from pipeline.models.lstm import LSTMDynamics


@pytest.fixture(scope="module")
def params():
    return load_params(PROJECT_ROOT, profiles=["test"])


def _result(cls, trial, outcome, cost, ttc, saw, n=20, reversals=0, travel=None):
    t = np.arange(n) * 0.005
    return TrialResult(
        class_name=cls, role="seen", trial=trial, seed=trial, size={}, controller="mpc", outcome=outcome,
        time_s=float(t[-1]), time_to_cut_s=ttc, mean_cost=cost, saw_amplitude_mm=saw, n_decisions=2,
        decision_ms_median=1.0, wall_s=0.1, saw_reversals=reversals, lateral_travel_per_mm=travel, t=t, p_y=np.sin(t), p_z=0.05 - t, f_r_y=np.ones(n), f_r_z=2 * np.ones(n),
    )


def test_summarize_averages_successes_and_counts_failures():
    results = [
        _result("cake", 0, "success", 2.0, 10.0, 1.0, reversals=2, travel=1.5),
        _result("cake", 1, "timeout", 99.0, None, 3.0, reversals=5),
        _result("eggplant", 0, "success", 4.0, 20.0, 5.0),
        _result("eggplant", 1, "torque_limit", 50.0, None, 7.0),
    ]
    m = summarize(results)
    assert set(m) == {"overall", "classes"} and set(m["classes"]) == {"cake", "eggplant"}
    for group in (m["overall"], *m["classes"].values()):
        assert set(group) == set(METRIC_KEYS)
    assert m["classes"]["cake"] == {"success_rate": 0.5, "mean_cost": 2.0, "time_to_cut_s": 10.0,
                                    "saw_amplitude_mm": 2.0, "saw_reversals": 3.5,
                                    "lateral_travel_per_mm": 1.5, "trials": 2}
    assert m["overall"]["success_rate"] == 0.5 and m["overall"]["trials"] == 4
    assert m["overall"]["mean_cost"] == pytest.approx(3.0)
    assert m["overall"]["time_to_cut_s"] == pytest.approx(15.0)
    assert m["overall"]["saw_amplitude_mm"] == pytest.approx(4.0)
    none = summarize([_result("lemon", 0, "timeout", 9.0, None, 0.0)])["classes"]["lemon"]
    assert none["success_rate"] == 0.0 and none["mean_cost"] is None and none["time_to_cut_s"] is None
    json.dumps(m)  # valid JSON for DVC


def test_realized_cost_is_the_planner_cost_over_measured_windows(params):
    rng = np.random.default_rng(0)
    M, H = params.preprocess.block_size, params.mpc.horizon
    n = 7 * M + 3  # a trailing partial block is ignored
    p = np.cumsum(rng.normal(0, 1e-4, (n, 3)), axis=0) + [0.4, 0.0, 0.78]
    f_r = rng.uniform(0, 10, (n, 3))
    got = realized_cost(p, f_r, 0.73, 0.001, params)
    manual = []
    for j in range(7 - H + 1):
        P = torch.as_tensor(p[j * M:(j + H) * M].reshape(1, H, M, 3))
        F = torch.as_tensor(f_r[j * M:(j + H) * M, 1:].reshape(1, H, M, 2).mean(axis=2))
        manual.append(float(cutting_cost(P, F, 0.73, 0.001, params.mpc.cost)[0]))
    assert got == pytest.approx(np.mean(manual))


def test_saw_amplitude_is_half_the_peak_to_peak_in_contact():
    p = np.zeros((6, 3))
    p[:, 1] = [0.05, -0.05, 0.01, -0.01, 0.004, 0.0]
    p[:, 2] = [0.06, 0.06, 0.04, 0.03, 0.02, 0.01]  # only the last four are below the top
    assert saw_amplitude_mm(p, object_top_z=0.05) == pytest.approx(10.0)
    assert saw_amplitude_mm(p, object_top_z=0.0) == 0.0


def test_trajectories_csv_has_the_report_format(tmp_path):
    results = [_result("cake", 0, "success", 1.0, 1.0, 1.0), _result("banana", 0, "success", 1.0, 1.0, 1.0),
               _result("eggplant", 2, "timeout", 1.0, None, 1.0)]
    path = write_trajectories(results, tmp_path / "x" / "trajectories.csv", ["cake", "eggplant"])
    rows = list(csv.reader(open(path)))
    assert tuple(rows[0]) == TRAJECTORY_COLUMNS == ("class", "trial", "t", "p_y", "p_z", "f_r_y", "f_r_z")
    assert {r[0] for r in rows[1:]} == {"cake", "eggplant"} and len(rows) == 1 + 2 * 20
    assert float(rows[1][4]) == pytest.approx(0.05)


def test_trial_plan_is_deterministic_and_per_class(params):
    a = plan_trials(params, trials_per_class=2)
    b = plan_trials(params, classes=["eggplant"], trials_per_class=2)
    assert [s.class_name for s in a[:2]] == [list(params.classes)[0]] * 2 and len(a) == 2 * len(params.classes)
    assert [s for s in a if s.class_name == "eggplant"] == b
    assert a == plan_trials(params, trials_per_class=2)
    assert b[0].seed != b[1].seed and b[0].size != b[1].size
    rng = params.classes["eggplant"].size.width
    assert all(rng[0] <= s.size["width"] <= rng[1] for s in b)
    with pytest.raises(KeyError, match="classes.durian"):
        plan_trials(params, classes=["durian"])


def _model_files(tmp_path, params):
    torch.manual_seed(0)
    model = LSTMDynamics(block_size=params.preprocess.block_size)
    save_model(tmp_path / "models" / "tiny", model,
               {"name": "tiny", "label": "tiny", "seed": 0, "history_blocks": params.preprocess.history_blocks})
    stats = tmp_path / "data" / "blocks" / "stats.json"
    stats.parent.mkdir(parents=True)
    Normalizer(mean=np.zeros(9), std=np.array([1e-4, 1e-4, 1e-4, 1, 1, 2, 5, 5, 5.0])).save(stats)
    return tmp_path / "models" / "tiny", stats


def test_results_do_not_depend_on_the_number_of_workers(params, tmp_path):
    model_dir, stats = _model_files(tmp_path, params)
    short = dataclasses.replace(params, mpc=dataclasses.replace(params.mpc, timeout_s=0.6))
    runs = [run_closed_loop(short, "mpc", model_dir, classes=["cake", "banana"], trials_per_class=1,
                            workers=w, stats_path=stats) for w in (1, 2)]
    assert summarize(runs[0]) == summarize(runs[1])
    for a, b in zip(*runs):
        assert (a.class_name, a.trial, a.outcome) == (b.class_name, b.trial, b.outcome)
        np.testing.assert_array_equal(a.p_z, b.p_z)
        np.testing.assert_array_equal(a.f_r_y, b.f_r_y)
    r = runs[0][0]
    assert r.n_decisions == -(-len(r.t) // params.preprocess.block_size) and r.decision_ms_median > 0
    # the trial starts sim.start_clearance above the object: p_z is the height above the board
    assert r.p_z[0] > params.sim.start_clearance
    assert np.all(np.abs(r.f_r_y) <= params.mpc.sampling.fy[1] + 1e-9)


def test_jobs_in_one_pool_give_each_job_its_own_run(params, tmp_path):
    """The mpc stage's seeds and the push stage's forces share one pool of workers: each job's
    trials are those of its own run in one process, whatever ran before them in a worker."""
    model_dir, stats = _model_files(tmp_path, params)
    short = dataclasses.replace(params, mpc=dataclasses.replace(params.mpc, timeout_s=0.6))
    jobs = {"mpc": ClosedLoopJob("mpc", model_dir), "push": ClosedLoopJob("push", push_force=8.0),
            "mpc again": ClosedLoopJob("mpc", model_dir)}
    together = run_closed_loop_jobs(short, jobs, classes=["cake", "banana"], trials_per_class=1, workers=2,
                                    stats_path=stats)
    assert list(together) == list(jobs)
    for key, job in jobs.items():
        alone = run_closed_loop(short, job.controller, job.model_dir, classes=["cake", "banana"], trials_per_class=1,
                                workers=1, stats_path=stats, push_force=job.push_force)
        assert trial_table(together[key]) == trial_table(alone), key
        for a, b in zip(together[key], alone):
            np.testing.assert_array_equal(a.p_z, b.p_z)
            np.testing.assert_array_equal(a.f_r_y, b.f_r_y)
    assert {r.controller for r in together["push"]} == {"push"} and together["mpc"][0].n_decisions > 0


def test_tracking_baseline_runs_the_same_trials(params):
    short = dataclasses.replace(params, mpc=dataclasses.replace(params.mpc, timeout_s=1.0))
    (r,) = run_closed_loop(short, "tracking", None, classes=["cake"], trials_per_class=1, workers=1)
    spec = plan_trials(short, ["cake"], 1)[0]
    assert r.controller == "tracking" and r.seed == spec.seed and r.size == spec.size
    # 1 s of simulated time cannot bring the knife from sim.start_clearance above the cake
    # through it at the general gains' descent rate: the trial must end by the timeout
    assert (short.sim.start_clearance + spec.size["height"]) / short.collect.general_gains.descent_rate > 1.0
    assert r.outcome == "timeout" and r.time_s == pytest.approx(1.0, abs=2 / short.sim.control_hz)
    assert np.isfinite(r.mean_cost) and r.n_decisions == 0


def test_stage_writes_metrics_and_trajectories(params, tmp_path):
    _model_files(tmp_path, params)
    short = dataclasses.replace(params, mpc=dataclasses.replace(params.mpc, timeout_s=0.3, trials_per_class=1),
                                classes={k: params.classes[k] for k in ("cake", "cheese")})
    metrics = run_mpc_stage(short, "tiny", root=tmp_path)
    on_disk = json.loads((tmp_path / "metrics" / "mpc" / "tiny.json").read_text())
    assert on_disk == metrics and set(on_disk["classes"]) == {"cake", "cheese"}
    rows = list(csv.reader(open(tmp_path / "plots" / "mpc" / "tiny" / "trajectories.csv")))
    assert {r[0] for r in rows[1:]} == {"cake"}
    trials = json.loads((tmp_path / "plots" / "mpc" / "tiny" / "trials.json").read_text())
    assert [t["class_name"] for t in trials] == ["cake", "cheese"]
    # a second run writes byte-identical outputs (no timings in them)
    outs = [tmp_path / "metrics" / "mpc" / "tiny.json", tmp_path / "plots" / "mpc" / "tiny" / "trials.json",
            tmp_path / "plots" / "mpc" / "tiny" / "trajectories.csv"]
    first = [p.read_bytes() for p in outs]
    run_mpc_stage(short, "tiny", root=tmp_path)
    assert [p.read_bytes() for p in outs] == first


def test_missing_inputs_are_named(params, tmp_path):
    with pytest.raises(FileNotFoundError, match="models/absent"):
        run_mpc_stage(params, "absent", root=tmp_path)
    model_dir, stats = _model_files(tmp_path, params)
    stats.unlink()
    with pytest.raises(FileNotFoundError, match="stats.json"):
        run_closed_loop(params, "mpc", model_dir, classes=["cake"], trials_per_class=1, stats_path=stats)
    with pytest.raises(ValueError, match="controller"):
        run_closed_loop(params, "pid", None, classes=["cake"], trials_per_class=1)
    with pytest.raises(ValueError, match="mpc.oracle"):
        run_mpc_stage(params, "oracle", controller="oracle", root=tmp_path)


def test_a_model_runs_once_per_training_seed_on_the_same_trials(params, tmp_path):
    _, stats = _model_files(tmp_path, params)
    for seed in (0, 1):
        torch.manual_seed(seed + 10)
        save_model(tmp_path / "models" / "duo" / f"seed{seed}", LSTMDynamics(block_size=params.preprocess.block_size),
                   {"name": "duo", "label": "duo", "seed": seed, "history_blocks": params.preprocess.history_blocks})
    short = dataclasses.replace(params, mpc=dataclasses.replace(params.mpc, timeout_s=0.3, trials_per_class=1),
                                train=dataclasses.replace(params.train, seeds=[0, 1]),
                                classes={k: params.classes[k] for k in ("cake", "eggplant")})
    m = run_mpc_stage(short, "duo", root=tmp_path)
    assert m["seeds"] == [0, 1] and set(m["per_seed"]) == {"seed0", "seed1"}
    for c in ("cake", "eggplant"):
        per = [m["per_seed"][f"seed{s}"]["classes"][c] for s in (0, 1)]
        got = m["classes"][c]
        assert got["saw_amplitude_mm"] == pytest.approx(np.mean([p["saw_amplitude_mm"] for p in per]))
        assert got["saw_amplitude_mm_std"] == pytest.approx(np.std([p["saw_amplitude_mm"] for p in per], ddof=1))
        assert got["trials"] == 1
    trials = json.loads((tmp_path / "plots" / "mpc" / "duo" / "trials.json").read_text())
    by_seed = {s: [(t["class_name"], t["seed"], t["size"]) for t in trials if t["model_seed"] == s] for s in (0, 1)}
    assert by_seed[0] == by_seed[1] and len(by_seed[0]) == 2  # the same trials for every seed
    with pytest.raises(FileNotFoundError, match=r"train.seeds \[2\]"):
        run_mpc_stage(dataclasses.replace(short, train=dataclasses.replace(params.train, seeds=[0, 2])), "duo",
                      root=tmp_path)


def test_damping_law_mpc_runs_the_same_trials_without_a_model(params, tmp_path):
    _, stats = _model_files(tmp_path, params)
    short = dataclasses.replace(params, mpc=dataclasses.replace(params.mpc, timeout_s=0.5))
    (r,) = run_closed_loop(short, "damping_law", None, classes=["eggplant"], trials_per_class=1, workers=1,
                           stats_path=stats)
    spec = plan_trials(short, ["eggplant"], 1)[0]
    assert r.controller == "damping_law" and r.seed == spec.seed and r.size == spec.size
    assert r.n_decisions == -(-len(r.t) // params.preprocess.block_size)
    # the law: descent grows with f_r.z and nothing rewards lateral force, so it pushes down hard
    assert r.f_r_z.mean() > 0.8 * params.mpc.sampling.fz[1] and r.p_z[-1] < r.p_z[0]


def test_identified_law_mpc_fits_its_lag_on_the_train_blocks(params, tmp_path):
    """The MPC with LSTM-DL's prior alone: no model file, no trial Ka; the velocity lag is
    fitted on the train blocks beside the statistics (or given: the velocity_lag stage's), and
    with neither it stops first."""
    from conftest import make_blocks_dir

    blocks = make_blocks_dir(tmp_path / "data")
    short = dataclasses.replace(params, mpc=dataclasses.replace(params.mpc, timeout_s=0.5))
    (r,) = run_closed_loop(short, "damping_law_identified", None, classes=["eggplant"], trials_per_class=1,
                           workers=1, stats_path=blocks / "stats.json")
    # 2 workers (2 trials) get the main process's fitted law (the lag fitted once): the same first trial
    r2, _ = run_closed_loop(short, "damping_law_identified", None, classes=["eggplant"], trials_per_class=2,
                            workers=2, stats_path=blocks / "stats.json")
    np.testing.assert_array_equal(r.p_z, r2.p_z)
    np.testing.assert_array_equal(r.f_r_z, r2.f_r_z)
    spec = plan_trials(short, ["eggplant"], 1)[0]
    assert r.controller == "damping_law_identified" and r.seed == spec.seed and r.size == spec.size
    assert r.n_decisions == -(-len(r.t) // params.preprocess.block_size) and r.p_z[-1] < r.p_z[0]
    # given the velocity_lag stage's number, the MPC needs no train blocks and runs the same trial
    from pipeline.evaluation.closed_loop import ClosedLoopJob, run_closed_loop_jobs
    from pipeline.models.lstm_dl import fit_split_velocity_lag

    lag = fit_split_velocity_lag(blocks, params.preprocess.history_blocks, params.train.horizon,
                                 1.0 / params.sim.control_hz)["velocity_lag"]
    (blocks / "train.npz").unlink()
    (given,) = run_closed_loop_jobs(short, {None: ClosedLoopJob("damping_law_identified", velocity_lag=lag)},
                                    classes=["eggplant"], trials_per_class=1, workers=1,
                                    stats_path=blocks / "stats.json")[None]
    np.testing.assert_array_equal(given.p_z, r.p_z)
    np.testing.assert_array_equal(given.f_r_z, r.f_r_z)
    with pytest.raises(FileNotFoundError, match="train.npz: no training blocks"):
        run_closed_loop(short, "damping_law_identified", None, classes=["eggplant"], trials_per_class=1,
                        workers=1, stats_path=blocks / "stats.json")


def _hold(params, force, seconds=3.0):
    """Press f_r,z = force through the damping law on an uncuttable eggplant; the outcome."""
    from pipeline.control.damping import damping_command
    from pipeline.sim.env import CuttingEnv

    cls0 = params.classes["eggplant"]
    cls = dataclasses.replace(cls0, material=dataclasses.replace(cls0.material, flesh_toughness=1e6,
                                                                 skin_toughness=1e6))
    size = {k: float(np.mean(v)) for k, v in dataclasses.asdict(cls.size).items()}
    ka = np.full(3, params.mpc.ka)
    with CuttingEnv(params.sim) as env:
        obs = env.reset("probe", cls, size, 0, timeout_s=seconds + 1.0)
        for _ in range(int(seconds * params.sim.control_hz)):
            obs = env.step(damping_command(obs.f_s, np.array([0.0, 0.0, force]), ka))
            if obs.done:
                return obs.outcome
    return "holding"


@pytest.mark.slow
def test_the_force_box_top_is_what_the_arm_can_hold():
    """docs/mpc.md "The force box": the top of mpc.sampling.fz is held, 1 N more is not."""
    params = load_params(PROJECT_ROOT)
    top = params.mpc.sampling.fz[1]
    assert _hold(params, top) == "holding"
    assert _hold(params, top + 1.0) == "torque_limit"
