"""Probe (issue 9, session 14): does a pipe's *sync* wake-up slow a two-process lockstep loop?

Linux wakes a pipe's reader with a sync wake-up (the writer is expected to sleep next), which may put
the reader on the writer's CPU. An eventfd write is not a sync wake-up. This probe runs the shape of
the `aircraft` lockstep tick between two forked processes: A ("plant") writes a 100-byte frame,
keeps working for WORK_A (its DDS publish, the tap), waits for the 40-byte answer and works 100 µs
more; B ("flight computer") waits, works WORK_B, answers. Wake-up by the pipe itself (``pipe``) or by
an eventfd beside the pipe (``eventfd``), interleaved, with an optional third busy process
(``--load``: 300 µs busy every 0.8 ms, like a recorder) on the two cores.

    python3 bench/probes/link_wakeup.py [--rounds 3000] [--repeat 3] [--load]

Prints µs per round for each run; ideal is max(WORK_A, WORK_B) + 100 µs when A and B run on separate
CPUs, WORK_A + WORK_B + 100 µs when they share one. Not part of the test suite (timings).
"""
from __future__ import annotations

import argparse
import os
import select
import statistics
import subprocess
import sys
import time

WORK_A, WORK_B, WORK_A2 = 150e-6, 250e-6, 100e-6
FRAME_A, FRAME_B = 100, 40


def _spin(s: float) -> None:
    t = time.perf_counter() + s
    while time.perf_counter() < t:
        pass


def one_run(mode: str, rounds: int) -> float:
    """µs per round of the A-B loop, waking by ``mode`` ('pipe' or 'eventfd')."""
    ab_r, ab_w = os.pipe()
    ba_r, ba_w = os.pipe()
    ea = os.eventfd(0, os.EFD_NONBLOCK)
    eb = os.eventfd(0, os.EFD_NONBLOCK)
    ev = mode == "eventfd"

    def wait(pipe_r: int, efd: int, size: int) -> None:
        if ev:
            select.select([efd], [], [])
            os.eventfd_read(efd)
        else:
            select.select([pipe_r], [], [])
        got = os.read(pipe_r, size)
        assert len(got) == size

    def send(pipe_w: int, efd: int, size: int) -> None:
        os.write(pipe_w, b"x" * size)
        if ev:
            os.eventfd_write(efd, 1)

    pid = os.fork()
    if pid == 0:
        try:
            for _ in range(rounds):
                wait(ab_r, eb, FRAME_A)
                _spin(WORK_B)
                send(ba_w, ea, FRAME_B)
        finally:
            os._exit(0)
    t0 = time.perf_counter()
    for _ in range(rounds):
        send(ab_w, eb, FRAME_A)
        _spin(WORK_A)
        wait(ba_r, ea, FRAME_B)
        _spin(WORK_A2)
    dt = time.perf_counter() - t0
    os.waitpid(pid, 0)
    for fd in (ab_r, ab_w, ba_r, ba_w, ea, eb):
        os.close(fd)
    return dt / rounds * 1e6


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3000)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--load", action="store_true", help="a third busy process beside the loop")
    a = p.parse_args(argv)
    load = None
    if a.load:
        code = ("import time\nwhile True:\n t=time.perf_counter()+300e-6\n"
                " while time.perf_counter()<t: pass\n time.sleep(0.0005)\n")
        load = subprocess.Popen([sys.executable, "-c", code])
    try:
        res: dict[str, list[float]] = {"pipe": [], "eventfd": []}
        for _ in range(a.repeat):
            for mode in res:
                res[mode].append(one_run(mode, a.rounds))
    finally:
        if load is not None:
            load.kill()
            load.wait()
    print(f"ideal: {(max(WORK_A, WORK_B) + WORK_A2) * 1e6:.0f} µs/round on separate CPUs, "
          f"{(WORK_A + WORK_B + WORK_A2) * 1e6:.0f} µs sharing one; load={'on' if a.load else 'off'}")
    for mode, v in res.items():
        print(f"{mode:8s} median {statistics.median(v):6.0f} µs/round  runs " + " ".join(f"{x:.0f}" for x in v))
    r = statistics.median(res["pipe"]) / statistics.median(res["eventfd"])
    print(f"pipe / eventfd (median): {r:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
