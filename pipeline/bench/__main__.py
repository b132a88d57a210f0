from __future__ import annotations

import argparse
import importlib
import json
import sys

from pipeline.bench import ENTRIES


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.bench", description=__doc__)
    sub = parser.add_subparsers(dest="entry", required=True)
    modules = {}
    for name in ENTRIES:
        try:
            mod = importlib.import_module(f"pipeline.bench.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"pipeline.bench.{name}":
                raise
            continue
        modules[name] = mod
        p = sub.add_parser(name, help=(mod.__doc__ or "").strip().splitlines()[0] if mod.__doc__ else None)
        p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
        if hasattr(mod, "add_arguments"):
            mod.add_arguments(p)
    args = parser.parse_args(argv)
    mod = modules[args.entry]
    result = mod.run(args)
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print(mod.describe(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
