"""`read_ahead`: an iterator's items from a thread of their own, in order, never far ahead,
and the thread stopped (its iterator closed) by the time the block ends, however it ends."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import pytest

from pipeline.io.read_ahead import read_ahead


class Source:
    """Items 0, 1, ... up to `n`, failing at `fail_at`; records what happened, and where."""

    def __init__(self, n: int, fail_at: int | None = None) -> None:
        self.n, self.fail_at = n, fail_at
        self.made: list[int] = []
        self.closed_in: str | None = None
        self.warnings: list[str] = []

    def items(self) -> Iterator[int]:
        try:
            for i in range(self.n):
                if i == self.fail_at:
                    self.warnings.append(f"stopped at {i}")
                    raise ValueError(f"item {i} is unreadable")
                self.made.append(i)
                yield i
            self.warnings.append("the end")
        finally:
            self.closed_in = threading.current_thread().name


def test_items_arrive_in_order_and_the_end_is_passed_on_from_the_consumers_thread() -> None:
    source = Source(50)
    ended_in: list[str] = []
    with read_ahead(source.items(), depth=3,
                    on_end=lambda: ended_in.append(threading.current_thread().name)) as items:
        assert list(items) == list(range(50))
    assert ended_in == [threading.current_thread().name]
    assert source.closed_in == "read ahead"   # produced, and closed, in the thread of its own
    assert source.warnings == ["the end"]


def test_an_error_comes_out_after_the_items_before_it_with_on_end_first() -> None:
    source = Source(50, fail_at=7)
    seen: list[int] = []
    passed_on: list[str] = []
    with (pytest.raises(ValueError, match="item 7 is unreadable"),
          read_ahead(source.items(), depth=3, on_end=lambda: passed_on.extend(source.warnings)) as items):
        for item in items:
            seen.append(item)
    assert seen == list(range(7))
    assert passed_on == ["stopped at 7"]   # there before the error reached the loop


def test_the_producer_stays_at_most_depth_items_ahead() -> None:
    source = Source(1000)
    with read_ahead(source.items(), depth=4) as items:
        first = next(items)
        threading.Event().wait(0.5)  # time enough to run far ahead, if it could
        ahead = len(source.made)
    assert first == 0
    # one taken, four waiting, one made and waiting for room
    assert ahead <= 1 + 4 + 1


@pytest.mark.parametrize("leave", [StopIteration, KeyboardInterrupt, RuntimeError])
def test_leaving_the_block_early_stops_the_thread_and_closes_the_items(leave: type[BaseException]) -> None:
    source = Source(10_000)
    before = set(threading.enumerate())
    expected = pytest.raises(leave) if leave is not StopIteration else contextlib.nullcontext()
    with expected, read_ahead(source.items(), depth=2) as items:
        for item in items:
            if item == 3:
                if leave is StopIteration:
                    break
                raise leave("the consumer stops here")
    assert source.closed_in == "read ahead"   # its finally ran, in its thread, before the block ended
    assert set(threading.enumerate()) == before   # no thread left behind
    assert len(source.made) < 10                  # stopped, not run to the end

