"""Where the per-input tasks run: local worker processes, or Ray tasks on a cluster.

Both engines take the same `InputTask`s and yield `InputResult`s as inputs finish (in finishing
order); the runner alone writes the manifest. Workers write each input's outputs themselves, so
with Ray every node must see the output folder at the same path (shared storage); see
docs/batch.md.

Local: a `multiprocessing` pool of spawned processes (not forked: onnxruntime's thread pool does
not survive a fork), each with its own onnxruntime session made once. Workers ignore Ctrl-C; the
parent stops them (`Pool.terminate`) and the unfinished inputs are redone by `--resume`. A worker
that dies mid-input (killed, out of memory) would leave `Pool` waiting forever for a result that
never comes: each worker says which input it starts and its pid, and an input whose worker is
gone is recorded failed (`--resume` redoes it) while the pool replaces the worker and the rest
go on.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from monodist.batch.task import DetectOptions, InputResult, InputTask, process_input
from monodist.errors import MonodistError, first_line

# (event, input, frames): ("start", rel, 0) when a worker takes an input, ("frames", rel, n)
Progress = Callable[[str, str, int], None]
WORKER_DIED = "the worker process died while running it (killed, or out of memory)"

# Per worker process, set by _init_worker when the pool starts it (never at import).
_worker: dict[str, Any] = {}


def _init_worker(options: DetectOptions, queue: Any) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    _worker["options"] = options
    _worker["queue"] = queue


def _work(task: InputTask) -> InputResult:
    queue = _worker["queue"]
    queue.put(("start", task.rel, os.getpid()))  # the parent watches this pid
    return process_input(task, _worker["options"], lambda n: queue.put(("frames", task.rel, n)))


def run_local(
    tasks: Sequence[InputTask],
    options: DetectOptions,
    workers: int,
    progress: Progress | None = None,
) -> Iterator[InputResult]:
    """Yield the result of every task, run by `workers` processes (1: in this process)."""
    report = progress or (lambda *_: None)
    if workers == 1:
        for task in tasks:
            report("start", task.rel, 0)
            yield process_input(task, options, lambda n, rel=task.rel: report("frames", rel, n))
        return
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    running: dict[str, int] = {}  # input -> pid of the worker running it

    def drain() -> None:
        while not queue.empty():
            try:
                kind, rel, n = queue.get_nowait()
            except Exception:  # queue.Empty races with empty(); nothing to report
                return
            if kind == "start":
                if rel in left:  # (its result may have come first)
                    running[rel] = n
                n = 0
            report(kind, rel, n)

    left = {task.rel for task in tasks}
    with ctx.Pool(workers, initializer=_init_worker, initargs=(options, queue)) as pool:
        results = pool.imap_unordered(_work, tasks)
        while left:
            try:
                result = results.next(timeout=0.2)
            except mp.TimeoutError:
                drain()
                alive = {p.pid for p in mp.active_children()}
                for rel in [r for r, pid in running.items() if pid not in alive]:
                    del running[rel]
                    left.discard(rel)
                    yield InputResult(rel, "failed", WORKER_DIED)
                continue
            drain()
            running.pop(result.rel, None)
            left.discard(result.rel)
            yield result
        # leaving the with-block (also on Ctrl-C or an error) terminates the workers


def _ray_task(task: InputTask, options: DetectOptions) -> InputResult:
    return process_input(task, options)


def run_ray(
    tasks: Sequence[InputTask],
    options: DetectOptions,
    workers: int,
    address: str | None = None,
    progress: Progress | None = None,
) -> Iterator[InputResult]:
    """Yield the result of every task, run as Ray tasks (one CPU slot per onnxruntime thread).

    `address` None starts a local Ray instance with `workers` x threads CPUs (shut down at the
    end); "auto" or "ray://host:10001" joins a running cluster.
    """
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # an offline tool does not phone home
    try:
        import ray
    except ImportError:
        raise MonodistError("--engine ray needs Ray: pip install 'monodist[ray]'") from None
    report = progress or (lambda *_: None)
    started = not ray.is_initialized()
    if started:
        local = {"num_cpus": workers * options.threads} if address is None else {}
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, **local)
        except Exception as error:  # Ray's own types: a raylet that timed out, no cluster there
            ray.shutdown()  # whatever half-started
            where = "start a local Ray instance" if address is None else f"join Ray at {address}"
            raise MonodistError(f"--engine ray: could not {where}: {first_line(error)}") from None
    pending: dict[Any, InputTask] = {}
    try:
        remote = ray.remote(num_cpus=options.threads, max_retries=0)(_ray_task)
        shared = ray.put(options)
        pending = {remote.remote(task, shared): task for task in tasks}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            for ref in done:
                task = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as error:  # the task's worker or node died
                    reason = str(error).strip().splitlines()[0] if str(error).strip() else ""
                    result = InputResult(
                        task.rel, "failed", f"Ray: {type(error).__name__} {reason}"
                    )
                report("frames", result.rel, result.frames)
                yield result
    finally:
        for ref in pending:  # only left after Ctrl-C or an error
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
