"""``python -m pipeline.bench NAME [--json]``: the project's speed measurements.

Each entry is a module ``pipeline/bench/<name>.py`` with ``run(args) -> dict`` (its figures)
and ``describe(result) -> str`` (the human-readable lines); ``add_arguments(parser)`` is
optional.  ``--json`` prints the result dict as one JSON object, so numbers can be tracked.
"""

ENTRIES = ("sim", "preprocess", "train", "step", "mpc", "repro")
