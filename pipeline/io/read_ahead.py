"""An iterator's items produced in a thread of their own, a few ahead of the one using them.

A transcode decodes (PyAV) and encodes (libx264), and both release the GIL; fed from one
thread, each waited for the other, and the transcode of a 4K source kept 1.4 of 2 cores busy.
With the decoder a few frames ahead in its own thread, both run at once (1.9 cores, a fifth to
a third less wall time in same-run comparisons; docs/ingest.md#transcoding).
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Callable, Iterator
from typing import TypeVar

T = TypeVar("T")
PUT_WAIT_S = 0.1   # how often a producer waiting for room looks whether it was stopped

_END = object()


class _Failed:
    def __init__(self, error: BaseException) -> None:
        self.error = error


@contextlib.contextmanager
def read_ahead(items: Iterator[T], *, depth: int,
               on_end: Callable[[], None] | None = None) -> Iterator[Iterator[T]]:
    """`items`, produced by a thread of their own at most `depth` items ahead.

    An exception `items` raises comes out of the consumer's loop where the item would have.
    `on_end` runs in the consumer's thread when the items end (or fail), before its loop
    ends: what the producer left for later (its warnings, say) arrives where it would have
    without the thread. The block's end (its loop done, an error, Ctrl-C) stops the producer
    after the item it is on and waits for it, and `items` is closed in its thread: whatever
    it reads from can be closed right after the block."""
    handoff: queue.Queue[object] = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()   # set by the consumer's thread only (never by a signal handler)

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                handoff.put(item, timeout=PUT_WAIT_S)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put(item):
                    return
            put(_END)
        except BaseException as error:  # noqa: BLE001 (handed to the consumer, raised there)
            put(_Failed(error))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()

    def consume() -> Iterator[T]:
        while (item := handoff.get()) is not _END and not isinstance(item, _Failed):
            yield item  # type: ignore[misc]
        if on_end is not None:
            on_end()
        if isinstance(item, _Failed):
            raise item.error

    producer = threading.Thread(target=produce, name="read ahead", daemon=True)
    producer.start()
    try:
        yield consume()
    finally:
        stop.set()
        producer.join()
