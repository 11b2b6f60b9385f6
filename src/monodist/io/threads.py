"""Waiting for a worker thread to end, even through Ctrl-C.

The reader and writer threads are daemons that spend their time in OpenCV (decoding, encoding).
A daemon thread still inside such C++ code when the interpreter exits aborts the process
(SIGABRT), and one still reading when its capture is released can crash it. So where a thread
is stopped, the wait for it must outlast a Ctrl-C: the interrupt is raised again once the
thread has ended, which takes one frame's work at most.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

POLL_S = 0.1  # how often the wait runs `between` (e.g. to free a thread blocked on a queue)


def wait_for(thread: threading.Thread, between: Callable[[], None] | None = None) -> None:
    """Join `thread`, calling `between` before each `POLL_S` wait; Ctrl-C meanwhile is raised
    again after the thread has ended.

    The whole polling loop sits inside the `try`: Python takes a pending signal at a loop's
    backward jump too, and one taken at a jump outside the `try` would leave the thread running
    (a fresh-clone CI run saw `monodist batch` exit -6 instead of 130, once in four runs).
    """
    interrupted = False
    while True:
        try:
            while thread.is_alive():
                if between is not None:
                    between()
                thread.join(POLL_S)
            break
        except KeyboardInterrupt:
            interrupted = True
    if interrupted:
        raise KeyboardInterrupt
