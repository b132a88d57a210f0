"""The paper's tables and figures from this run's metrics and plots.

    python stages/report.py        # writes reports/ (report.md + PNG figures)
"""

import sys

from pipeline.config import load_params
from pipeline.errors import ArgumentParser, cli
from pipeline.evaluation.report import write_report


@cli
def main() -> None:
    ArgumentParser(description=__doc__).parse_args()
    params = load_params()
    print(write_report(params, ".", "reports"))


if __name__ == "__main__":
    sys.exit(main())
