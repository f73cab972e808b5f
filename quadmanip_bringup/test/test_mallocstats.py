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
        assert snap["in_use_kB"] + snap["free_kB"] <= snap["heap_kB"] + snap["mmap_kB"] + 1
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


def test_the_arenas_of_malloc_info_add_up_to_mallinfo2():
    """One thread allocating: glibc's two reports agree, so arena_bytes reads the right elements."""
    assert sum(mallocstats.arena_bytes(mallocstats.malloc_info_xml())) == mallocstats.mallinfo2_arena_bytes()


def test_arena_bytes_reads_each_heap_and_not_the_total():
    xml = ('<malloc version="1">\n<heap nr="0">\n<sizes>\n</sizes>\n<total type="fast" count="0" size="0"/>\n'
           '<system type="current" size="135168"/>\n<system type="max" size="135168"/>\n</heap>\n'
           '<heap nr="1">\n<sizes>\n</sizes>\n<system type="current" size="4096"/>\n</heap>\n'
           '<total type="fast" count="0" size="0"/>\n<system type="current" size="139264"/>\n</malloc>\n')
    assert mallocstats.arena_bytes(xml) == [135168, 4096]


def test_small_objects_are_pymalloc_blocks_that_glibc_does_not_see():
    first = mallocstats.snapshot()
    held = [object() for _ in range(300_000)]     # 16 B each: pymalloc's mmap'd arenas, not glibc's heap
    now = mallocstats.snapshot()
    diff = mallocstats.difference(first, now)
    objects_kB = 300_000 * 16 // 1024
    assert diff["pymalloc"]["allocated_blocks_kB"] >= objects_kB - 200, diff
    # glibc holds the list's pointer array (8 B per item), not the objects; new pymalloc arenas or
    # free blocks of old ones (a process that freed objects before) hold those
    assert diff["in_use_kB"] < objects_kB, diff
    del held


def test_process_memory_finds_an_anonymous_mapping():
    import mmap
    first = mallocstats.process_memory()
    size = 20 * 1024 * 1024
    m = mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)   # as malloc and pymalloc map
    try:
        m.write(b"x" * size)                        # touched: resident
        now = mallocstats.process_memory()
    finally:
        m.close()
    assert now["anon_mmap"] - first["anon_mmap"] >= 19 * 1024, (first, now)
    assert now["anon_mappings"] >= first["anon_mappings"]
    assert now["rss_anon"] >= now["heap"] + now["anon_mmap"] - 64


def test_parse_debugmallocstats_takes_the_arenas_total_not_the_arena_maps():
    text = ("Small block threshold = 512, in 32 size classes.\n"
            "# arenas allocated total           =                    3\n"
            "# arenas highwater mark            =                    5\n"
            "# arenas allocated current         =                    3\n"
            "# bytes in allocated blocks        =            2,115,376\n"
            "# bytes in available blocks        =              243,568\n"
            "Total                              =            3,145,728\n"
            "# bytes lost to arena map bot      =              131,072\n"
            "Total                              =              655,360\n")
    assert mallocstats.parse_debugmallocstats(text) == {
        "arenas_highwater": 5, "arenas": 3, "allocated_blocks_kB": 2065, "free_blocks_kB": 237, "total_kB": 3072}
