"""The params schema refuses bad input with one message naming the dotted key."""

import re
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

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
    # the paper's hyper-parameter table, but LSTM-lr-c's (the Optuna study of docs/tuning.md) ...
    assert params.models["lstm_lr_c"].gamma == 0.919 and params.models["lstm_lr_c"].lr == 1.49e-3
    assert params.models["lstm"].lr == 2e-4
    # ... whose paper row is the paper profile's
    paper = load_params(PROJECT_ROOT, profiles=["paper"])
    assert (paper.models["lstm_lr_c"].lr, paper.models["lstm_lr_c"].weight_decay, paper.models["lstm_lr_c"].gamma) == (
        1e-4, 3e-4, 0.5)
    assert len(params.models["rnn"].stages) == 3


def test_test_profile_is_valid():
    params = load_params(PROJECT_ROOT, profiles=["test"])
    assert params.train.final_epochs == 1


def test_a_profile_removes_a_variant_with_null(tmp_path):
    """conf/paper.yaml: no exploration trials, so no LSTM-next (it learns from them only);
    the profiled params file (what DVC's foreach reads) has no such variant either."""
    params = write_profiled_params(PROJECT_ROOT, ["paper"], tmp_path / "params.yaml")
    assert "lstm_next" not in params.models and "lstm_dl" in params.models
    assert "lstm_next" not in OmegaConf.load(tmp_path / "params.yaml").models
    assert "lstm_next" in load_params(PROJECT_ROOT).models


# the README ("Params"): an unknown key, a wrong type or an impossible value stops with one
# message naming the dotted key; each case with its whole message
@pytest.mark.parametrize(
    "override, message",
    [
        ("sim.no_such_key=1", "sim.no_such_key: Key 'no_such_key' not in 'SimConfig'"),
        ("sim.substeps=many", "sim.substeps: Value 'many' of type 'str' could not be converted to Integer"),
        ("classes.cake.gains.cls.descent_rate=-0.001", "classes.cake.gains.cls.descent_rate: must be > 0, got -0.001"),
        ("classes.eggplant.gains.cls.ka=[0.003,-0.1,0.003]", "classes.eggplant.gains.cls.ka: must be > 0, got -0.1"),
        ("classes.cake.size.height=[-0.01,0.02]", "classes.cake.size.height: must be > 0, got -0.01"),
        ("classes.cake.shape=sphere", "classes.cake.shape: 'sphere' is not one of cylinder, box, shell"),
        ("classes.cake.material.mu_kinetic=0.9",
         "classes.cake.material.mu_kinetic: 0.9 exceeds mu_static 0.15 (static friction must be >= kinetic)"),
        ("mpc.horizon=40", "mpc.horizon: 40 exceeds preprocess.max_horizon (15)"),
        ("models.lstm.gamma=0.5", "models.lstm.gamma: learning-rate decay needs curriculum: true"),
        ("mpc.sampling.fz=[5.0,1.0]", "mpc.sampling.fz: min 5.0 must be below max 1.0"),
        ("models.lstm_next.regimes=[exploration,sawing]",
         "models.lstm_next.regimes: 'sawing' is not one of tracking, exploration"),
        ("models.lstm_next.regimes=[]",
         "models.lstm_next.regimes: a non-empty list of distinct regimes (tracking, exploration), got []"),
        ("preprocess.source=recordings",
         "models.lstm_next.regimes: ['exploration'], but the recordings (preprocess.source: recordings) are "
         "tracking trials; leave the variant out of this run: "
         "dvc exp run -S preprocess.source=recordings -S '~models.lstm_next'"),
        ("models.lstm_dl.pairing=next", "models.lstm_dl.pairing: lstm_dl's residual uses the paper pairing "
                                        "(its damping law gets the predicted blocks' f_r itself)"),
    ],
)
def test_bad_values_name_the_key(override, message):
    with pytest.raises(ParamsError) as err:
        load_params(PROJECT_ROOT, overrides=[override])
    assert str(err.value) == message


def test_the_readme_example_is_the_real_message():
    """The README's example error is what the schema says, word for word."""
    readme = (PROJECT_ROOT / "README.md").read_text()
    m = re.search(r"one message naming\s+the dotted key, e\.g\. `([\w.]+): (must be > 0, got (-?[\d.]+))`", readme)
    assert m, "README: the Params section's example error is gone"
    key, _, value = m.groups()
    with pytest.raises(ParamsError) as err:
        load_params(PROJECT_ROOT, overrides=[f"{key}={value}"])
    assert str(err.value) == f"{m.group(1)}: {m.group(2)}"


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
