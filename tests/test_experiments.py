"""DVC experiments on a git-initialized copy of the project (test profile): DVCLive's
metrics and plots of training, ``dvc exp run -S`` against the baseline, and the data
source switched by params alone."""

import json
import os
import shutil
import subprocess
import sys

import pytest

from pipeline.bench.repro import copy_project
from pipeline.config import PROJECT_ROOT, load_params, write_profiled_params
from pipeline.dvcgen import code_deps, code_files, is_current

TARGET = "evaluate@lstm_lr_c"


def _run(cmd, cwd, env):
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc.stdout


def test_dvc_yaml_lists_are_generated_from_params():
    assert is_current(PROJECT_ROOT), "dvc.yaml is stale: run python -m pipeline.dvcgen"


def test_stage_code_deps_follow_the_imports(tmp_path):
    """A stage depends on every module its script runs, however deep, and not on what is
    imported only for type checking; a whole package collapses to its directory."""
    files = code_files(PROJECT_ROOT, "stages/train.py")
    assert {"stages/train.py", "pipeline/models/train.py", "pipeline/models/fused.py",  # train -> ensemble -> fused
            "pipeline/data/datasets.py", "pipeline/errors.py"} <= files
    assert not any(f.startswith("pipeline/sim/") for f in code_files(PROJECT_ROOT, "stages/report.py"))
    # a toy project: a.py imports b inside a function and c only for type checking
    pkg = tmp_path / "pipeline"
    (pkg / "sub").mkdir(parents=True)
    (tmp_path / "stages").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("X = 1\n")
    (pkg / "c.py").write_text("Y = 2\n")
    (pkg / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pipeline.c import Y\n"
                              "def f():\n    from pipeline.sub.b import X\n    return X\n")
    (tmp_path / "stages" / "s.py").write_text("import pipeline.a\n")
    assert code_deps(tmp_path, "stages/s.py") == ["stages/s.py", "pipeline/__init__.py", "pipeline/a.py",
                                                  "pipeline/sub"]


def test_declared_code_deps_are_stage_deps(tmp_path):
    """Code a module runs without importing it (the C++ sources pipeline/models/native.py
    compiles) is a dep of every stage that imports the module, through its CODE_DEPS."""
    assert "pipeline/models/csrc" in code_files(PROJECT_ROOT, "stages/mpc.py")
    pkg = tmp_path / "pipeline"
    (pkg / "csrc").mkdir(parents=True)
    (tmp_path / "stages").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "csrc" / "k.cpp").write_text("int k;\n")
    (pkg / "n.py").write_text('CODE_DEPS = ("csrc",)\n')
    (pkg / "m.py").write_text("Z = 3\n")
    (tmp_path / "stages" / "s.py").write_text("import pipeline.n\n")
    assert code_deps(tmp_path, "stages/s.py") == ["stages/s.py", "pipeline/__init__.py", "pipeline/csrc",
                                                  "pipeline/n.py"]


@pytest.mark.parametrize("source", ["trials", "recordings"])
def test_preprocess_depends_on_the_source_of_params(tmp_path, monkeypatch, source):
    from dvc.repo import Repo

    shutil.copy2(PROJECT_ROOT / "dvc.yaml", tmp_path / "dvc.yaml")
    import yaml

    write_profiled_params(PROJECT_ROOT, ["test"], tmp_path / "params.yaml")
    params = yaml.safe_load((tmp_path / "params.yaml").read_text())
    params["preprocess"]["source"] = source
    if source == "recordings":  # no exploration trials: the variant that learns from them only is left out
        del params["models"]["lstm_next"]
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    monkeypatch.chdir(tmp_path)  # DVC resolves stage names from the working directory
    repo = Repo.init(tmp_path, no_scm=True)
    (stage,) = repo.stage.collect("preprocess")
    data = [str(d.def_path) for d in stage.deps if str(d.def_path).startswith("data/")]
    assert data == [f"data/{source}"]


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = copy_project(tmp_path_factory.mktemp("exp"), ["test"])
    env = dict(os.environ, PYTHONPATH=str(root), DVC_NO_ANALYTICS="1", GIT_AUTHOR_NAME="t",
               GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t", GIT_COMMITTER_EMAIL="t@t")
    _run([sys.executable, "-m", "pipeline.dvcgen"], root, env)  # the profile's seeds
    _run([sys.executable, "-m", "dvc", "repro", TARGET], root, env)
    _run(["git", "add", "-A"], root, env)
    _run(["git", "commit", "-qm", "baseline"], root, env)
    return root, env


@pytest.mark.slow
def test_exp_run_compares_with_the_baseline(project):
    root, env = project
    dvc = [sys.executable, "-m", "dvc"]
    shown = json.loads(_run([*dvc, "plots", "show", "--json"], root, env))["data"]
    values = shown["training_curves"][0]["content"]["data"]["values"]
    drawn = {v["filename"] for v in values}  # only lstm_lr_c ran
    assert drawn == {"lstm_lr_c/seed0/plots/metrics/train/loss.tsv", "lstm_lr_c/seed0/plots/metrics/val/loss.tsv"}
    assert len(values) == 2 * 2  # 2 epochs of the test profile, train and val
    base = load_params(root).models["lstm_lr_c"].gamma  # the baseline commit's
    assert base != 0.3
    _run([*dvc, "exp", "run", "-S", "models.lstm_lr_c.gamma=0.3", TARGET], root, env)
    exps = json.loads(_run([*dvc, "exp", "show", "--json"], root, env))
    runs = []
    for entry in (e for e in exps if e["rev"] != "workspace"):  # the baseline commit and its experiments
        for rev in [entry, *[e for ex in (entry.get("experiments") or []) for e in ex.get("revs", [])]]:
            data = rev.get("data") or {}
            gamma = data["params"]["params.yaml"]["data"]["models"]["lstm_lr_c"]["gamma"]
            metrics = data.get("metrics", {})
            live = metrics["plots/train/lstm_lr_c/seed0/metrics.json"]["data"]
            test = metrics["metrics/evaluate/lstm_lr_c.json"]["data"]
            runs.append((gamma, live["val"]["loss_h"], test))
    gammas = sorted(r[0] for r in runs)
    assert gammas == sorted([0.3, base]), runs
    by_gamma = {g: (v, t) for g, v, t in runs}
    assert by_gamma[0.3][0] != by_gamma[base][0]  # the experiment trained anew
    assert any(k.startswith("test_mse") for k in by_gamma[0.3][1]), by_gamma[0.3][1]


def test_train_stage_reads_every_train_key_but_the_speed_ones():
    import yaml

    from pipeline.config import TrainConfig

    stage = yaml.safe_load((PROJECT_ROOT / "dvc.yaml").read_text())["stages"]["train"]["do"]
    listed = {p for p in stage["params"] if isinstance(p, str) and p.startswith("train.")}
    # the results depend on neither (tests/test_ensemble.py, tests/test_train*.py)
    speed = {"workers", "steps_per_batch"}
    assert listed == {f"train.{f}" for f in TrainConfig.__dataclass_fields__ if f not in speed}
