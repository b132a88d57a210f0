"""Planners (shooting / CEM / MPPI / oracle) and the receding-horizon controller."""

import dataclasses

import numpy as np
import pytest
import torch

from mpc_doubles import FreeSpaceDynamics, PointKnifeEnv, identity_normalizer
from pipeline.config import PROJECT_ROOT, load_params
from pipeline.mpc.cost import cutting_cost
from pipeline.mpc.controller import ModelScorer, build_controller
from pipeline.mpc.planner import CemPlanner, MppiPlanner, Planner, make_planner
from pipeline.data.blocks import block_features
from pipeline.data.normalize import Normalizer
from pipeline.models.lstm import LSTMDynamics


@pytest.fixture(scope="module")
def params():
    return load_params(PROJECT_ROOT, profiles=["test"])


def _quadratic(target):
    target = torch.as_tensor(target, dtype=torch.float32)

    def score(c: torch.Tensor) -> torch.Tensor:  # K x H x 2 -> K
        return (c - target).square().sum(dim=(1, 2))

    return score


def test_shooting_samples_the_box_and_keeps_the_argmin(params):
    planner = Planner(params.mpc, seed=3)
    seen = {}

    def score(c):
        seen["c"] = c.clone()
        return _quadratic([0.0, 5.0])(c)

    plan = planner.plan(score)
    c = seen["c"]
    lo, hi = params.mpc.sampling.fy, params.mpc.sampling.fz
    assert c.shape == (params.mpc.n_candidates, params.mpc.horizon, 2)
    assert c[..., 0].min() >= lo[0] and c[..., 0].max() <= lo[1]
    assert c[..., 1].min() >= hi[0] and c[..., 1].max() <= hi[1]
    best = int(torch.argmin(_quadratic([0.0, 5.0])(c)))
    torch.testing.assert_close(plan.forces, c[best])
    assert plan.cost == pytest.approx(float(_quadratic([0.0, 5.0])(c)[best]))


def test_candidates_hold_one_force_over_the_horizon_unless_per_block(params):
    held = Planner(params.mpc, seed=0).uniform()
    assert torch.equal(held, held[:, :1].expand_as(held))
    cfg = dataclasses.replace(params.mpc, sampling=dataclasses.replace(params.mpc.sampling, per_block=True))
    free = Planner(cfg, seed=0).uniform()
    assert not torch.equal(free[:, 0], free[:, 1])
    g = Planner(cfg, seed=0).gaussian(torch.zeros(cfg.horizon, 2), torch.ones(2))
    assert not torch.equal(g[:, 0], g[:, 1])


def test_warm_start_puts_the_shifted_plan_first_and_never_loses_it(params):
    planner = Planner(params.mpc, seed=0)
    first = planner.plan(_quadratic([3.0, 7.0]))
    shifted = torch.cat([first.forces[1:], first.forces[-1:]])
    got = {}

    def score(c):
        got["c0"] = c[0].clone()
        return _quadratic([3.0, 7.0])(c)

    second = planner.plan(score)
    torch.testing.assert_close(got["c0"], shifted)
    assert second.cost <= float(_quadratic([3.0, 7.0])(shifted[None])[0]) + 1e-6


def test_same_seed_same_plans_different_seed_different(params):
    a = [Planner(params.mpc, seed=5).plan(_quadratic([1.0, 2.0])).forces for _ in range(2)]
    b = Planner(params.mpc, seed=6).plan(_quadratic([1.0, 2.0])).forces
    torch.testing.assert_close(a[0], a[1])
    assert not torch.equal(a[0], b)


@pytest.mark.parametrize("kind", ["cem", "mppi"])
def test_cem_and_mppi_beat_one_round_of_shooting_on_a_quadratic(params, kind):
    box = dataclasses.replace(params.mpc.sampling, fy=[-15.0, 15.0], fz=[0.0, 20.0])  # the optimum well inside
    cfg = dataclasses.replace(params.mpc, n_candidates=64, horizon=3, cem_iterations=5, cem_elite=8,
                              mppi_lambda=5.0, sampling=box)
    target = [4.0, 12.0]
    score = _quadratic(target)
    costs = {}
    for name in ("shooting", kind):
        planner = make_planner(cfg, seed=1, kind=name)
        for _ in range(6):  # receding horizon: the same problem, warm-started
            plan = planner.plan(score)
        costs[name] = float(score(plan.forces[None])[0])
    assert isinstance(make_planner(cfg, kind=kind), CemPlanner if kind == "cem" else MppiPlanner)
    assert costs[kind] < costs["shooting"]
    assert costs[kind] < 3 * 2.0  # within ~1 N per block of the optimum


