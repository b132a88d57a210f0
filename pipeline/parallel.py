"""A deterministic, ordered process pool for independent trials.

``map_ordered(fn, items, workers)`` returns ``[fn(item) for item in items]`` -- in input
order, whatever the number of workers -- computed by ``workers`` processes (``1``: in this
process, no pool).  ``fn`` is a picklable callable (a module-level function or an object
whose ``__call__`` keeps per-process state such as a simulator, created lazily); it is sent
once to each worker.  A result depends only on its item as long as ``fn`` does, so the
output is identical for any ``workers``: the trials seed themselves from their own spec.

An exception raised by ``fn`` stops the map and is raised in the caller as
:class:`ItemError`, which names the item (``name(item)``) and chains the original
exception (its type, message and the worker's traceback text).  The same happens with
``workers == 1``, so errors do not depend on the number of workers either.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import traceback
from typing import Any, Callable, List, Optional, Sequence, Tuple, TypeVar

T = TypeVar("T")
R = TypeVar("R")

CONTEXTS = ("spawn", "fork", "forkserver")


class ItemError(RuntimeError):
    """``fn`` failed on one item: ``item`` is its name, ``original`` the exception raised."""

    def __init__(self, item: str, original: BaseException, worker_traceback: str = "") -> None:
        super().__init__(f"{item}: {type(original).__name__}: {original}")
        self.item = item
        self.original = original
        self.worker_traceback = worker_traceback


class _RemoteError(Exception):
    """Stands in for an exception that cannot be pickled back from a worker."""


_FN: Optional[Callable[[Any], Any]] = None  # the worker's copy of fn


def _install(fn: Callable[[Any], Any]) -> None:
    global _FN
    _FN = fn


def _call(item: Any) -> Tuple[bool, Any]:
    """Run the worker's ``fn`` on ``item``: ``(True, result)`` or ``(False, (exc, traceback))``."""
    try:
        return True, _FN(item)  # type: ignore[misc]
    except Exception as exc:  # noqa: BLE001 -- every failure goes back to the caller
        tb = traceback.format_exc()
        try:
            pickle.dumps(exc)
        except Exception:  # noqa: BLE001
            exc = _RemoteError(f"{type(exc).__name__}: {exc}")
        return False, (exc, tb)


def check_workers(workers: object, key: str = "workers") -> int:
    """``workers`` as an int >= 1, else a ``ValueError`` naming ``key``."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"{key}: must be an integer >= 1, got {workers!r}")
    return workers


def map_ordered(
    fn: Callable[[T], R],
    items: Sequence[T],
    workers: int = 1,
    context: str = "spawn",
    name: Callable[[T], str] = repr,
    on_result: Optional[Callable[[int, R], None]] = None,
) -> List[R]:
    """``[fn(item) for item in items]`` in ``workers`` processes, in input order.

    Args:
        fn: picklable callable; with ``workers > 1`` each worker gets one copy (its state
            persists between that worker's items).  If it has a ``close()`` method, that is
            called at the end when run in this process.
        items: picklable inputs; at most ``len(items)`` workers are started.
        workers: processes (``>= 1``); ``1`` runs in this process.
        context: ``spawn`` (default, safe with pybullet/torch), ``fork`` or ``forkserver``.
        name: the item's name in an :class:`ItemError`.
        on_result: called in this process as ``on_result(i, result)`` in input order
            (e.g. a progress bar).

    Raises:
        ItemError: ``fn`` raised on an item (the first failing one in input order).
    """
    check_workers(workers)
    if context not in CONTEXTS:
        raise ValueError(f"context: '{context}' is not one of {', '.join(CONTEXTS)}")
    items = list(items)
    n = min(workers, len(items))
    results: List[R] = []
    if n <= 1:
        try:
            for i, item in enumerate(items):
                try:
                    r = fn(item)
                except Exception as exc:
                    raise ItemError(name(item), exc, traceback.format_exc()) from exc
                results.append(r)
                if on_result is not None:
                    on_result(i, r)
        finally:
            close = getattr(fn, "close", None)
            if callable(close):
                close()
        return results
    ctx = mp.get_context(context)
    with ctx.Pool(n, initializer=_install, initargs=(fn,)) as pool:
        for i, (ok, value) in enumerate(pool.imap(_call, items, chunksize=1)):
            if not ok:
                exc, tb = value
                raise ItemError(name(items[i]), exc, tb) from exc
            results.append(value)
            if on_result is not None:
                on_result(i, value)
    return results
