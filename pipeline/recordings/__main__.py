"""Command line: ``python -m pipeline.recordings import SRC_DIR OUT_DIR [--rate HZ] [--max-gap-ms MS]``."""

from __future__ import annotations

import logging
import sys

from pipeline.data.recordings import import_recordings
from pipeline.errors import ArgumentParser, cli


@cli
def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="python -m pipeline.recordings",
                                     description="Import real cutting recordings (ROS topic exports).")
    sub = parser.add_subparsers(dest="command", required=True)
    imp = sub.add_parser("import", help="convert SRC_DIR/DATE/NN topic exports into OUT_DIR/<object>/*.npz trials")
    imp.add_argument("src", metavar="SRC_DIR", help="folder with DATE/NN/{positions,forces,f_ref,trajectory}.txt "
                                                    "and descriptions.csv")
    imp.add_argument("out", metavar="OUT_DIR", help="where the trials go, e.g. data/recordings")
    imp.add_argument("--rate", type=float, default=200.0, help="uniform sampling rate, Hz (default 200 = the "
                                                               "control rate sim.control_hz)")
    imp.add_argument("--max-gap-ms", type=float, default=50.0,
                     help="a longer gap in any topic splits the trial into segments (default 50)")
    imp.add_argument("--min-segment-s", type=float, default=1.0,
                     help="segments shorter than this are dropped (default 1.0)")
    imp.add_argument("-q", "--quiet", action="store_true", help="no per-trial gap lines")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.ERROR if args.quiet else logging.WARNING, format="%(levelname)s: %(message)s")
    summary = import_recordings(args.src, args.out, rate_hz=args.rate, max_gap_s=args.max_gap_ms / 1e3,
                                min_segment_s=args.min_segment_s)
    print(summary.text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
