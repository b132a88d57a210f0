"""The paper's tables and figures from this run's metrics and plots.

    python stages/report.py        # writes reports/ (report.md + PNG figures)
"""

from pipeline.config import load_params
from pipeline.evaluation.report import write_report


def main() -> None:
    params = load_params()
    print(write_report(params, ".", "reports"))


if __name__ == "__main__":
    main()
