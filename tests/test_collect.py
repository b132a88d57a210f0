"""The collect stage: the paper's trial mix, per-class independence, determinism, atomic files."""

import dataclasses

import pytest

from pipeline.config import PROJECT_ROOT, ParamsError, load_params
from pipeline.data.collect import allocate, collect_class, plan_class_trials
from pipeline.data.trial import load_trial, trial_paths


@pytest.fixture(scope="module")
def params():
    return load_params(PROJECT_ROOT, profiles=["test"])


def test_default_plan_matches_design_split_sizes():
    p = load_params(PROJECT_ROOT)
    plans = {name: plan_class_trials(p, name) for name in p.classes}
    count = lambda split: sum(s.split == split and s.regime == "tracking" for specs in plans.values() for s in specs)
    assert count("train") == 34 and count("val") == 15
    test = [s for specs in plans.values() for s in specs if s.split == "test" and s.regime == "tracking"]
    seen_test = {s.class_name for s in test if p.classes[s.class_name].split == "seen"}
    unseen_test = {s.class_name for s in test if p.classes[s.class_name].split == "unseen"}
    assert len(seen_test) == 5 and unseen_test == {"cheese", "potato", "lemon"}
    assert len(test) == (5 + 3) * 2 * 3  # 2 repetitions x 3 values of Ka
    # test trials use the class gains at each test Ka
    kas = sorted({s.gains.ka[0] for s in test})
    assert kas == sorted(p.collect.test_ka)
    # all four gain sources appear in the training data
    train = [s for specs in plans.values() for s in specs if s.split == "train" and s.regime == "tracking"]
    assert {s.gain_source for s in train} == {"object", "class", "general", "ka_range"}
    # ka_range: the class gains at one Ka inside the test range, so no test Ka is far outside training
    in_range = [s for s in train if s.gain_source == "ka_range"]
    assert len(in_range) == len(seen_test) + 2  # one per seen class (7)
    for s in in_range:
        cls = p.classes[s.class_name].gains.cls
        assert len(set(s.gains.ka)) == 1 and min(kas) <= s.gains.ka[0] <= max(kas)
        assert s.gains.kp == cls.kp and s.gains.saw_amplitude == cls.saw_amplitude
    assert len({s.gains.ka[0] for s in in_range}) == len(in_range)  # drawn per trial
    train_ka = [s.gains.ka[1] for s in train]
    assert min(train_ka) < 1.15 * min(kas) and max(train_ka) > max(kas)


def test_exploration_trials_on_top_of_each_split():
    p = load_params(PROJECT_ROOT, overrides=["collect.exploration={train: 0.5, val: 1.0, test: 0.0}"])
    for name, cls in p.classes.items():
        specs = plan_class_trials(p, name)
        expl = [s for s in specs if s.regime == "exploration"]
        for split, share in (("train", 0.5), ("val", 1.0), ("test", 0.0)):
            n = sum(s.split == split and s.regime == "tracking" for s in specs)
            assert sum(s.split == split for s in expl) == int(share * n + 0.5)
        assert all(s.gains is None and s.style in ("push", "saw", "random") for s in expl)
        assert len({s.trial_id for s in specs}) == len(specs)
        kas = p.collect.test_ka
        assert all(min(kas) <= s.ka <= max(kas) for s in expl)


def test_allocate_follows_the_mix():
    mix = {"object": 0.4, "class": 0.4, "general": 0.2}
    assert sorted(allocate(10, mix)) == ["class"] * 4 + ["general"] * 2 + ["object"] * 4
    assert allocate(0, mix) == []
    four = {"object": 0.3, "class": 0.3, "general": 0.2, "ka_range": 0.2}
    assert allocate(5, four) == ["object", "class", "general", "ka_range", "object"]
    assert sorted(allocate(10, four)) == ["class"] * 3 + ["general"] * 2 + ["ka_range"] * 2 + ["object"] * 3


def test_gain_mix_is_validated():
    with pytest.raises(ParamsError, match="collect.gain_mix: keys must be among object, class, general, ka_range"):
        load_params(PROJECT_ROOT, overrides=["collect.gain_mix.tuned=0.1"])
    with pytest.raises(ParamsError, match="collect.gain_mix: fractions must be >= 0 and add up to 1"):
        load_params(PROJECT_ROOT, overrides=["collect.gain_mix.ka_range=0.5"])
    paper = load_params(PROJECT_ROOT, profiles=["paper"])
    assert paper.collect.gain_mix == {"object": 0.4, "class": 0.4, "general": 0.2, "ka_range": 0.0}


def test_one_class_plan_does_not_depend_on_other_classes():
    p = load_params(PROJECT_ROOT)
    q = load_params(PROJECT_ROOT, overrides=["classes.cake.material.stiffness=9000.0"])
    assert plan_class_trials(p, "eggplant") == plan_class_trials(q, "eggplant")


def test_unknown_class_is_refused(params):
    with pytest.raises(KeyError, match="classes.durian"):
        plan_class_trials(params, "durian")


def test_collect_is_deterministic_and_complete(params, tmp_path):
    one = dataclasses.replace(params, collect=dataclasses.replace(params.collect, workers=1))
    two = dataclasses.replace(params, collect=dataclasses.replace(params.collect, workers=2))
    a = collect_class(one, "cake", tmp_path / "a", progress=False)
    b = collect_class(two, "cake", tmp_path / "b", progress=False)  # the same files from 2 processes
    assert (tmp_path / "a" / "index.json").read_text() == (tmp_path / "b" / "index.json").read_text()
    assert [x.name for x in a] == [x.name for x in b] == [
        f"{s.trial_id}.npz" for s in plan_class_trials(params, "cake")]
    for pa, pb in zip(a, b):
        ta, tb = load_trial(pa), load_trial(pb)
        for key in ("t", "p", "f_s", "f_r", "p_d"):
            assert getattr(ta, key).tobytes() == getattr(tb, key).tobytes(), key
        assert ta.meta == tb.meta
        # the test profile stops a trial at sim.collect_timeout_s = 6 s, before the desired
        # trajectory can reach the board ((start clearance + height) / descent rate > 6 s):
        # every cake trial must end by that timeout, having cut into the object meanwhile
        m = ta.meta
        if m["regime"] == "exploration":  # f_r drawn per block: no desired trajectory to reason on
            assert m["class"] == "cake" and m["outcome"] in ("success", "timeout", "torque_limit")
            assert len(ta) > 100
            continue
        assert m["regime"] == "tracking"
        needs_s = (params.sim.start_clearance + m["size"]["height"]) / m["gains"]["descent_rate"]
        assert needs_s > params.sim.collect_timeout_s, needs_s
        assert m["class"] == "cake" and m["outcome"] == "timeout", m["outcome"]
        assert m["time_to_board_s"] is None
        assert ta.t[-1] == pytest.approx(params.sim.collect_timeout_s, abs=2 / params.sim.control_hz)
        assert ta.p[0, 2] - ta.p[-1, 2] > 0.005  # the knife went down more than 5 mm
        assert len(ta) > 100
    # no temporary files are left behind
    assert not [f for f in (tmp_path / "a").iterdir() if f.name.startswith(".")]
    assert len(trial_paths(tmp_path)) == 2 * len(a)
