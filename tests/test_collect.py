"""The collect stage: the paper's trial mix, per-class independence, determinism, atomic files."""

import dataclasses

import numpy as np
import pytest

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.data.collect import allocate, collect_class, plan_class_trials
from pipeline.data.trial import load_trial, trial_paths


@pytest.fixture(scope="module")
def params():
    return load_params(PROJECT_ROOT, profiles=["test"])


def test_default_plan_matches_design_split_sizes():
    p = load_params(PROJECT_ROOT)
    plans = {name: plan_class_trials(p, name) for name in p.classes}
    count = lambda split: sum(s.split == split for specs in plans.values() for s in specs)
    assert count("train") == 34 and count("val") == 15
    test = [s for specs in plans.values() for s in specs if s.split == "test"]
    seen_test = {s.class_name for s in test if p.classes[s.class_name].split == "seen"}
    unseen_test = {s.class_name for s in test if p.classes[s.class_name].split == "unseen"}
    assert len(seen_test) == 5 and unseen_test == {"cheese", "potato", "lemon"}
    assert len(test) == (5 + 3) * 2 * 3  # 2 repetitions x 3 values of Ka
    # test trials use the class gains at each test Ka
    kas = sorted({s.gains.ka[0] for s in test})
    assert kas == sorted(p.collect.test_ka)
    # all three gain sources appear in the training data
    assert {s.gain_source for specs in plans.values() for s in specs if s.split == "train"} == {
        "object", "class", "general"}


def test_allocate_follows_the_mix():
    mix = {"object": 0.4, "class": 0.4, "general": 0.2}
    assert sorted(allocate(10, mix)) == ["class"] * 4 + ["general"] * 2 + ["object"] * 4
    assert allocate(0, mix) == []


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
        assert ta.meta["class"] == "cake" and ta.meta["outcome"] in (
            "success", "timeout", "torque_limit", "non_finite")
        assert len(ta) > 100
    # no temporary files are left behind
    assert not [f for f in (tmp_path / "a").iterdir() if f.name.startswith(".")]
    assert len(trial_paths(tmp_path)) == 2 * len(a)
