"""``python -m pipeline.recordings import SRC_DIR OUT_DIR``: real recordings -> trial files.

The conversion itself is :func:`pipeline.data.recordings.import_recordings`; this package is
only its command line.
"""
