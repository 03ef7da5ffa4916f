"""slam.frontend.prefetch: order, look-ahead bound, overlap with the consumer, errors, early stop."""
from __future__ import annotations

import threading
import time

import pytest

from slam.frontend.prefetch import prefetched


@pytest.mark.parametrize("ahead", [0, 1, 3])
def test_results_come_back_in_order(ahead):
    assert list(prefetched(lambda x: x * x, range(7), ahead)) == [x * x for x in range(7)]


def test_empty_input():
    assert list(prefetched(lambda x: x, [], 2)) == []


def test_look_ahead_is_bounded():
    started = []
    gen = prefetched(lambda x: started.append(x) or x, range(10), ahead=2)
    assert next(gen) == 0
    time.sleep(0.05)
    # the caller holds item 0: at most ``ahead`` items after it (1 and 2) were started
    assert max(started) <= 2
    gen.close()


def test_next_item_is_produced_while_the_caller_holds_the_current_one():
    second_started = threading.Event()

    def produce(x):
        if x == 1:
            second_started.set()
        return threading.get_ident()

    gen = prefetched(produce, range(3), ahead=1)
    ident = next(gen)
    # still "tracking" item 0: item 1 must start in the worker without the caller asking for it
    assert second_started.wait(timeout=10)
    assert ident != threading.get_ident()
    assert len(list(gen)) == 2


def test_worker_error_reaches_the_caller_at_its_item():
    def produce(x):
        if x == 2:
            raise ValueError("bad frame 2")
        return x

    got = []
    with pytest.raises(ValueError, match="bad frame 2"):
        for y in prefetched(produce, range(5), ahead=1):
            got.append(y)
    assert got == [0, 1]


def test_negative_ahead_is_rejected():
    with pytest.raises(ValueError):
        list(prefetched(lambda x: x, [1], -1))
