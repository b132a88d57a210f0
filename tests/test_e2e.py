"""End to end: ``dvc repro`` on a copy of the project with the small test profile."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.config import PROJECT_ROOT, write_profiled_params

COPY = ["pipeline", "stages", "conf", "dvc.yaml", "pyproject.toml", ".dvc/config", ".dvcignore", ".gitignore"]


def _run(cmd, cwd, env):
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc.stdout


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = tmp_path_factory.mktemp("project")
    for item in COPY:
        src = PROJECT_ROOT / item
        if not src.exists():
            continue
        dst = root / item
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(src, dst)
    write_profiled_params(PROJECT_ROOT, ["test"], root / "params.yaml")
    env = dict(os.environ, PYTHONPATH=str(root), DVC_NO_ANALYTICS="1")
    _run(["git", "init", "-q"], root, env)
    _run([sys.executable, "-m", "dvc", "repro"], root, env)
    return root, env


def test_repro_writes_every_stage_output(project):
    root, _ = project
    classes = sorted(p.name for p in (root / "data" / "trials").iterdir())
    assert len(classes) == 9
    for name in ("train", "val", "test"):
        assert (root / "data" / "blocks" / f"{name}.npz").exists()
    assert json.loads((root / "metrics" / "embedding.json").read_text())
    for model in ("rnn", "lstm", "lstm_c", "lstm_lr_c"):
        assert list((root / "models" / model).glob("seed*/model.pt")), model
        assert (root / "plots" / "train" / model / "seed0" / "metrics.json").exists()  # DVCLive
        metrics = json.loads((root / "metrics" / "evaluate" / f"{model}.json").read_text())
        assert metrics
        mpc = json.loads((root / "metrics" / "mpc" / f"{model}.json").read_text())
        assert set(mpc["classes"]) == set(classes)
    report = (root / "reports" / "report.md").read_text()
    assert "LSTM-lr-c" in report


def test_second_repro_does_nothing(project):
    root, env = project
    out = _run([sys.executable, "-m", "dvc", "status"], root, env)
    assert "changed" not in out, out


def test_metrics_and_plots_are_visible_to_dvc(project):
    root, env = project
    out = _run([sys.executable, "-m", "dvc", "metrics", "show", "--json"], root, env)
    shown = json.dumps(json.loads(out))
    for name in ("embedding.json", "evaluate/lstm_lr_c.json", "mpc/lstm_lr_c.json"):
        assert name in shown, name


def test_one_class_edit_reruns_only_that_class(project):
    root, env = project
    params_file = root / "params.yaml"
    original = params_file.read_text()
    try:
        import yaml

        data = yaml.safe_load(original)
        data["classes"]["cake"]["material"]["stiffness"] *= 1.5
        params_file.write_text(yaml.safe_dump(data, sort_keys=False))
        status = json.loads(_run([sys.executable, "-m", "dvc", "status", "--json"], root, env))
        changed = set(status)
        assert "collect@cake" in changed
        assert not any(s.startswith("collect@") and s != "collect@cake" for s in changed), changed
    finally:
        params_file.write_text(original)
