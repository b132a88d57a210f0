"""One way for every stage script and command line to refuse bad input.

A bad ``params.yaml``, a missing input file or a bad argument is one line on stderr,
``error: <message>`` (the message names the dotted key or the file), and exit code 2; no
traceback.  A stage or CLI gets this with two lines::

    from pipeline.errors import ArgumentParser, cli   # ArgumentParser only if it parses args

    @cli
    def main(argv=None) -> int | None: ...

    if __name__ == "__main__":
        sys.exit(main())

What counts as bad input (:func:`user_message`):

* :class:`ParamsError` and the project's other input-format errors (``ValueError``
  subclasses defined in ``pipeline``: ``TrialFormatError``, ``ModelFormatError``, ...), and
  every ``ValueError`` or ``KeyError`` *raised by the project's own code* (``pipeline/``,
  ``stages/``), which raises them only after checking its input, with a message naming
  the key or file;
* ``FileNotFoundError`` from anywhere (the message names the file);
* :class:`UserError`, for code that wants to say so explicitly.

A ``ValueError`` raised inside a library (numpy, torch, ...) is a bug, not bad input: it
keeps its traceback.  ``PIPELINE_TRACEBACK=1`` shows the traceback of input errors too.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, NoReturn, Optional, TypeVar

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
_ROOT = Path(__file__).resolve().parent.parent
_OWN_CODE = tuple(str(_ROOT / d) + os.sep for d in ("pipeline", "stages"))

F = TypeVar("F", bound=Callable[..., Any])


class UserError(Exception):
    """Bad input, raised explicitly; the message names the key, file or argument."""


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line: ``error: PROG: message``, exit 2
    (argparse prints the usage too; ``--help`` shows it)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"error: {self.prog}: {message}\n")


def _raised_by_project(tb: Optional[TracebackType]) -> bool:
    """True when the innermost frame of ``tb`` is in the project's own code."""
    last = None
    while tb is not None:
        last, tb = tb, tb.tb_next
    return last is not None and last.tb_frame.f_code.co_filename.startswith(_OWN_CODE)


def user_message(exc: BaseException) -> Optional[str]:
    """The one-line message for ``exc`` if it is bad input (see the module docstring), else None."""
    if isinstance(exc, FileNotFoundError):
        if exc.filename is not None and exc.strerror:
            return f"{exc.filename}: {exc.strerror.lower()}"
        return str(exc)
    project_error = type(exc).__module__.split(".")[0] in ("pipeline", "__main__")  # ParamsError, TrialFormatError...
    if isinstance(exc, UserError) or (isinstance(exc, (ValueError, KeyError))
                                      and (project_error or _raised_by_project(exc.__traceback__))):
        if isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
            text = exc.args[0]  # str(KeyError) would quote it
        else:
            text = str(exc)
        return " ".join(text.split()) or type(exc).__name__
    return None


def report(exc: BaseException) -> int:
    """Print ``error: <message>`` for bad input and return exit code 2; re-raise anything else."""
    msg = user_message(exc)
    if msg is None or os.environ.get("PIPELINE_TRACEBACK"):
        raise exc
    print(f"error: {msg}", file=sys.stderr, flush=True)
    return EXIT_BAD_INPUT


def cli(func: F) -> F:
    """Decorate a ``main``: it returns its exit code (``None`` -> 0), or 2 after one
    ``error:`` line for bad input, or 130 on Ctrl-C / SIGTERM-as-KeyboardInterrupt."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> int:
        try:
            rc = func(*args, **kwargs)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr, flush=True)
            return EXIT_INTERRUPTED
        except Exception as exc:  # noqa: BLE001 - report() re-raises what is not bad input
            return report(exc)
        return 0 if rc is None else int(rc)

    return wrapper  # type: ignore[return-value]
