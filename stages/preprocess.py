"""DVC stage `preprocess`: trials -> data/blocks (normalised block datasets) + the D1/D2 embedding."""

import logging
import sys
from pathlib import Path

from pipeline.config import load_params
from pipeline.data.preprocess import preprocess, trials_dir_for
from pipeline.errors import ArgumentParser, cli


@cli
def main() -> None:
    ArgumentParser(description=__doc__).parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    params = load_params()
    preprocess(params, trials_dir_for(params), Path("data/blocks"),
               embedding_plot=Path("plots/embedding.png"), embedding_metrics=Path("metrics/embedding.json"))


if __name__ == "__main__":
    sys.exit(main())
