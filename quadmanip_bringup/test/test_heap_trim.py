"""The recorder's HeapTrim: glibc's freed heap goes back to the OS (soak, issue 10)."""
from __future__ import annotations

import os
import time

import pytest

from quadmanip_bringup.recorder_node import HeapTrim


def _rss_anon_kb() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("RssAnon:"):
            return int(line.split()[1])
    raise RuntimeError("no RssAnon")


def test_trim_returns_a_fragmented_heap_to_the_os():
    trim = HeapTrim(0.0)
    if not trim.available:
        pytest.skip("not glibc")
    trim.maybe()
    base = _rss_anon_kb()
    # ~140 MB of 700-byte objects (above pymalloc's 512 B: from glibc's heap), then every one but each
    # 50th freed: the heap stays fragmented and glibc keeps the freed pages resident
    held = [os.urandom(700) for _ in range(200_000)]
    held = held[::50]
    before = _rss_anon_kb()
    assert before - base > 50_000, "the allocation pattern did not grow the heap"
    assert trim.maybe() is True
    after = _rss_anon_kb()
    print(f"\nRssAnon kB: base {base}, fragmented {before}, trimmed {after}")
    assert after - base < 0.25 * (before - base)
    assert trim.calls == 2 and trim.seconds > 0.0
    del held


def test_trim_runs_at_most_once_per_period():
    trim = HeapTrim(3600.0)
    assert trim.maybe() is False     # the first trim is one period after the start
    trim._next = time.monotonic() - 1.0
    assert trim.maybe() is trim.available
    assert trim.maybe() is False
