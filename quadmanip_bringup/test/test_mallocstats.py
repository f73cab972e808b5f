"""glibc's allocator statistics (issue 10: what the recorder's growth is made of)."""
from __future__ import annotations

import threading

import pytest

from quadmanip_bringup import mallocstats

pytestmark = pytest.mark.skipif(not mallocstats.available(), reason="not glibc")


def test_in_use_grows_by_what_is_held_and_the_total_is_the_sum_of_the_arenas():
    first = mallocstats.snapshot()
    held = [bytes(3000) for _ in range(10_000)]          # ~30 MB above pymalloc's 512 B: glibc's heap
    now = mallocstats.snapshot()
    diff = mallocstats.difference(first, now)
    assert 28_000 <= diff["in_use_kB"] <= 34_000, diff
    for snap in (first, now):
        assert snap["heap_kB"] == sum(snap["arena_kB"])      # system bytes are whole pages
        assert snap["arenas"] == len(snap["arena_kB"]) >= 1
    del held
    after = mallocstats.snapshot()
    assert after["in_use_kB"] < now["in_use_kB"] - 25_000   # freed: no longer in use


def test_threads_allocating_at_once_are_counted_in_every_arena():
    first = mallocstats.snapshot()
    keep: list = []
    go = threading.Barrier(4)

    def work() -> None:
        go.wait()
        keep.append([bytearray(2000) for _ in range(5000)])

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    now = mallocstats.snapshot()
    diff = mallocstats.difference(first, now)
    assert diff["in_use_kB"] >= 35_000, diff
    assert len(diff["arena_kB"]) == now["arenas"] >= first["arenas"]
    assert sum(diff["arena_kB"]) == diff["heap_kB"]


def test_arena_bytes_reads_each_heap_and_not_the_total():
    xml = ('<malloc version="1">\n<heap nr="0">\n<sizes>\n</sizes>\n<total type="fast" count="0" size="0"/>\n'
           '<system type="current" size="135168"/>\n<system type="max" size="135168"/>\n</heap>\n'
           '<heap nr="1">\n<sizes>\n</sizes>\n<system type="current" size="4096"/>\n</heap>\n'
           '<total type="fast" count="0" size="0"/>\n<system type="current" size="139264"/>\n</malloc>\n')
    assert mallocstats.arena_bytes(xml) == [135168, 4096]
