"""A bounded background writer: output encoding and file writes off the detect loop's thread.

JPEG-encoding an annotated 1280x720 frame takes 6-9 ms on the project's 2-core CPU. Done by a
writer thread (cv2.imencode and file writes release the GIL) it overlaps the next frame's
decoding, undistortion and model run instead of adding to them. Jobs run one at a time, in the
order they were submitted. A job's exception is kept and raised by the next `submit`, `drain`
or `close`, so a full disk still stops the run, one frame later, with every job submitted
before the failing one done. The queue holds a few jobs: a writer slower than the loop holds
the loop back rather than filling memory with frames.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from collections.abc import Callable

from monodist.io.threads import POLL_S, wait_for

DEPTH = 4  # jobs waiting at most (each holds one annotated frame)


class BackgroundWriter:
    """Runs submitted jobs in one worker thread; started lazily by the first `submit`."""

    def __init__(self, name: str = "monodist-writer", depth: int = DEPTH) -> None:
        self._name = name
        self._queue: queue.Queue[Callable[[], None] | None] = queue.Queue(maxsize=depth)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._end_pending = False  # close() still has to queue the end marker

    def submit(self, job: Callable[[], None]) -> None:
        """Queue `job` (blocks while the queue is full); first raises an earlier job's error."""
        self._raise()
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
            self._thread.start()
        self._queue.put(job)

    def drain(self) -> None:
        """Wait until every submitted job is done; raise the first error among them."""
        if self._thread is not None:
            self._queue.join()
        self._raise()

    def close(self) -> None:
        """Finish the queued jobs and stop the thread (idempotent); raise a pending error."""
        if self._thread is not None:
            self._end_pending = True
            # the thread ends after the queued jobs; a Ctrl-C meanwhile is raised after that
            wait_for(self._thread, between=self._offer_end)
            self._thread = None
        self._raise()

    def _offer_end(self) -> None:
        """Queue the end marker unless the queue is full (the next poll tries again)."""
        if self._end_pending:
            with contextlib.suppress(queue.Full):
                self._queue.put_nowait(None)
                self._end_pending = False

    def _run(self) -> None:
        while True:
            # Polled, not a plain get(): a Ctrl-C landing in the loop thread's put(), inside
            # Condition.notify() after it woke this thread and before it took its waiter off
            # the list, leaves that waiter there, and the next put() "wakes" it instead of
            # this thread's new one (a case CPython's gh-92530 fix misses): the thread slept
            # with `_finish` queued, and the Ctrl-C'd run hung in drain() (tests/test_live.py).
            try:
                job = self._queue.get(timeout=POLL_S)
            except queue.Empty:
                continue
            try:
                if job is None:
                    return
                job()
            except BaseException as error:  # handed to the loop's thread, raised there
                if self._error is None:
                    self._error = error
            finally:
                self._queue.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error
