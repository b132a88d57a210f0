"""``python -m pipeline.bench NAME [--json]``: the project's speed measurements.

Exit codes: 0 when the benchmark ran (and passed its own checks), 1 when it failed (an
exception, or a check of its ``failures(result)``), 2 on bad input (a bad ``--set``, an
unknown benchmark or flag).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from types import ModuleType
from typing import Dict, List

from pipeline.bench import ENTRIES
from pipeline.errors import ArgumentParser, cli, user_message

EXIT_FAILED = 1


def _summary(mod: ModuleType) -> str:
    return (mod.__doc__ or "").strip().splitlines()[0] if mod.__doc__ else ""


def build_parser() -> tuple[argparse.ArgumentParser, Dict[str, ModuleType]]:
    modules: Dict[str, ModuleType] = {}
    for name in ENTRIES:
        try:
            modules[name] = importlib.import_module(f"pipeline.bench.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"pipeline.bench.{name}":
                raise
    parser = ArgumentParser(prog="python -m pipeline.bench", description=__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="entry", required=True, metavar="NAME")
    for name, mod in modules.items():
        p = sub.add_parser(name, help=_summary(mod), description=mod.__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
        if hasattr(mod, "add_arguments"):
            mod.add_arguments(p)
    return parser, modules


@cli
def main(argv: List[str] | None = None) -> int:
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    mod = modules[args.entry]
    try:
        result = mod.run(args)
    except Exception as exc:  # noqa: BLE001 - bad input -> exit 2 (cli); anything else: the benchmark failed
        if user_message(exc) is not None:
            raise
        print(f"error: bench {args.entry} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    failures = list(mod.failures(result)) if hasattr(mod, "failures") else []
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print(mod.describe(result))
    for line in failures:
        print(f"error: bench {args.entry} failed: {line}", file=sys.stderr)
    return EXIT_FAILED if failures else 0


if __name__ == "__main__":
    sys.exit(main())
