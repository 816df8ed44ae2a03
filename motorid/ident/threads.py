"""The small thread pool behind the batched paths of :mod:`motorid.ident`.

numpy releases the GIL inside its kernels (ufunc loops, BLAS), so a few threads working on
separate slices of one batch run on separate cores. The pool has :data:`THREADS` − 1
threads; the calling thread does its own share of the work, so a call uses
:data:`THREADS` cores at most. Callers keep small batches in the calling thread: every
hand-over of the GIL costs some microseconds, and only long numpy calls amortise it.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

__all__ = ["THREADS", "run_shared"]

THREADS = os.cpu_count() or 1
"""Threads that share one batch: ``os.cpu_count()`` (the calling thread included). Read at
each call, so setting it (for example to 1) limits the threads; the pool itself is created
once, with ``THREADS − 1`` threads, on first use."""

_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def _executor() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max(1, THREADS - 1), thread_name_prefix="motorid-ident")
        return _pool


def _forget_pool() -> None:
    global _pool           # a forked child has none of the parent's threads
    _pool = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def run_shared(fn: Callable[..., Any], calls: Sequence[tuple], threads: int | None = None) -> list:
    """``[fn(*args) for args in calls]``, spread over ``threads`` threads.

    The calling thread runs every ``threads``-th call itself (starting with the first), the
    pool the others. Results come back in call order; if calls raise, the exception of the
    first of them (in call order) is re-raised once every started call has ended.

    Parameters
    ----------
    fn : callable
    calls : sequence of tuple
        Positional arguments of each call.
    threads : int, optional
        At most this many threads (1 runs everything in the calling thread); default and
        upper bound :data:`THREADS`.
    """
    threads = max(1, min(THREADS if threads is None else threads, THREADS, len(calls)))
    if threads == 1:
        return [fn(*args) for args in calls]
    pool = _executor()
    futures = {i: pool.submit(fn, *args) for i, args in enumerate(calls) if i % threads}
    results: list = [None] * len(calls)
    errors: dict[int, BaseException] = {}
    for i in range(0, len(calls), threads):
        try:
            results[i] = fn(*calls[i])
        except BaseException as exc:
            errors[i] = exc
            break
    for i, future in futures.items():
        try:
            results[i] = future.result()
        except BaseException as exc:
            errors[i] = exc
    if errors:
        raise errors[min(errors)]
    return results
