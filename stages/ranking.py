"""DVC stage `ranking`: decision states of the test exploration trials, their candidates and
the simulator's costs (pipeline/evaluation/ranking.py), shared by every evaluate stage.

Writes data/ranking/states.npz and data/ranking/summary.json.
"""

import logging
import sys
from pathlib import Path

from pipeline.config import load_params
from pipeline.errors import ArgumentParser, cli
from pipeline.evaluation.ranking import build_states, write_states_summary


@cli
def main() -> None:
    ArgumentParser(description=__doc__).parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    params = load_params()
    states = build_states(params, Path("data/trials"), progress=True)
    states.save(Path("data/ranking/states.npz"))
    write_states_summary(states, Path("data/ranking/summary.json"))


if __name__ == "__main__":
    sys.exit(main())
