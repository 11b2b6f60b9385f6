"""Read the next frames while the current one is processed: one reader thread, a bounded queue.

Decoding a frame (a PNG, an H.264 frame) and running the model both release the GIL, so on two
cores a reader thread hides most of the decode behind the model. The queue holds at most
`depth` frames, so memory stays flat however long the video. Frames come out in order; an
exception the source raises comes out where it happened, after the frames before it. Leaving
the `with` block (the end, a break, an error, Ctrl-C) stops the reader and waits for it, so the
source can be closed safely afterwards. Live sources have their own reader (monodist.io.live)
and are not wrapped.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Iterable, Iterator
from typing import Generic, TypeVar

from monodist.io.threads import POLL_S, wait_for

T = TypeVar("T")
_END = object()  # the source is exhausted


class _Raised:
    def __init__(self, error: BaseException) -> None:
        self.error = error


class Prefetch(Generic[T]):
    """`with Prefetch(frames, depth) as ahead: for frame in ahead: ...`"""

    def __init__(self, items: Iterable[T], depth: int = 2) -> None:
        if depth < 1:
            raise ValueError(f"prefetch depth must be >= 1, got {depth}")
        self._items = items
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="monodist-prefetch", daemon=True)

    def _put(self, item: object) -> bool:
        """Queue `item` unless asked to stop first; whether it was queued."""
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def _read(self) -> None:
        items = iter(self._items)
        try:
            for item in items:
                if not self._put(item):
                    return
            self._put(_END)
        except BaseException as error:  # handed to the consumer, raised there
            self._put(_Raised(error))
        finally:
            # stopped early: close the source's generator here, so its `finally` (a video's
            # capture release) runs now, in this thread, not whenever it is collected
            close = getattr(items, "close", None)
            if close is not None:
                close()

    def __enter__(self) -> Prefetch[T]:
        try:
            self._thread.start()
        except BaseException:
            # Ctrl-C can land in start() after the thread began, and then no `with` block runs
            # __exit__: stop the reader here, or it reads on while the source is closed
            # (monodist.io.threads says why that is fatal)
            self.__exit__()
            raise
        return self

    def __iter__(self) -> Iterator[T]:
        while True:
            item = self._queue.get()
            if item is _END:
                return
            if isinstance(item, _Raised):
                raise item.error
            yield item

    def __exit__(self, *exc: object) -> None:
        try:
            self._stop.set()  # a Ctrl-C can land in here, before the flag is set ...
        finally:
            wait_for(self._thread, between=self._free_reader)

    def _free_reader(self) -> None:
        """Stop the reader (again: ... so each poll sets it) and take an item, so that a reader
        blocked on a full queue sees the stop."""
        self._stop.set()
        with contextlib.suppress(queue.Empty):
            self._queue.get_nowait()
