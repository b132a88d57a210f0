"""End to end: the whole pipeline from nothing on a copy of the project with the small test
profile, run the way a user runs it (Python's defaults: bytecode writing on).

The run is ``python -m pipeline.repro --jobs 2`` (each stage its own ``dvc repro -s``, two at a
time; it ends with a ``dvc repro`` of the whole graph that must find every stage up to date),
which takes about two thirds of a plain ``dvc repro``'s time on two cores; the tests after it
run ``dvc repro`` and ``dvc status`` themselves.  That both give the same files and
``dvc.lock`` is ``tests/test_determinism.py``'s (slow) whole-pipeline test."""

import json

import pytest
import yaml
from project_copy import done_stages, dvc, import_everything, make_copy, ran_stages, repro_side_by_side

from pipeline.config import load_params
from pipeline.evaluation import report as rp
from pipeline.evaluation.report import MPC_METRICS, fmt, fmt_mean_std

MODELS = ("rnn", "lstm", "lstm_c", "lstm_lr_c", "lstm_dl")
# what editors and tools leave in source folders (each is in .dvcignore)
JUNK = {"pipeline/sim/.env.py.swp": "x", "pipeline/data/collect.py~": "x", "pipeline/models/.DS_Store": "x",
        "pipeline/control/.pytest_cache/v/cache/lastfailed": "{}", "pipeline/data/.mypy_cache/3.11/x.json": "{}",
        "pipeline/models/.ruff_cache/CACHEDIR.TAG": "x", "pipeline/evaluation/.ipynb_checkpoints/a.ipynb": "{}",
        "pipeline/sim/stray.pyc": "x"}


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = make_copy(tmp_path_factory.mktemp("project"))
    done = done_stages(repro_side_by_side(root).stdout)
    assert "collect@banana" in done and "report" in done, done
    return root


def test_repro_writes_every_stage_output(project):
    root = project
    classes = sorted(p.name for p in (root / "data" / "trials").iterdir())
    assert len(classes) == 10  # every class of params.yaml (carrot included)
    for name in ("train", "val", "test"):
        assert (root / "data" / "blocks" / f"{name}.npz").exists()
    assert json.loads((root / "metrics" / "embedding.json").read_text())
    for model in MODELS:
        assert list((root / "models" / model).glob("seed*/model.pt")), model
        assert (root / "plots" / "train" / model / "seed0" / "metrics.json").exists()  # DVCLive
        metrics = json.loads((root / "metrics" / "evaluate" / f"{model}.json").read_text())
        assert metrics
        mpc = json.loads((root / "metrics" / "mpc" / f"{model}.json").read_text())
        assert set(mpc["classes"]) == set(classes)


def test_report_holds_this_runs_numbers(project):
    """Each model's rows of the prediction and closed-loop tables carry the numbers of this
    run's metrics files (a template label alone would not pass)."""
    root = project
    params = load_params(root)
    report = (root / "reports" / "report.md").read_text()
    h = params.evaluate.test_horizon
    for model in MODELS:
        label = params.models[model].label
        ev = json.loads((root / "metrics" / "evaluate" / f"{model}.json").read_text())
        mean, std = ev[f"test_mse_h{h}_mm2"], ev[f"test_mse_h{h}_mm2_std"]
        cells = [fmt_mean_std(mean[p], std.get(p)) for p in ("seen", "unseen", "total")]
        assert all(c != "n/a" for c in cells), (model, cells)
        assert f"| {label} | {' | '.join(cells)} |" in report, (model, cells)
        o = json.loads((root / "metrics" / "mpc" / f"{model}.json").read_text())["overall"]
        row = [fmt(o["trials"])] + [fmt_mean_std(o.get(k), o.get(f"{k}_std")) for k, _ in MPC_METRICS]
        assert f"| {label} | {' | '.join(row)} |" in report, (model, row)
    # every input of the report exists, but the oracle's: it is off by default (mpc.oracle, slow)
    oracle = dict(rp.MPC_EXTRA)["oracle"]
    missing = [line for line in report.splitlines() if rp.NOT_RUN in line and not line.startswith("Every number")]
    assert missing and all(oracle in line for line in missing), [m for m in missing if oracle not in m]


def test_cache_survives_bytecode_editor_and_tool_files(project):
    """After every module of the package is imported with bytecode writing on (what any CLI
    call or test run does) and editors/tools left their files in the source folders (DVC
    dependencies), no stage is changed and a second ``dvc repro`` runs nothing."""
    root = project
    import_everything(root)
    for pkg in ("sim", "data", "models", "control", "evaluation"):
        assert list((root / "pipeline" / pkg / "__pycache__").glob("*.pyc")), f"no bytecode in pipeline/{pkg}"
    for rel, text in JUNK.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    try:
        assert json.loads(dvc(root, "status", "--json").stdout) == {}
        second = dvc(root, "repro").stdout
        assert ran_stages(second) == [], second
    finally:
        for rel in JUNK:
            (root / rel).unlink()


def test_metrics_and_plots_are_visible_to_dvc(project):
    out = dvc(project, "metrics", "show", "--json").stdout
    shown = json.dumps(json.loads(out))
    for name in ("embedding.json", "evaluate/lstm_lr_c.json", "mpc/lstm_lr_c.json"):
        assert name in shown, name


def test_one_class_edit_reruns_only_that_class(project):
    params_file = project / "params.yaml"
    original = params_file.read_text()
    try:
        data = yaml.safe_load(original)
        data["classes"]["cake"]["material"]["stiffness"] *= 1.5
        params_file.write_text(yaml.safe_dump(data, sort_keys=False))
        changed = set(json.loads(dvc(project, "status", "--json").stdout))
        assert "collect@cake" in changed
        assert not any(s.startswith("collect@") and s != "collect@cake" for s in changed), changed
    finally:
        params_file.write_text(original)
