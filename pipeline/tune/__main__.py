"""``python -m pipeline.tune``: see :mod:`pipeline.tune.cli`."""

import sys

from pipeline.tune.cli import main

sys.exit(main())