def test_unknown_planner_is_refused(params):
    with pytest.raises(ValueError, match="mpc.planner"):
        make_planner(params.mpc, kind="annealing")


def test_batched_model_scores_equal_one_candidate_at_a_time(params):
    torch.manual_seed(0)
    model = LSTMDynamics(block_size=params.preprocess.block_size).eval()
    rng = np.random.default_rng(0)
    norm = Normalizer(mean=rng.normal(0, 1e-3, 9), std=rng.uniform(0.5, 2.0, 9))
    scorer = ModelScorer(model, norm, params)
    scorer.p_table, scorer.p_center = 0.70, 0.01
    L, M = params.preprocess.history_blocks, params.preprocess.block_size
    history = np.concatenate([rng.normal(0, 1e-3, (L, M, 3)), rng.normal(0, 2, (L, M, 6))], axis=-1)
    scorer.set_decision(history, np.array([0.5, 0.0, 0.74]), f_r_x=0.3)
    cand = Planner(params.mpc, seed=0).uniform().clone()
    batched = scorer(cand)
    single = torch.stack([scorer(cand[k : k + 1])[0] for k in range(cand.shape[0])])
    assert batched.shape == (cand.shape[0],)
    torch.testing.assert_close(batched, single, rtol=1e-5, atol=1e-7)
    assert torch.unique(batched).numel() == cand.shape[0]  # the forces matter


def _run(env, ctrl, steps):
    obs = env.reset()
    ctrl.reset(obs, env.board_z, env.object_center_y)
    for _ in range(steps):
        if obs.done:
            break
        obs = env.step(ctrl.command(obs))
    return obs


