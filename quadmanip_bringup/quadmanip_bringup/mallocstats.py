"""What glibc's allocator holds, in use and free, per arena: the diagnosis of the recorder's growth.

Why (issue 10): a realtime soak grew the recorder's anonymous memory by 3-5 MB in a step after
~380 s, while Python's own allocations (tracemalloc) did not grow and the DDS reader queues were
reserved in full at start. The resident size alone cannot tell apart

- memory in use (a leak, or a buffer that grew and stays: ``in_use_kB`` grows),
- memory freed but kept by glibc (fragmentation, a raised mmap threshold: ``free_kB`` grows), and
- a new arena, which a thread gets when it finds the others locked (``arenas`` grows).

:func:`snapshot` reads all three from glibc (``mallinfo2`` for the totals, ``malloc_info`` for the
arenas) in a few milliseconds, so the recorder takes one early in a run and one at its end and
prints both in its summary. Outside glibc (or before 2.33, no ``mallinfo2``) it returns None.

glibc's figures do not cover every anonymous page: Python's small-object allocator takes its arenas
with ``mmap`` directly, and so do thread stacks and parts of Fast DDS. So the snapshot also holds
``pymalloc`` (``sys._debugmallocstats``: arenas current and at their highwater mark, bytes in
allocated and in free blocks) and ``process`` (``/proc/self/status`` RssAnon/RssFile/RssShmem and
threads; ``/proc/self/smaps``: resident anonymous memory by kind, [heap] = glibc's main arena,
[stack], and the unnamed mappings where mmap'd memory lives). The first soak with it (session 6)
grew RssAnon by 3.7 MB while glibc's in-use bytes grew by 0.3 MB and its heap shrank.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import re
import tempfile
from typing import Any


class _Mallinfo2(ctypes.Structure):
    # glibc >= 2.33, malloc.h: every field a size_t
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
                 "uordblks", "fordblks", "keepcost")]


def _libc() -> Any | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallinfo2.restype = _Mallinfo2
        libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
        libc.malloc_info.restype = ctypes.c_int
        libc.fopen.argtypes = [ctypes.c_char_p, ctypes.c_char_p]
        libc.fopen.restype = ctypes.c_void_p
        libc.fclose.argtypes = [ctypes.c_void_p]
        return libc
    except (OSError, AttributeError):
        return None


_LIBC = _libc()
_HEAP = re.compile(r'<heap nr="(\d+)">')
_SYSTEM_CURRENT = re.compile(r'<system type="current" size="(\d+)"/>')


def available() -> bool:
    """True where glibc's ``mallinfo2`` and ``malloc_info`` exist."""
    return _LIBC is not None


def malloc_info_xml() -> str:
    """glibc's ``malloc_info`` document (every arena, its free chunks by size and its system bytes)."""
    if _LIBC is None:
        raise OSError("glibc's malloc_info is not available")
    fd, path = tempfile.mkstemp(prefix="quadmanip-malloc-info-", suffix=".xml")
    os.close(fd)
    try:
        fp = _LIBC.fopen(path.encode(), b"w")
        if not fp:
            raise OSError(f"fopen({path}) failed")
        try:
            if _LIBC.malloc_info(0, fp) != 0:
                raise OSError("malloc_info failed")
        finally:
            _LIBC.fclose(fp)
        with open(path, encoding="utf-8") as f:
            return f.read()
    finally:
        os.unlink(path)


def arena_bytes(xml: str) -> list[int]:
    """The bytes each arena has from the system (``<system type="current">`` of each ``<heap>``), in
    arena order; the document's last ``system current`` (the total) is not included."""
    out = []
    for block in xml.split("</heap>")[:-1]:
        m = _SYSTEM_CURRENT.search(block[block.rfind("<heap nr="):])
        out.append(int(m.group(1)) if m else 0)
    return out


def pymalloc_stats() -> dict[str, int]:
    """Python's small-object allocator: ``arenas``, ``arenas_highwater``, ``allocated_blocks_kB``,
    ``free_blocks_kB`` and ``total_kB`` (its arenas' bytes), from ``sys._debugmallocstats``, which
    writes to the C stderr: fd 2 goes to a temporary file for the call (what another thread writes to
    stderr in those few milliseconds goes there too, and is dropped). {} if it is unavailable."""
    import sys
    fn = getattr(sys, "_debugmallocstats", None)
    if fn is None:
        return {}
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        sys.stderr.flush()
        saved = os.dup(2)
        try:
            os.dup2(tmp.fileno(), 2)
            fn()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        text = tmp.read().decode("utf-8", "replace")
    return parse_debugmallocstats(text)


