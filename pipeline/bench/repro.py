"""Per-stage wall time of ``dvc repro`` from nothing, in a temporary copy of the project.

Copies the code and configuration (no data, models or DVC cache) into a temporary
directory, writes its ``params.yaml`` (``--profile NAME`` merges ``conf/NAME.yaml``, e.g.
``--profile test`` for a quick run; none: the default params), ``git init`` and runs
``dvc repro`` there.  Each stage's time is measured from the moment DVC announces it
(``Running stage 'NAME':``, read from its unbuffered output as it runs) to the next
announcement or the end of the run, so it includes DVC's own hashing and caching of the
stage's outputs and the stage times add up to the whole run.  ``groups`` sums the stages
of a ``foreach`` (``collect@banana`` + ... -> ``collect``).

``--jobs N`` (N >= 2) runs ``python -m pipeline.repro --jobs N`` instead (independent stages
side by side, :mod:`pipeline.repro`) and reads each stage's time from its ``done STAGE in S
s`` lines: a stage's own ``dvc repro -s`` process, DVC's start-up and caching included. Those
stages overlap, so their times add up to more than the run; ``cores`` says how many cores
each stage was given.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

from pipeline.config import PROJECT_ROOT, write_profiled_params

# what a fresh clone needs to run the pipeline (no data/, models/, metrics/, DVC cache)
PROJECT_FILES = ("pipeline", "stages", "conf", "dvc.yaml", "pyproject.toml", ".dvc/config", ".dvcignore", ".gitignore")
_RUNNING = re.compile(r"Running stage '([^']+)'")
_STARTED = re.compile(r"\] start (\S+) \((\d+) cores?\)")
_DONE = re.compile(r"\] done (\S+) in ([0-9.]+) s")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", action="append", default=[], metavar="NAME",
                        help="merge conf/NAME.yaml into the copy's params (e.g. test); repeatable")
    parser.add_argument("--keep", metavar="DIR", help="run in DIR (new or empty) and keep it")
    parser.add_argument("--log", metavar="FILE", help="write dvc's full output to FILE")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="1: dvc repro (default); N >= 2: python -m pipeline.repro --jobs N (stages side by side)")


def copy_project(dest: Path, profiles: Sequence[str], root: Path = PROJECT_ROOT) -> Path:
    """The project's code and config in ``dest`` (new or empty) with the profiled
    ``params.yaml``, as a git repo: what a fresh clone has before ``dvc repro``."""
    dest.mkdir(parents=True, exist_ok=True)
    if any(dest.iterdir()):
        raise ValueError(f"{dest}: not empty")
    for item in PROJECT_FILES:
        src = root / item
        if not src.exists():
            continue
        dst = dest / item
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(src, dst)
    write_profiled_params(root, list(profiles), dest / "params.yaml")
    subprocess.run(["git", "init", "-q"], cwd=dest, check=True)
    return dest


def stage_times(lines: Iterable[str], clock: Callable[[], float]) -> Tuple[List[Tuple[str, float]], float, float]:
    """``[(stage, seconds)]`` in run order, the total and DVC's start-up (from the start to
    its first ``Running stage`` line; the whole run when no stage runs), from DVC's output
    ``lines`` (consumed as they are produced; ``clock()`` is read at each stage line and at
    the end): start-up and stages add up to the total."""
    start = clock()
    stages: List[Tuple[str, float]] = []
    current: Optional[str] = None
    t_current = start
    first: Optional[float] = None  # the first stage line's reading
    for line in lines:
        m = _RUNNING.search(line)
        if m:
            now = clock()
            if current is not None:
                stages.append((current, now - t_current))
            else:
                first = now
            current, t_current = m.group(1), now
    end = clock()
    if current is not None:
        stages.append((current, end - t_current))
    return stages, end - start, (end if first is None else first) - start


def parallel_stage_times(lines: Iterable[str], clock: Callable[[], float]) -> Tuple[Dict[str, float], Dict[str, int], List[str], float]:
    """From ``python -m pipeline.repro``'s output ``lines``: ``({stage: seconds}, {stage:
    cores}, stages in start order, the total by ``clock``)``."""
    start = clock()
    times: Dict[str, float] = {}
    cores: Dict[str, int] = {}
    order: List[str] = []
    for line in lines:
        m = _STARTED.search(line)
        if m:
            order.append(m.group(1))
            cores[m.group(1)] = int(m.group(2))
            continue
        m = _DONE.search(line)
        if m:
            times[m.group(1)] = float(m.group(2))
    return times, cores, order, clock() - start


def group_times(stages: Sequence[Tuple[str, float]]) -> Dict[str, float]:
    """Stage times summed per ``foreach`` group (the name before ``@``), in run order."""
    groups: Dict[str, float] = {}
    for name, s in stages:
        key = name.split("@", 1)[0]
        groups[key] = groups.get(key, 0.0) + s
    return groups


def run(args: argparse.Namespace) -> dict:
    profiles = list(getattr(args, "profile", []) or [])
    keep = getattr(args, "keep", None)
    jobs = int(getattr(args, "jobs", 1) or 1)
    if jobs < 1:
        raise ValueError(f"--jobs: must be >= 1, got {jobs}")
    tmp = None
    if keep:
        root = Path(keep).resolve()
    else:
        tmp = tempfile.mkdtemp(prefix="cutting-repro-")
        root = Path(tmp) / "project"
    try:
        copy_project(root, profiles)
        env = dict(os.environ, PYTHONPATH=str(root), PYTHONUNBUFFERED="1", DVC_NO_ANALYTICS="1")
        log_path = getattr(args, "log", None)
        log = open(log_path, "w") if log_path else None
        output: List[str] = []

        def lines(proc: subprocess.Popen) -> Iterable[str]:
            assert proc.stdout is not None
            for line in proc.stdout:
                output.append(line)
                if log:
                    log.write(line)
                    log.flush()
                yield line

        cmd = ["-m", "dvc", "repro"] if jobs == 1 else ["-m", "pipeline.repro", "--jobs", str(jobs)]
        proc = subprocess.Popen([sys.executable, *cmd], cwd=root, env=env, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        cores: Dict[str, int] = {}
        try:
            if jobs == 1:
                stages, total, startup = stage_times(lines(proc), time.perf_counter)
            else:
                times, cores, order, total = parallel_stage_times(lines(proc), time.perf_counter)
                stages, startup = [(name, times[name]) for name in order if name in times], 0.0
        finally:
            rc = proc.wait()
            if log:
                log.close()
        if rc != 0:
            tail = "".join(output[-40:])
            raise RuntimeError(f"{' '.join(cmd[1:])} failed (exit {rc}) in {root}:\n{tail}")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return {
        "profile": profiles or ["default"],
        "stages": dict(stages),
        "order": [name for name, _ in stages],
        "groups": group_times(stages),
        "total_s": total,
        "startup_s": startup,
        "jobs": jobs,
        "cores": cores,
        "cpu_count": os.cpu_count(),
        "kept": str(root) if keep else None,
    }


def describe(r: dict) -> str:
    total = r["total_s"]
    jobs = r.get("jobs", 1)
    width = max([len(n) for n in r["order"]] + [12])
    how = "dvc repro" if jobs == 1 else f"python -m pipeline.repro --jobs {jobs}"
    rows = [f"{how} from nothing ({'+'.join(r['profile'])} params, {r['cpu_count']} CPUs): {total:.1f} s",
            f"  {'stage':<{width}}  {'seconds':>8}  {'share':>6}" + ("  cores" if jobs > 1 else "")]
    for name in r["order"]:
        s = r["stages"][name]
        rows.append(f"  {name:<{width}}  {s:8.1f}  {100 * s / total:5.1f}%"
                    + (f"  {r['cores'].get(name, '?'):>5}" if jobs > 1 else ""))
    if jobs == 1:
        rows.append(f"  {'(DVC start-up)':<{width}}  {r['startup_s']:8.1f}  {100 * r['startup_s'] / total:5.1f}%")
    else:
        rows.append(f"  stages side by side: their times add up to {sum(r['stages'].values()):.1f} s")
    rows.append("  by group: " + ", ".join(f"{k} {v:.1f} s" for k, v in r["groups"].items()))
    return "\n".join(rows)
