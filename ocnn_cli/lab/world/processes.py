"""Jobs in worker processes that stop at once, and cleanly, when this process is stopped.

For the lab's long runs (rendering a split, the bench's jobs). The processes are spawned (no
forked OpenMP or torch state) and ignore Ctrl-C, which the terminal sends to them too: this
process alone decides. On any exception here (Ctrl-C, SIGTERM turned into one, a job's own
error) the processes are terminated, not waited for, and their queues' semaphores are
released as this process exits (no "leaked semaphore objects" warning). Here, under world/,
because world/ imports no other part of ocnn_cli and renders in processes too.
"""

from __future__ import annotations

import multiprocessing
import signal
from collections.abc import Callable, Iterator, Sequence
from typing import Any


def in_processes(function: Callable[..., Any], jobs: Sequence[tuple], workers: int,
                 initializer: Callable[[], None] | None = None) -> Iterator[tuple[int, Any]]:
    """``(i, function(*jobs[i]))`` for every job, as each finishes, in ``workers`` processes
    (each running ``initializer`` first)."""
    context = multiprocessing.get_context("spawn")
    pool = context.Pool(workers, initializer=_start_worker, initargs=(initializer,))
    try:
        yield from pool.imap_unordered(_run_job, [(i, function, job) for i, job in
                                                  enumerate(jobs)])
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def _start_worker(initializer: Callable[[], None] | None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer()


def _run_job(indexed: tuple[int, Callable[..., Any], tuple]) -> tuple[int, Any]:
    index, function, args = indexed
    return index, function(*args)
