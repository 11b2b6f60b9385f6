"""The frame prefetch queue: order, bounded read-ahead, errors where they happened, and a clean
stop (no hung reader) on a break, an error or Ctrl-C."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest

from monodist.io.prefetch import Prefetch


class Counting:
    """An iterable that records how far it has been read, optionally failing at `fail_at`."""

    def __init__(self, n: int, fail_at: int | None = None, delay: float = 0.0) -> None:
        self.n, self.fail_at, self.delay = n, fail_at, delay
        self.read = 0
        self.thread: threading.Thread | None = None

    def __iter__(self) -> Iterator[int]:
        self.thread = threading.current_thread()
        for i in range(self.n):
            if i == self.fail_at:
                raise ValueError(f"frame {i} is broken")
            time.sleep(self.delay)
            self.read += 1
            yield i


def test_items_come_in_order_from_another_thread() -> None:
    source = Counting(50)
    with Prefetch(source, depth=3) as ahead:
        assert list(ahead) == list(range(50))
    assert source.thread is not threading.current_thread()


def test_read_ahead_is_bounded() -> None:
    source = Counting(1000)
    with Prefetch(source, depth=2) as ahead:
        first = next(iter(ahead))
        time.sleep(0.3)  # the reader runs ahead as far as the queue lets it
        assert first == 0 and source.read <= 1 + 2 + 1  # taken + queued + one in hand
    assert source.read < 10


def test_an_error_comes_out_after_the_frames_before_it() -> None:
    got = []
    with pytest.raises(ValueError, match="frame 3 is broken"), Prefetch(Counting(10, 3)) as ahead:
        for item in ahead:
            got.append(item)
    assert got == [0, 1, 2]


def test_leaving_early_stops_the_reader() -> None:
    source = Counting(10_000, delay=0.001)
    with Prefetch(source, depth=2) as ahead:
        for item in ahead:
            if item == 5:
                break
    assert source.thread is not None and not source.thread.is_alive()
    assert source.read < 20


def test_leaving_early_closes_the_source_at_once() -> None:
    # a video source releases its capture in a `finally`: it must run when the run stops, not
    # whenever the generator is collected
    closed = threading.Event()

    def frames() -> Iterator[int]:
        try:
            yield from range(10_000)
        finally:
            closed.set()

    source = frames()
    with Prefetch(source, depth=2) as ahead:
        next(iter(ahead))
    assert closed.is_set()  # while `source` is still referenced here


def test_ctrl_c_in_the_consumer_stops_the_reader() -> None:
    source = Counting(10_000, delay=0.001)
    with pytest.raises(KeyboardInterrupt), Prefetch(source) as ahead:
        for item in ahead:
            if item == 3:
                raise KeyboardInterrupt
    assert source.thread is not None and not source.thread.is_alive()


def test_ctrl_c_while_the_reader_starts_stops_it(monkeypatch: pytest.MonkeyPatch) -> None:
    # the signal can land in Thread.start() after the thread began: no `with` block is entered
    source = Counting(10_000, delay=0.001)
    ahead = Prefetch(source)
    start = threading.Thread.start

    def start_then_interrupt(thread: threading.Thread) -> None:
        start(thread)
        while source.read < 3:  # the reader is reading
            time.sleep(0.001)
        raise KeyboardInterrupt

    monkeypatch.setattr(threading.Thread, "start", start_then_interrupt)
    with pytest.raises(KeyboardInterrupt), ahead:
        pass
    assert source.thread is not None and not source.thread.is_alive()


def test_a_second_ctrl_c_still_waits_for_the_reader(monkeypatch: pytest.MonkeyPatch) -> None:
    source = Counting(10_000, delay=0.001)
    join = threading.Thread.join
    calls = []

    def interrupted_once(thread: threading.Thread, timeout: float | None = None) -> None:
        calls.append(timeout)
        if len(calls) == 1:
            raise KeyboardInterrupt  # the second Ctrl-C, while __exit__ waits
        join(thread, timeout)

    with pytest.raises(KeyboardInterrupt), Prefetch(source) as ahead:
        monkeypatch.setattr(threading.Thread, "join", interrupted_once)
        for item in ahead:
            if item == 3:
                raise KeyboardInterrupt
    monkeypatch.undo()
    assert len(calls) > 1 and source.thread is not None and not source.thread.is_alive()


def test_ctrl_c_while_the_reader_is_told_to_stop_still_stops_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # the signal can land in Event.set(), before the flag is set: the wait sets it again
    source = Counting(10_000, delay=0.001)
    with pytest.raises(KeyboardInterrupt), Prefetch(source) as ahead:
        real_set = ahead._stop.set
        calls = []

        def interrupted_first(self: threading.Event | None = None) -> None:
            calls.append(1)
            if len(calls) == 1:
                raise KeyboardInterrupt
            real_set()

        monkeypatch.setattr(ahead._stop, "set", interrupted_first)
        next(iter(ahead))
    assert len(calls) > 1 and source.thread is not None and not source.thread.is_alive()
    assert source.read < 100


def test_ctrl_c_at_any_point_of_the_wait_is_raised_after_the_thread_ends() -> None:
    from monodist.io import threads

    done = threading.Event()
    worker = threading.Thread(target=done.wait, daemon=True)
    worker.start()
    polls = []

    def between() -> None:  # Ctrl-C in the poll itself, then let the thread end
        polls.append(1)
        if len(polls) == 1:
            raise KeyboardInterrupt
        done.set()

    with pytest.raises(KeyboardInterrupt):
        threads.wait_for(worker, between)
    assert not worker.is_alive() and len(polls) >= 2


def test_depth_must_be_positive() -> None:
    with pytest.raises(ValueError, match="depth"):
        Prefetch([], depth=0)
