"""``python -m pipeline.tune calibrate --object CLASS``: an Optuna study of a class's material
constants against the replay error of its recordings (a synthetic one written here)."""

import shutil

import yaml

from pipeline.config import PROJECT_ROOT
from pipeline.tune.cli import main
from conftest import write_recording


def _root(tmp_path):
    shutil.copy(PROJECT_ROOT / "params.yaml", tmp_path / "params.yaml")
    shutil.copytree(PROJECT_ROOT / "conf", tmp_path / "conf")
    return tmp_path


def test_calibrate_study_writes_the_best_material(tmp_path, capsys):
    root = _root(tmp_path)
    write_recording(root / "data" / "recordings" / "potato" / "synthetic_01.npz")
    rc = main(["calibrate", "--object", "potato", "--n-trials", "2", "--seed", "0", "--root", str(root),
               "--profile", "test"])
    assert rc == 0, capsys.readouterr().err
    best = yaml.safe_load((root / "optuna" / "calibrate-potato-best.yaml").read_text())
    assert set(best["classes"]["potato"]["material"]) == {"flesh_toughness", "flank_pressure", "mu_kinetic"}


def test_calibrate_without_recordings_is_one_line_exit_2(tmp_path, capsys):
    root = _root(tmp_path)
    rc = main(["calibrate", "--object", "potato", "--root", str(root)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no recordings of 'potato'" in err[0]
    assert main(["calibrate", "--object", "tomato", "--root", str(root)]) == 2
