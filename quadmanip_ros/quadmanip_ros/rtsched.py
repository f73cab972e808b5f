"""SCHED_FIFO for a node process's loop (``QUADMANIP_LOOP_FIFO``, set by the runner from
``QUADMANIP_RT_PRIORITY``; docs/performance.md, "Session 14").

Why: in realtime at 1 kHz on two cores the loop's processes share the CPUs with the recorder, the
runner and whatever else the machine runs; in the normal class a runnable recorder or a stall of
the machine delays the measurement's answer past the next tick. With the loop in SCHED_FIFO the
recorder (normal class) runs in the loop's idle time.

When: once the process is about to spin its loop, not at exec. At start-up every process loads its
numba kernels and Fast DDS discovers the graph. With five processes on two CPUs in SCHED_FIFO from
exec (no time slices among equals), two of them sat at ~95 % CPU each for minutes inside numba's
cache load while the others waited (why the load took that long was not pinned down). So the
switch is made here, for every thread the process has then (its Fast DDS threads included);
threads made later inherit it from their creator.

This module imports no rclpy.
"""
from __future__ import annotations

import os

ENV_LOOP_FIFO = "QUADMANIP_LOOP_FIFO"


class RtSchedError(ValueError):
    """A ``QUADMANIP_LOOP_FIFO`` value that is not a priority 1-98."""


def parse_priority(text: str) -> int | None:
    """A SCHED_FIFO priority written as a plain integer 1-98 (99 is left to the kernel's own
    threads), or None if ``text`` is not one."""
    try:
        prio = int(text)
    except ValueError:
        return None
    return prio if 1 <= prio <= 98 and str(prio) == text else None


def loop_fifo_from_env(env=None) -> int | None:
    """The SCHED_FIFO priority the runner asked this process's loop to take, or None."""
    v = (os.environ if env is None else env).get(ENV_LOOP_FIFO, "").strip()
    if not v:
        return None
    prio = parse_priority(v)
    if prio is None:
        raise RtSchedError(f"{ENV_LOOP_FIFO}={v!r}: must be a SCHED_FIFO priority 1-98")
    return prio


def enter_fifo(prio: int, pid: int | None = None) -> dict:
    """Put every thread of process ``pid`` (default: this one) in SCHED_FIFO ``prio``. Returns
    {"priority", "threads", "set", "failed": {tid: error}}: a thread that ended meanwhile is not
    counted; one the kernel refuses is listed (the process goes on in the normal class for it)."""
    base = f"/proc/{pid or os.getpid()}/task"
    done, failed = 0, {}
    param = os.sched_param(prio)
    for name in sorted(os.listdir(base)):
        tid = int(name)
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            done += 1
        except ProcessLookupError:
            continue
        except OSError as exc:
            failed[tid] = str(exc)
    return {"priority": prio, "threads": done + len(failed), "set": done, "failed": failed}


__all__ = ["ENV_LOOP_FIFO", "RtSchedError", "enter_fifo", "loop_fifo_from_env", "parse_priority"]
