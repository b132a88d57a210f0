"""The params schema refuses bad input with one message naming the dotted key."""

from pathlib import Path

import pytest
import yaml

from pipeline.config import PROJECT_ROOT, ParamsError, load_params, write_profiled_params


def test_default_params_are_valid():
    params = load_params(PROJECT_ROOT)
    assert set(params.classes) == {
        "banana", "pepper", "cucumber", "cake", "eggplant", "zucchini", "carrot", "cheese", "potato", "lemon"}
    seen = {n for n, c in params.classes.items() if c.split == "seen"}
    assert seen == {"banana", "pepper", "cucumber", "cake", "eggplant", "zucchini", "carrot"}
    # DESIGN §5 split sizes
    assert sum(c.trials.train for c in params.classes.values()) == 34
    assert sum(c.trials.val for c in params.classes.values()) == 15
    test_seen = [n for n in seen if params.classes[n].trials.test_repetitions]
    assert len(test_seen) == 5
    # the paper's hyper-parameter table
    assert params.models["lstm_lr_c"].gamma == 0.5
    assert params.models["lstm"].lr == 2e-4
    assert len(params.models["rnn"].stages) == 3


def test_test_profile_is_valid():
    params = load_params(PROJECT_ROOT, profiles=["test"])
    assert params.train.final_epochs == 1


@pytest.mark.parametrize(
    "override, key",
    [
        ("sim.no_such_key=1", "sim.no_such_key"),
        ("sim.substeps=many", "sim.substeps"),
        ("classes.cake.gains.cls.descent_rate=-0.001", "classes.cake.gains.cls.descent_rate"),
        ("classes.eggplant.gains.cls.ka=[0.003,-0.1,0.003]", "classes.eggplant.gains.cls.ka"),
        ("classes.cake.size.height=[-0.01,0.02]", "classes.cake.size.height"),
        ("classes.cake.shape=sphere", "classes.cake.shape"),
        ("classes.cake.material.mu_kinetic=0.9", "classes.cake.material.mu_kinetic"),
        ("collect.train_trials=33", "collect.train_trials"),
        ("mpc.horizon=40", "mpc.horizon"),
        ("models.lstm.gamma=0.5", "models.lstm.gamma"),
        ("mpc.sampling.fz=[5.0,1.0]", "mpc.sampling.fz"),
    ],
)
def test_bad_values_name_the_key(override, key):
    with pytest.raises(ParamsError) as err:
        load_params(PROJECT_ROOT, overrides=[override])
    assert str(err.value).startswith(key), str(err.value)


def _write(tmp_path: Path, data: dict) -> Path:
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(data))
    return tmp_path


def test_class_without_material_and_empty_class_list(tmp_path):
    data = yaml.safe_load((PROJECT_ROOT / "params.yaml").read_text())
    del data["classes"]["cake"]["material"]
    with pytest.raises(ParamsError, match=r"^classes\.cake\.material"):
        load_params(_write(tmp_path, data))
    data["classes"] = {}
    with pytest.raises(ParamsError, match=r"^classes: the class list is empty"):
        load_params(_write(tmp_path, data))


def test_unknown_profile_and_missing_file(tmp_path):
    with pytest.raises(ParamsError, match="profile"):
        load_params(PROJECT_ROOT, profiles=["no_such_profile"])
    with pytest.raises(ParamsError, match="no params file"):
        load_params(tmp_path)


def test_profiled_params_file_round_trips(tmp_path):
    dest = tmp_path / "params.yaml"
    write_profiled_params(PROJECT_ROOT, ["test"], dest)
    assert load_params(tmp_path) == load_params(PROJECT_ROOT, profiles=["test"])
