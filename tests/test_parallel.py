"""The ordered process pool: input order, any number of workers, errors naming the item."""

import os

import pytest

from pipeline.parallel import ItemError, check_workers, map_ordered


def _square_and_pid(x: int):
    return x * x, os.getpid()


class _Counter:
    """Per-process state: counts the items this copy has seen."""

    def __init__(self) -> None:
        self.seen = 0
        self.closed = False

    def __call__(self, x: int) -> int:
        self.seen += 1
        return x + 100

    def close(self) -> None:
        self.closed = True


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError(f"bad value {x}")
    return x


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_results_in_input_order_for_any_workers(workers):
    items = list(range(7))
    out = map_ordered(_square_and_pid, items, workers)
    assert [r for r, _ in out] == [x * x for x in items]
    pids = {pid for _, pid in out}
    if workers == 1:
        assert pids == {os.getpid()}
    else:
        assert os.getpid() not in pids and 1 <= len(pids) <= workers


def test_callable_state_and_close_in_process():
    fn = _Counter()
    seen = []
    assert map_ordered(fn, [1, 2, 3], 1, on_result=lambda i, r: seen.append((i, r))) == [101, 102, 103]
    assert seen == [(0, 101), (1, 102), (2, 103)] and fn.seen == 3 and fn.closed
    seen.clear()
    assert map_ordered(_Counter(), [1, 2, 3], 2, on_result=lambda i, r: seen.append((i, r))) == [101, 102, 103]
    assert seen == [(0, 101), (1, 102), (2, 103)]


@pytest.mark.parametrize("workers", [1, 2])
def test_error_names_the_item_and_keeps_the_original(workers):
    with pytest.raises(ItemError, match=r"item 3: ValueError: bad value 3") as info:
        map_ordered(_fail_on_three, range(6), workers, name=lambda x: f"item {x}")
    assert isinstance(info.value.original, ValueError)
    assert info.value.item == "item 3"
    assert "_fail_on_three" in info.value.worker_traceback


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", True, None])
def test_bad_workers_are_refused(bad):
    with pytest.raises(ValueError, match="collect.workers"):
        check_workers(bad, "collect.workers")
    with pytest.raises(ValueError, match="workers"):
        map_ordered(_square_and_pid, [1], bad)


def test_bad_context_is_refused():
    with pytest.raises(ValueError, match="context"):
        map_ordered(_square_and_pid, [1, 2], 2, context="threads")
