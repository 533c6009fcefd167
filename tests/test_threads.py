"""Work over threads: every item once, in order, whatever the number of items and threads."""

import threading

import pytest
from hypothesis import given
from hypothesis import strategies as st

from circlepose._threads import thread_map


@given(st.integers(0, 60), st.integers(1, 5))
def test_thread_map_is_map(n, threads):
    seen = []
    lock = threading.Lock()

    def f(x):
        with lock:
            seen.append(x)
        return 3 * x + 1

    assert thread_map(f, range(n), threads) == [3 * x + 1 for x in range(n)]
    assert sorted(seen) == list(range(n))


def test_thread_map_raises_what_an_item_raises():
    def f(x):
        if x == 7:
            raise ValueError("item 7")
        return x

    with pytest.raises(ValueError, match="item 7"):
        thread_map(f, range(20), 3)

