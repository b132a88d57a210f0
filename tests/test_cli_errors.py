"""Every stage script and command line refuses bad input with one line on stderr,
``error: <message naming the key or file>``, exit code 2 and no traceback.

Each command runs its real entry point (``__main__``) in a project directory with the test
profile's params; a few also run as subprocesses.
"""

from __future__ import annotations

import os
import runpy
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Dict, List, Tuple

import pytest
import yaml

from pipeline.bench import ENTRIES
from pipeline.config import PROJECT_ROOT, load_params, write_profiled_params
from pipeline.errors import EXIT_BAD_INPUT, ArgumentParser, cli, user_message

STAGES = PROJECT_ROOT / "stages"
BAD_KEY = "error: sim.substeps: must be >= 1, got 0"


def _stage(name: str, *args: str) -> List[str]:
    return [sys.executable, str(STAGES / f"{name}.py"), *args]


def _module(name: str, *args: str) -> List[str]:
    return [sys.executable, "-m", name, *args]


def _cases(good: Path, bad: Path) -> Dict[str, Tuple[List[str], Path, str]]:
    """name -> (command, cwd, the exact stderr line expected)."""
    p = load_params(good)
    classes, models = ", ".join(p.classes), ", ".join(p.models)
    return {
        # a bad params.yaml: the line names the dotted key
        **{f"params-{s}": (_stage(s, *a), bad, BAD_KEY) for s, a in (
            ("collect", ["cake"]), ("preprocess", []), ("train", ["rnn"]), ("evaluate", ["rnn"]),
            ("mpc", ["rnn"]), ("ranking", []), ("report", []), ("velocity_lag", []))},
        "params-sim": (_module("pipeline.sim", "trial", "--object", "cake", "--root", str(bad)), bad, BAD_KEY),
        "params-tune": (_module("pipeline.tune", "train", "--model", "rnn", "--root", str(bad)), bad, BAD_KEY),
        "params-bench": (_module("pipeline.bench", "sim", "--set", "sim.substeps=0"), good, BAD_KEY),
        # a missing input file: the line names it
        "missing-preprocess": (_stage("preprocess"), good,
                               "error: data/trials: trials directory not found (source: trials)"),
        "missing-train": (_stage("train", "rnn"), good,
                          "error: data/blocks/train.npz: missing (run the preprocess stage)"),
        "missing-velocity_lag": (_stage("velocity_lag"), good,
                                 "error: data/blocks/train.npz: no blocks file (run the preprocess stage)"),
        "missing-lag-train": (_stage("train", "lstm_dl"), good,
                              "error: metrics/velocity_lag.json: no fitted velocity lag (run the velocity_lag stage: "
                              "dvc repro velocity_lag)"),
        "missing-evaluate": (_stage("evaluate", "rnn"), good,
                             "error: data/blocks/stats.json: normalizer statistics not found (run the preprocess stage)"),
        "missing-mpc": (_stage("mpc", "rnn"), good, "error: models/rnn: no trained model 'rnn' (run the train stage)"),
        "missing-recordings": (_module("pipeline.recordings", "import", "no/such/dir", "out"), good,
                               "error: no/such/dir: recordings directory not found"),
        "missing-tune": (_module("pipeline.tune", "train", "--model", "rnn", "--root", str(good)), good,
                         f"error: {good / 'conf' / 'tune' / 'train.yaml'}: no search-space file"),
        # a bad argument
        "arg-collect": (_stage("collect", "durian"), good, f"error: classes.durian: no such class (known: {classes})"),
        "arg-train": (_stage("train", "gru"), good, f"error: models.gru: no such model variant (have {models})"),
        "arg-evaluate": (_stage("evaluate", "--baseline", "oracle"), good,
                         "error: evaluate.py: argument --baseline: invalid choice: 'oracle' (choose from 'const_velocity', 'damping_law', 'damping_law_lagged', 'damping_law_identified')"),
        "arg-mpc": (_stage("mpc", "gru"), good, f"error: mpc.py: models.gru: no such model variant (known: {models})"),
        "arg-preprocess": (_stage("preprocess", "--fast"), good, "error: preprocess.py: unrecognized arguments: --fast"),
        "arg-report": (_stage("report", "extra"), good, "error: report.py: unrecognized arguments: extra"),
        "arg-ranking": (_stage("ranking", "extra"), good, "error: ranking.py: unrecognized arguments: extra"),
        "arg-velocity_lag": (_stage("velocity_lag", "extra"), good,
                             "error: velocity_lag.py: unrecognized arguments: extra"),
        "arg-sim": (_module("pipeline.sim", "trial", "--object", "durian", "--root", str(good)), good,
                    f"error: classes.durian: no such class (have {classes})"),
        "arg-tune": (_module("pipeline.tune", "train", "--model", "gru", "--root", str(good)), good,
                     f"error: --model: 'gru' is not a model variant (have {models})"),
        "arg-bench": (_module("pipeline.bench", "gpu"), good,
                      "error: python -m pipeline.bench: argument NAME: invalid choice: 'gpu' "
                      f"(choose from {', '.join(repr(e) for e in ENTRIES)})"),
        "arg-recordings": (_module("pipeline.recordings", "export"), good,
                           "error: python -m pipeline.recordings: argument command: invalid choice: 'export' "
                           "(choose from 'import')"),
    }


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    """(good, bad): project directories with the test profile's params.yaml, and with one bad key."""
    good = tmp_path_factory.mktemp("good")
    write_profiled_params(PROJECT_ROOT, ["test"], good / "params.yaml")
    bad = tmp_path_factory.mktemp("bad")
    data = yaml.safe_load((good / "params.yaml").read_text())
    data["sim"]["substeps"] = 0
    (bad / "params.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return good, bad


CASE_NAMES = [
    *(f"params-{s}" for s in ("collect", "preprocess", "train", "evaluate", "mpc", "ranking", "report", "velocity_lag",
                              "sim", "tune", "bench")),
    *(f"missing-{s}" for s in ("preprocess", "train", "lag-train", "velocity_lag", "evaluate", "mpc", "recordings",
                               "tune")),
    *(f"arg-{s}" for s in ("collect", "train", "evaluate", "mpc", "preprocess", "report", "ranking", "velocity_lag",
                           "sim", "tune", "bench", "recordings")),
]
# run as real subprocesses too (the others run the same entry point in this process: faster)
SUBPROCESS_CASES = ("params-train", "missing-mpc", "arg-collect", "arg-tune", "params-sim", "missing-recordings")


def _error_lines(stderr: str) -> List[str]:
    # pybullet's C module prints its build time on import; not ours to silence
    return [line for line in stderr.splitlines() if line.strip() and not line.startswith("pybullet build time")]


def _run_in_process(cmd: List[str], cwd: Path, monkeypatch) -> int:
    monkeypatch.chdir(cwd)
    try:
        if cmd[1] == "-m":
            monkeypatch.setattr(sys, "argv", [cmd[2], *cmd[3:]])
            runpy.run_module(cmd[2], run_name="__main__", alter_sys=True)
        else:
            monkeypatch.setattr(sys, "argv", cmd[1:])
            runpy.run_path(cmd[1], run_name="__main__")
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 1
    return 0


@pytest.mark.parametrize("case", CASE_NAMES)
def test_bad_input_is_one_line_and_exit_2(dirs, case, monkeypatch, capfd):
    cmd, cwd, expected = _cases(*dirs)[case]
    rc = _run_in_process(cmd, cwd, monkeypatch)  # an uncaught exception fails the test: no traceback
    err = capfd.readouterr().err
    assert _error_lines(err) == [expected], err[-3000:]
    assert rc == EXIT_BAD_INPUT, err[-3000:]


def test_as_subprocesses(dirs):
    """The same for real processes, as a user's shell runs them."""
    cases = _cases(*dirs)

    def run(name):
        cmd, cwd, _ = cases[name]
        env = dict(os.environ, PYTHONPATH=str(PROJECT_ROOT))
        return name, subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)

    with ThreadPoolExecutor(max_workers=3) as pool:
        procs = dict(pool.map(run, SUBPROCESS_CASES))
    for name, proc in procs.items():
        assert "Traceback" not in proc.stderr, (name, proc.stderr[-3000:])
        assert _error_lines(proc.stderr) == [cases[name][2]], (name, proc.stderr[-3000:])
        assert proc.returncode == EXIT_BAD_INPUT, name


