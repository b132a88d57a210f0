"""A copy of the project on the test profile, and the environment a user runs it in.

Shared by the end-to-end, determinism and interruption tests.  The copy holds what a
clone holds (code, stages, conf, dvc.yaml, ...) with ``params.yaml`` = the default params
merged with ``conf/test.yaml``; every subprocess runs with Python's default settings
(bytecode writing on: ``PYTHONDONTWRITEBYTECODE`` removed), as on a user's machine.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Sequence

from pipeline.bench.repro import copy_project, parallel_stage_times

OUTPUTS = ("data", "models", "metrics", "plots", "reports")
# every module of the package, imported the way any CLI call or test run imports it
IMPORT_ALL = ("import importlib, pkgutil, pipeline\n"
              "for m in pkgutil.walk_packages(pipeline.__path__, 'pipeline.'):\n"
              "    if not m.name.endswith('__main__'):\n"
              "        importlib.import_module(m.name)\n")


def user_env(root: Path) -> Dict[str, str]:
    """The environment of a user's shell in ``root``: bytecode on, the copy's code first."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.update(PYTHONPATH=str(root), DVC_NO_ANALYTICS="1")
    return env


def make_copy(root: Path) -> Path:
    """Copy the project into ``root`` (a new directory) with the test profile; ``git init``."""
    return copy_project(root, ["test"])


def run(cmd: Sequence[str], root: Path, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``cmd`` in ``root`` with :func:`user_env`; fail the test with its output if it fails."""
    proc = subprocess.run(list(cmd), cwd=root, env=user_env(root), capture_output=True, text=True)
    if check:
        assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc


def dvc(root: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    return run([sys.executable, "-m", "dvc", *args], root, check=check)


def repro_side_by_side(root: Path) -> subprocess.CompletedProcess:
    """``python -m pipeline.repro --jobs 2``: every stage by its own ``dvc repro -s``, two at a
    time, then ``dvc repro`` on the whole graph, which must find it up to date."""
    return run([sys.executable, "-m", "pipeline.repro", "--jobs", "2"], root)


def import_everything(root: Path) -> None:
    """Import every module of ``pipeline`` from the copy with bytecode writing on."""
    run([sys.executable, "-c", IMPORT_ALL], root)


def output_digests(root: Path, dirs: Sequence[str] = OUTPUTS) -> Dict[str, str]:
    """sha256 of every file under the output directories, by relative path."""
    out = {}
    for d in dirs:
        base = root / d
        if not base.exists():
            continue
        for p in sorted(base.rglob("*")):
            if p.is_file():
                out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def ran_stages(dvc_output: str) -> List[str]:
    """The stages a ``dvc repro`` output says it ran."""
    return [line.split("'")[1] for line in dvc_output.splitlines() if line.startswith("Running stage '")]


def done_stages(repro_output: str) -> List[str]:
    """The stages a ``python -m pipeline.repro`` output says it ran and finished (read as
    ``bench repro --jobs`` reads them)."""
    return list(parallel_stage_times(repro_output.splitlines(), time.perf_counter)[0])
