"""DVC stage `collect@<class>`: run the tracking-controller trials of one object class."""

import sys
from pathlib import Path

from pipeline.config import load_params
from pipeline.data.collect import collect_class

if __name__ == "__main__":
    class_name = sys.argv[1]
    params = load_params()
    collect_class(params, class_name, Path("data/trials") / class_name)