def test_every_stage_and_cli_is_covered():
    stages = {p.stem for p in STAGES.glob("*.py")}
    for kind in ("params", "arg"):
        covered = {c.split("-", 1)[1] for c in CASE_NAMES if c.startswith(kind)}
        assert stages | {"sim", "recordings", "tune", "bench"} - ({"recordings"} if kind == "params" else set()) \
            <= covered, (kind, stages - covered)


# ---------------------------------------------------------------- the helper itself
def test_library_value_errors_keep_their_traceback():
    """A ValueError raised inside numpy is a bug, not bad input: it is not turned into a line."""
    import numpy as np

    try:
        np.zeros(3).reshape(2, 2)
    except ValueError as exc:
        assert user_message(exc) is None
    with pytest.raises(ValueError, match="reshape"):
        cli(lambda: np.zeros(3).reshape(2, 2))()


def test_cli_maps_project_errors_and_missing_files(capsys, tmp_path):
    from pipeline.config import ParamsError

    def bad_params():
        raise ParamsError("train.seeds: needs at least one seed")

    assert cli(bad_params)() == 2
    assert capsys.readouterr().err == "error: train.seeds: needs at least one seed\n"
    missing = tmp_path / "nothing.npz"
    assert cli(lambda: open(missing))() == 2
    assert capsys.readouterr().err == f"error: {missing}: no such file or directory\n"
    assert cli(lambda: 3)() == 3 and cli(lambda: None)() == 0


