"""quadmanip_ros.rtsched: the loop's SCHED_FIFO switch, for every thread of a process."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from quadmanip_ros.rtsched import RtSchedError, loop_fifo_from_env


def test_env_values():
    assert loop_fifo_from_env({}) is None and loop_fifo_from_env({"QUADMANIP_LOOP_FIFO": ""}) is None
    assert loop_fifo_from_env({"QUADMANIP_LOOP_FIFO": "50"}) == 50
    for bad in ("0", "99", "x", "5.0", "+5"):
        with pytest.raises(RtSchedError, match="QUADMANIP_LOOP_FIFO"):
            loop_fifo_from_env({"QUADMANIP_LOOP_FIFO": bad})


def _child(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=60)


def test_every_thread_of_a_child_is_switched_or_the_refusal_is_listed():
    # threads made before the switch are switched; one made after inherits it from its creator
    r = _child("""
        import json, os, threading
        from quadmanip_ros.rtsched import enter_fifo
        ev = threading.Event()
        ts = [threading.Thread(target=ev.wait) for _ in range(3)]
        for t in ts: t.start()
        try:
            res = enter_fifo(40)
            late = []
            t = threading.Thread(target=lambda: late.append(os.sched_getscheduler(0)))
            t.start(); t.join()
            pol = {}
            for tid in os.listdir('/proc/self/task'):
                try:
                    pol[tid] = os.sched_getscheduler(int(tid))
                except ProcessLookupError:  # the late thread, still listed for a moment after join
                    pass
        finally:                # an error must not leave the waiting threads (and the child) hanging
            ev.set()
        for t in ts: t.join()
        print(json.dumps({"res": res, "policies": sorted(set(pol.values())), "late": late,
                          "fifo": os.SCHED_FIFO}))
    """)
    assert r.returncode == 0, r.stderr
    import json
    out = json.loads(r.stdout)
    res = out["res"]
    assert res["priority"] == 40 and res["threads"] == 4 and res["set"] + len(res["failed"]) == 4
    if res["failed"]:       # not permitted here: every thread refused, none switched
        assert res["set"] == 0 and out["policies"] != [out["fifo"]]
    else:
        assert out["policies"] == [out["fifo"]] and out["late"] == [out["fifo"]]
