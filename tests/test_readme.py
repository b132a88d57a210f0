"""Every command in the README's code blocks exists, with its subcommands and flags.

Each shell line of a code block is split into commands (``&&``, comments dropped) and each
command is checked without running it:

* ``python -m pipeline.X ...`` and ``python stages/X.py ...``: the real entry point runs in
  this process up to its argument parser, which must accept the whole command line (the
  parser is stopped right after parsing, before any work); ``--set`` / ``-S`` values must
  name real params keys and validate;
* ``dvc ...``: DVC's own parser accepts it, stage targets exist in ``dvc.yaml``;
* ``pip install ...``: the extras exist in ``pyproject.toml``;
* ``optuna-dashboard URL``: the dashboard extra declares the tool.
"""

from __future__ import annotations

import argparse
import re
import runpy
import shlex
import sys
import tomllib
from typing import List

import pytest
import yaml

from pipeline.config import PROJECT_ROOT, load_params

README = PROJECT_ROOT / "README.md"


def readme_commands(text: str) -> List[List[str]]:
    """The commands of the README's shell code blocks (```` ```bash ````, ``sh``, ``shell``), as argument lists."""
    blocks = re.findall(r"^```(?:bash|sh|shell)\n(.*?)^```", text, flags=re.S | re.M)
    commands = []
    for block in blocks:
        for line in block.splitlines():
            tokens = shlex.split(line, comments=True)
            cmd: List[str] = []
            for tok in tokens + ["&&"]:
                if tok in ("&&", "||", ";"):
                    if cmd:
                        commands.append(cmd)
                    cmd = []
                else:
                    cmd.append(tok)
    return commands


COMMANDS = readme_commands(README.read_text())


def _id(cmd: List[str]) -> str:
    return " ".join(cmd)[:80]


class _Parsed(Exception):
    """Raised by the patched parser: the command line was accepted."""

    def __init__(self, namespace: argparse.Namespace) -> None:
        super().__init__("parsed")
        self.namespace = namespace


def _parse_only(entry: List[str], argv: List[str], monkeypatch) -> argparse.Namespace:
    """Run the entry point (``["-m", module]`` or ``[script]``) until its top-level parser
    has parsed ``argv``; return the namespace.  A rejected argument fails the test."""
    depth = {"n": 0}
    original = argparse.ArgumentParser.parse_known_args

    def parse_known_args(self, args=None, namespace=None):
        depth["n"] += 1
        try:
            ns, extra = original(self, args, namespace)
        finally:
            depth["n"] -= 1
        if depth["n"] == 0:
            if extra:
                pytest.fail(f"{' '.join(entry + argv)}: rejected by its parser (unrecognized arguments: {extra})")
            raise _Parsed(ns)
        return ns, extra

    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args", parse_known_args)
    monkeypatch.chdir(PROJECT_ROOT)
    try:
        if entry[0] == "-m":
            monkeypatch.setattr(sys, "argv", [entry[1], *argv])
            runpy.run_module(entry[1], run_name="__main__", alter_sys=True)
        else:
            monkeypatch.setattr(sys, "argv", [entry[0], *argv])
            runpy.run_path(str(PROJECT_ROOT / entry[0]), run_name="__main__")
    except _Parsed as done:
        return done.namespace
    except SystemExit as exc:
        pytest.fail(f"{' '.join(entry + argv)}: rejected by its parser (exit {exc.code})")
    pytest.fail(f"{' '.join(entry + argv)}: never parsed its arguments")


def _stage_names() -> set:
    dvc = yaml.safe_load((PROJECT_ROOT / "dvc.yaml").read_text())
    params = yaml.safe_load((PROJECT_ROOT / "params.yaml").read_text())
    names = set()
    for name, stage in dvc["stages"].items():
        if "foreach" in stage:
            key = stage["foreach"].strip("${} ")
            names |= {f"{name}@{k}" for k in params[key]}
        else:
            names.add(name)
    return names


def test_the_readme_has_commands():
    programs = {c[0] for c in COMMANDS}
    assert {"pip", "dvc", "python", "optuna-dashboard"} <= programs, programs
    assert sum(c[:2] == ["python", "-m"] for c in COMMANDS) >= 10


@pytest.mark.parametrize("cmd", COMMANDS, ids=_id)
def test_readme_command_exists(cmd, monkeypatch, capsys):
    prog, args = cmd[0], cmd[1:]
    if prog == "python":
        entry = args[:2] if args[0] == "-m" else args[:1]
        if entry[0] != "-m":
            assert (PROJECT_ROOT / entry[0]).is_file(), entry[0]
        ns = _parse_only(entry, args[len(entry):], monkeypatch)
        sets = getattr(ns, "set", None) or getattr(ns, "overrides", None) or []
        params = load_params(PROJECT_ROOT, overrides=sets)  # the keys exist and the values validate
        if getattr(ns, "model", None) is not None:
            assert ns.model in params.models, f"--model {ns.model}: no such variant in params.yaml"
        if getattr(ns, "object", None) is not None:
            assert ns.object in params.classes, f"--object {ns.object}: no such class in params.yaml"
    elif prog == "dvc":
        from dvc.cli import parse_args

        ns = parse_args(args)
        for target in getattr(ns, "targets", None) or []:
            assert target in _stage_names(), f"dvc {args[0]}: no stage '{target}' in dvc.yaml"
        if getattr(ns, "set_param", None):
            load_params(PROJECT_ROOT, overrides=ns.set_param)
    elif prog == "pip":
        assert args[0] == "install", cmd
        project = tomllib.loads((PROJECT_ROOT / "pyproject.toml").read_text())["project"]
        for spec in args[1:]:
            m = re.fullmatch(r"\.(?:\[([\w,-]+)\])?", spec.strip("'\""))
            if m and m.group(1):
                for extra in m.group(1).split(","):
                    assert extra in project["optional-dependencies"], f"pip install {spec}: no extra '{extra}'"
            elif spec != "-e" and not m:
                assert re.fullmatch(r"[A-Za-z0-9_.-]+(==[\w.+]+)?", spec), spec
    elif prog == "optuna-dashboard":
        project = tomllib.loads((PROJECT_ROOT / "pyproject.toml").read_text())["project"]
        assert any(d.startswith("optuna-dashboard") for d in project["optional-dependencies"]["dashboard"])
        assert re.match(r"^(sqlite:///|postgresql://)", args[0]), args
    else:
        pytest.fail(f"README: unknown program {prog!r} in {' '.join(cmd)}; teach tests/test_readme.py")


def test_a_wrong_flag_is_caught(monkeypatch):
    """The check can fail: a flag the CLI does not have is rejected."""
    with pytest.raises(pytest.fail.Exception, match="rejected by its parser"):
        _parse_only(["-m", "pipeline.sim"], ["trial", "--object", "cake", "--no-such-flag"], monkeypatch)