def test_argument_errors_are_one_line(capsys):
    parser = ArgumentParser(prog="prog")
    parser.add_argument("--n", type=int)
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["--n", "x"])
    assert exc.value.code == 2
    assert capsys.readouterr().err == "error: prog: argument --n: invalid int value: 'x'\n"


# ---------------------------------------------------------------- python -m pipeline.bench
def test_bench_help_describes_each_benchmark(capsys):
    from pipeline.bench.__main__ import build_parser

    parser, modules = build_parser()
    assert set(modules) == set(ENTRIES)
    text = parser.format_help()
    for name, mod in modules.items():
        first = " ".join(mod.__doc__.strip().splitlines()[0].split())
        assert name in text and first[:40] in " ".join(text.split()), name
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["sim", "--help"])
    assert exc.value.code == 0
    assert "real-time factor" in capsys.readouterr().out


def test_bench_exits_non_zero_when_a_benchmark_fails(monkeypatch, capsys):
    from pipeline.bench import __main__ as bench
    from pipeline.bench import preprocess

    def broken(args):
        raise RuntimeError("the peer diverged")

    monkeypatch.setattr(preprocess, "run", broken)
    assert bench.main(["preprocess"]) == bench.EXIT_FAILED
    assert capsys.readouterr().err == "error: bench preprocess failed: RuntimeError: the peer diverged\n"
    monkeypatch.setattr(preprocess, "run", lambda args: {"steps_per_s": 1.0})
    monkeypatch.setattr(preprocess, "describe", lambda r: "fine")
    monkeypatch.setattr(preprocess, "failures", lambda r: ["steps_per_s 1.0 < 1e5"], raising=False)
    assert bench.main(["preprocess", "--json"]) == bench.EXIT_FAILED
    out = capsys.readouterr()
    assert out.out == '{"steps_per_s": 1.0}\n' and out.err == "error: bench preprocess failed: steps_per_s 1.0 < 1e5\n"
    monkeypatch.setattr(preprocess, "failures", lambda r: [])
    assert bench.main(["preprocess"]) == 0
