"""DVC stage `preprocess`: trials -> data/blocks (normalized block datasets) + the D1/D2 embedding."""

import logging
import sys
from pathlib import Path

from pipeline.atomic import atomic_write_json
from pipeline.config import load_params
from pipeline.data.preprocess import staged_preprocess, trials_dir_for
from pipeline.errors import ArgumentParser, cli
from pipeline.evaluation.embedding import embed_d1_d2


@cli
def main() -> None:
    ArgumentParser(description=__doc__).parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    params = load_params()
    # the embedding runs before data/blocks is replaced: if it fails, no new output is left
    with staged_preprocess(params, trials_dir_for(params), Path("data/blocks")) as res:
        embedding = embed_d1_d2(res.splits["train"], params.preprocess.embedding, params.seed,
                                Path("plots/embedding.png"), others=[res.splits["val"], res.splits["test"]])
        atomic_write_json(Path("metrics/embedding.json"), embedding)


if __name__ == "__main__":
    sys.exit(main())