_PYMALLOC_KEYS = {"# arenas allocated current": "arenas", "# arenas highwater mark": "arenas_highwater",
                  "# bytes in allocated blocks": "allocated_blocks_kB",
                  "# bytes in available blocks": "free_blocks_kB", "Total": "total_kB"}


def parse_debugmallocstats(text: str) -> dict[str, int]:
    """The figures of :func:`pymalloc_stats` from the text of ``sys._debugmallocstats`` (the first
    ``Total``: the arenas; the second is the arena map)."""
    out: dict[str, int] = {}
    for line in text.splitlines():
        key, sep, value = line.partition("=")
        key = key.strip()
        if not sep or key not in _PYMALLOC_KEYS or _PYMALLOC_KEYS[key] in out:
            continue
        n = int(value.strip().replace(",", ""))
        name = _PYMALLOC_KEYS[key]
        out[name] = n // 1024 if name.endswith("_kB") else n
    return out


def process_memory() -> dict[str, int]:
    """Resident memory of this process, kB: ``rss``, ``rss_anon``, ``rss_file``, ``rss_shmem`` and
    ``threads`` (/proc/self/status); from /proc/self/smaps the resident anonymous memory of
    ``heap`` ([heap]), ``stacks`` ([stack]), ``anon_mmap`` (unnamed anonymous mappings) and their
    number ``anon_mappings``. {} where /proc is not Linux's."""
    out: dict[str, int] = {}
    keys = {"VmRSS": "rss", "RssAnon": "rss_anon", "RssFile": "rss_file", "RssShmem": "rss_shmem",
            "Threads": "threads"}
    try:
        with open("/proc/self/status", encoding="utf-8") as f:
            for line in f:
                k, _, v = line.partition(":")
                if k in keys:
                    out[keys[k]] = int(v.split()[0])
        heap = stacks = anon = count = 0
        name = ""
        with open("/proc/self/smaps", encoding="utf-8") as f:
            for line in f:
                head = line.split()
                if head and "-" in head[0] and len(head) >= 5 and ":" in head[3]:   # a mapping's first line
                    name = head[5] if len(head) > 5 else ""
                    if not name:
                        count += 1
                elif head and head[0] == "Anonymous:":
                    kb = int(head[1])
                    if name == "[heap]":
                        heap += kb
                    elif name.startswith("[stack"):
                        stacks += kb
                    elif not name:
                        anon += kb
        out.update(heap=heap, stacks=stacks, anon_mmap=anon, anon_mappings=count)
    except (OSError, ValueError, IndexError):
        return out
    return out


def mallinfo2_arena_bytes() -> int:
    """glibc's ``mallinfo2().arena``: bytes from the system in every arena (not mmap'd chunks)."""
    if _LIBC is None:
        raise OSError("glibc's mallinfo2 is not available")
    return int(_LIBC.mallinfo2().arena)


def snapshot() -> dict[str, Any] | None:
    """The allocator's state now, kB: ``heap_kB`` (from the system, every arena, sbrk/mmap'd heaps),
    ``in_use_kB`` (allocated chunks), ``free_kB`` (free chunks kept), ``mmap_kB`` (chunks mmap'd
    one by one, above the mmap threshold), ``releasable_kB`` (free top of the main heap), ``arenas``
    and ``arena_kB`` (each arena's system bytes). None outside glibc."""
    if _LIBC is None:
        return None
    mi = _LIBC.mallinfo2()
    xml = malloc_info_xml()
    per_arena = arena_bytes(xml)
    # heap_kB from the same malloc_info document as arena_kB: mallinfo2 is a second call, and in a
    # process whose other threads allocate (DDS) the two would not add up
    return {"heap_kB": sum(per_arena) // 1024, "in_use_kB": mi.uordblks // 1024, "free_kB": mi.fordblks // 1024,
            "mmap_kB": mi.hblkhd // 1024, "mmap_chunks": mi.hblks, "releasable_kB": mi.keepcost // 1024,
            "free_chunks": mi.ordblks, "arenas": len(_HEAP.findall(xml)),
            "arena_kB": [b // 1024 for b in per_arena],
            "pymalloc": pymalloc_stats(), "process": process_memory()}


def difference(first: dict[str, Any], last: dict[str, Any]) -> dict[str, Any]:
    """``last - first`` for every scalar field (and those of ``pymalloc`` and ``process``); arenas
    that exist only in ``last`` count from 0."""
    out: dict[str, Any] = {k: last[k] - first[k] for k in last if isinstance(last[k], int)}
    for group in ("pymalloc", "process"):
        a, b = first.get(group) or {}, last.get(group) or {}
        out[group] = {k: b[k] - a[k] for k in b if k in a}
    a, b = first["arena_kB"], last["arena_kB"]
    out["arena_kB"] = [b[i] - (a[i] if i < len(a) else 0) for i in range(len(b))]
    return out
