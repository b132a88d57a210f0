"""The same params give byte-identical outputs in two separate runs (separate processes,
separate project directories).

Fast: collect one class, and train + evaluate one model on the same blocks, twice each in
two concurrent subprocesses; every output file must be byte-identical.  Slow: the whole
test-profile pipeline in two copies of the project, by ``dvc repro`` and by ``python -m
pipeline.repro``, every file of data/, models/, metrics/, plots/ and reports/ and the
``dvc.lock`` compared.  PNGs carry no version metadata.
"""

from __future__ import annotations

import os
import subprocess
import sys
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import List

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402
from conftest import make_blocks_dir  # noqa: E402
from project_copy import dvc, make_copy, output_digests, run  # noqa: E402

from pipeline.config import PROJECT_ROOT, write_profiled_params  # noqa: E402
from pipeline.evaluation.figures import save_png  # noqa: E402


def _stage(root: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = str(PROJECT_ROOT)
    proc = subprocess.run([sys.executable, str(PROJECT_ROOT / "stages" / f"{args[0]}.py"), *args[1:]], cwd=root,
                          env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _twice(roots: List[Path], *args: str) -> None:
    with ThreadPoolExecutor(max_workers=len(roots)) as pool:
        list(pool.map(lambda r: _stage(r, *args), roots))


def _same_files(a: Path, b: Path, dirs) -> int:
    da, db = output_digests(a, dirs), output_digests(b, dirs)
    assert da, f"no outputs under {a}"
    assert sorted(da) == sorted(db)
    differ = [f for f in da if da[f] != db[f]]
    assert not differ, f"differ between the two runs: {differ}"
    return len(da)


@pytest.fixture
def two_projects(tmp_path):
    roots = [tmp_path / "a", tmp_path / "b"]
    for r in roots:
        r.mkdir()
        write_profiled_params(PROJECT_ROOT, ["test"], r / "params.yaml")
    return roots


def test_collect_is_byte_identical_across_processes(two_projects):
    _twice(two_projects, "collect", "cake")
    assert _same_files(*two_projects, ["data"]) >= 4  # 3 trials + index.json


def test_train_and_evaluate_are_byte_identical_across_processes(two_projects):
    for r in two_projects:
        make_blocks_dir(r / "data", classes={"banana": "seen", "cake": "seen", "cheese": "unseen"})
    _twice(two_projects, "train", "lstm")
    _twice(two_projects, "evaluate", "lstm")
    n = _same_files(*two_projects, ["models", "metrics", "plots"])
    assert n >= 6  # 2 seeds x (model.pt, curve.csv), the plots csv, metrics json, evaluate csv


def _png_text_chunks(data: bytes) -> List[bytes]:
    """The keywords of a PNG's tEXt/zTXt/iTXt chunks."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    out, i = [], 8
    while i < len(data):
        n = int.from_bytes(data[i:i + 4], "big")
        kind = data[i + 4:i + 8]
        body = data[i + 8:i + 8 + n]
        assert zlib.crc32(kind + body) == int.from_bytes(data[i + 8 + n:i + 12 + n], "big")
        if kind in (b"tEXt", b"zTXt", b"iTXt"):
            out.append(body.split(b"\0", 1)[0])
        i += 12 + n
    return out


def test_pngs_carry_no_version_metadata(tmp_path):
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    save_png(fig, tmp_path / "a.png")
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    save_png(fig, tmp_path / "b.png")
    data = (tmp_path / "a.png").read_bytes()
    assert b"Software" not in _png_text_chunks(data) and b"atplotlib" not in data
    assert data == (tmp_path / "b.png").read_bytes()


def test_every_savefig_goes_through_the_one_helper():
    calls = [p for p in (PROJECT_ROOT / "pipeline").rglob("*.py") if ".savefig(" in p.read_text()]
    assert [p.relative_to(PROJECT_ROOT).as_posix() for p in calls] == ["pipeline/evaluation/figures.py"]


@pytest.mark.slow
def test_whole_pipeline_is_byte_identical_across_runs(tmp_path):
    """The second run is ``python -m pipeline.repro``: the stages side by side, one core each,
    give the files and the ``dvc.lock`` of ``dvc repro``."""
    roots = [make_copy(tmp_path / "a"), make_copy(tmp_path / "b")]
    # one after the other: each run as alone on the machine as a user's
    dvc(roots[0], "repro")
    run([sys.executable, "-m", "pipeline.repro", "--jobs", "2"], roots[1])
    assert _same_files(*roots, ["data", "models", "metrics", "plots", "reports"]) > 50
    assert (roots[0] / "dvc.lock").read_bytes() == (roots[1] / "dvc.lock").read_bytes()
    for png in (roots[0] / "reports").glob("*.png"):
        assert b"Software" not in _png_text_chunks(png.read_bytes()), png
