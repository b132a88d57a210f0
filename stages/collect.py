"""DVC stage `collect@<class>`: run the tracking-controller trials of one object class.

    python stages/collect.py CLASS
"""

import sys
from pathlib import Path

from pipeline.config import load_params
from pipeline.data.collect import collect_class
from pipeline.errors import ArgumentParser, cli


@cli
def main() -> None:
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("class_name", metavar="CLASS", help="object class (a key of params.classes)")
    class_name = parser.parse_args().class_name
    params = load_params()
    collect_class(params, class_name, Path("data/trials") / class_name)


if __name__ == "__main__":
    sys.exit(main())
