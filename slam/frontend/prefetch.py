"""Run the front end's per-chunk work (decode, resize, network inference) ahead of tracking.

Tracking frame t needs only frame t's features, and feature extraction needs no tracking state, so a
bounded producer (one worker thread) can prepare chunks c+1..c+ahead while the caller tracks chunk c.
torch and OpenCV release the GIL in their kernels, so on two cores the network runs on one while
matching, RANSAC and the pose graph run on the other. Results come back in order; an exception in the
worker is raised in the caller when that chunk is reached.
"""
from __future__ import annotations

from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Iterable, Iterator, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def prefetched(produce: Callable[[T], R], items: Iterable[T], ahead: int = 1) -> Iterator[R]:
    """``produce(x)`` for each of ``items``, in order, computed up to ``ahead`` items in advance.

    Args:
        produce: the work of one item (runs in a worker thread when ``ahead`` >= 1).
        items: the work items, consumed lazily.
        ahead: how many items may be prepared beyond the one being consumed; 0 runs everything
            in the caller's thread, one item at a time (no thread).
    Yields:
        ``produce(x)`` for each item.
    """
    if ahead < 0:
        raise ValueError(f"ahead must be >= 0, got {ahead}")
    if ahead == 0:
        for x in items:
            yield produce(x)
        return
    it = iter(items)
    pending: deque[Future] = deque()
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="slam-prefetch") as pool:
        try:
            for x in it:  # the first item and ``ahead`` after it
                pending.append(pool.submit(produce, x))
                if len(pending) > ahead:
                    break
            while pending:
                result = pending.popleft().result()
                yield result  # while the caller holds this one, ``ahead`` more are in flight
                nxt = next(it, _END)
                if nxt is not _END:
                    pending.append(pool.submit(produce, nxt))
        finally:
            for f in pending:  # the caller stopped early or a chunk failed: drop work not yet started
                f.cancel()


_END = object()