def test_history_pads_with_the_rest_block_then_follows_the_block_transform(params):
    L, M = params.preprocess.history_blocks, params.preprocess.block_size
    env = PointKnifeEnv()
    ctrl = build_controller(params, FreeSpaceDynamics(M), identity_normalizer(), seed=0, max_steps=2000)
    obs = env.reset()
    ctrl.reset(obs, env.board_z, env.object_center_y)
    ctrl.p[0], ctrl.n = obs.p, 1
    h0, p_last = ctrl.history()
    assert h0.shape == (L, M, 9)
    assert np.all(h0[..., :3] == 0) and np.all(h0[..., 6:] == 0)
    np.testing.assert_array_equal(p_last, obs.p)
    for steps in (2 * M, (L + 3) * M):
        _run(env, ctrl, steps)
        h, p_last = ctrl.history()
        n = ctrl.n
        full = block_features(ctrl.p[:n], ctrl.f_s[:n], ctrl.f_r[:n], M)
        nb = min(len(full), L)
        np.testing.assert_allclose(h[L - nb :], full[-nb:])
        assert np.all(h[: L - nb, :, :3] == 0)
        np.testing.assert_array_equal(p_last, ctrl.p[(n // M) * M - 1])


def test_mpc_with_a_free_space_model_cuts_down_to_the_board(params):
    env = PointKnifeEnv(top=0.03, stiffness=100.0, start=0.05)
    M = params.preprocess.block_size
    ctrl = build_controller(params, FreeSpaceDynamics(M, ka=params.mpc.ka), identity_normalizer(), seed=0,
                            max_steps=4000)
    obs = _run(env, ctrl, 4000)
    assert obs.done and obs.outcome == "success"
    n = ctrl.n
    assert len(ctrl.decision_s) == -(-n // M)  # one decision per block
    # X held at its start by the set-point stiffness, Y kept in the sawing band
    assert np.abs(ctrl.p[:n, 0] - ctrl.p[0, 0]).max() < 1e-9
    band = params.mpc.cost.d + 0.01
    assert np.abs(ctrl.p[:n, 1] - env.object_center_y).max() < band
    # the planner pushes down: the applied f_r.z is high on average (box up to fz max)
    assert ctrl.f_r[:n, 2].mean() > 0.5 * params.mpc.sampling.fz[1]


def test_x_is_held_by_the_set_point_stiffness(params):
    env = PointKnifeEnv()
    ctrl = build_controller(params, FreeSpaceDynamics(), identity_normalizer(), seed=0, max_steps=100)
    obs = env.reset()
    ctrl.reset(obs, env.board_z, env.object_center_y)
    obs.p[0] += 0.01
    obs.f_s[0] = 2.0
    u = ctrl.command(obs)
    assert u[0] == pytest.approx(-params.mpc.kp_x * 0.01 + params.mpc.ka * 2.0)


def test_oracle_scores_in_the_simulator_and_restores_it(params):
    env = PointKnifeEnv(top=0.03, start=0.032)
    ctrl = build_controller(params, None, None, seed=0, max_steps=100, planner_kind="oracle")
    obs = env.reset()
    ctrl.use_oracle(env)
    ctrl.reset(obs, env.board_z, env.object_center_y)
    ctrl.p[0], ctrl.f_s[0] = obs.p, obs.f_s
    before = env.save_state()
    cand = Planner(params.mpc, seed=4).uniform().clone()
    costs = ctrl._oracle_score(cand)
    assert np.array_equal(env.p, before[0]) and env.steps == before[2]
    # the same candidate run by hand gives the same cost
    k = int(torch.argmin(costs))
    p_hist = []
    for h in range(cand.shape[1]):
        for _ in range(params.preprocess.block_size):
            p_hist.append(obs.p.copy())
            u = params.mpc.ka * (obs.f_s - ctrl.reference(obs.p, cand[k, h].numpy()))
            obs = env.step(u)
    p = torch.as_tensor(np.array(p_hist), dtype=torch.float64).reshape(1, cand.shape[1], -1, 3)
    manual = cutting_cost(p, cand[k : k + 1].double(), env.board_z, env.object_center_y, params.mpc.cost)
    assert float(costs[k]) == pytest.approx(float(manual[0]), rel=1e-9)


def test_model_planners_need_a_model(params):
    with pytest.raises(ValueError, match="needs a model"):
        build_controller(params, None, None, seed=0, max_steps=10)


def test_stroke_candidates_reverse_f_y_once_and_are_chosen_only_by_the_score(params):
    cfg = dataclasses.replace(params.mpc, horizon=5,
                              sampling=dataclasses.replace(params.mpc.sampling, strokes=6))
    planner = Planner(cfg, seed=1)
    c = planner.with_strokes(planner.uniform())
    strokes, held = c[-6:], c[:-6]
    assert torch.equal(held, held[:, :1].expand_as(held))  # the others still hold one force
    lo, hi = cfg.sampling.fy
    for s in strokes:
        signs = torch.sign(s[:, 0])
        assert int((signs[1:] != signs[:-1]).sum()) == 1  # exactly one reversal
        assert float(s[:, 0].abs().min()) >= 0.5 * max(abs(lo), abs(hi)) - 1e-6
        assert torch.all(s[:, 1] == s[0, 1]) and cfg.sampling.fz[0] <= float(s[0, 1]) <= cfg.sampling.fz[1]
    # the planner keeps what the score prefers: a reversal when it pays, a held force when not
    reverse = lambda c: -(c[:, 0, 0] - c[:, -1, 0]).abs()  # noqa: E731
    assert int(torch.sign(Planner(cfg, seed=1).plan(reverse).forces[:, 0]).diff().abs().sum()) == 2
    still = Planner(cfg, seed=1).plan(lambda c: c[..., 0].abs().sum(dim=1))  # lateral force costs
    assert torch.equal(still.forces, still.forces[:1].expand_as(still.forces))
    assert Planner(params.mpc, seed=1).with_strokes(Planner(params.mpc, seed=1).uniform()).shape[0] == cfg.n_candidates


def test_any_predictor_with_rollouts_signature_drives_the_mpc(params):
    from pipeline.models.damping_law import DampingLawPredictor

    env = PointKnifeEnv(top=0.03, stiffness=100.0, start=0.05)
    law = DampingLawPredictor(identity_normalizer(), 1.0 / params.sim.control_hz)
    ctrl = build_controller(params, None, identity_normalizer(), seed=0, max_steps=4000,
                            predictor=lambda h, f: law(h, f, params.mpc.ka))
    obs = _run(env, ctrl, 4000)
    assert obs.done and obs.outcome == "success"
    assert ctrl.f_r[: ctrl.n, 2].mean() > 0.5 * params.mpc.sampling.fz[1]  # the law: more force, more descent
    with pytest.raises(ValueError, match="exactly one"):
        ModelScorer(FreeSpaceDynamics(), identity_normalizer(), params, predictor=lambda h, f: f)
