"""SIGINT or SIGTERM to `quadmanip run` finalises the bag (issue 'Reliability'): the runner stops the
nodes (with the record tap the node processes first, then the recorder reads their pipes to the end;
over DDS the recorder first), metadata.yaml is written, its counts equal the records, rosbags reads it
with the embedded schemas only, and the exit code says how the run ended (130 SIGINT, 143 SIGTERM)."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader as RosbagsReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

pytestmark = pytest.mark.ros

SIM_BEFORE_SIGNAL = 0.5   # [s] of sim time reached before the signal is sent


def _start(out: Path, engine: str, duration: float = 60.0) -> tuple[subprocess.Popen, list[str]]:
    cmd = [sys.executable, "-m", "quadmanip_bringup.cli", "run", "--duration", f"{duration:g}", "--engine", engine,
           "--out", str(out), "--no-report"]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    lines: list[str] = []

    def pump():
        for line in p.stderr:
            lines.append(line)
    threading.Thread(target=pump, daemon=True).start()
    return p, lines


def _processes_naming(text: str) -> list[int]:
    """Pids whose command line contains ``text`` (from /proc)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if text.encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def _signal_when(p: subprocess.Popen, lines: list[str], ready, never: str, sig: int, within_s: float) -> int:
    """Send ``sig`` to ``p`` once ``ready()``; its exit code. The process group is killed if it is
    still there at the end (a failed test leaves nothing running)."""
    try:
        deadline = time.monotonic() + within_s
        while not ready():
            assert p.poll() is None, "".join(lines[-30:])
            assert time.monotonic() < deadline, f"{never}:\n" + "".join(lines[-30:])
            time.sleep(0.2)
        p.send_signal(sig)
        return p.wait(timeout=90)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _sim_reached(lines: list[str]) -> float:
    found = [float(m.group(1)) for ln in lines for m in [re.search(r"sim\s+([0-9.]+) s /", ln)] if m]
    return max(found, default=0.0)


@pytest.mark.parametrize("engine, sig", [("ros", signal.SIGINT), ("ros", signal.SIGTERM),
                                         ("inprocess", signal.SIGTERM)])
def test_signal_finalises_the_bag(tmp_path, engine, sig):
    out = tmp_path / "bag"
    p, lines = _start(out, engine)
    rc = _signal_when(p, lines, lambda: _sim_reached(lines) >= SIM_BEFORE_SIGNAL, "no progress", sig, 180)
    assert rc == 128 + int(sig), "".join(lines[-30:])
    assert "bag finalised" in "".join(lines)
    assert (out / "metadata.yaml").is_file()
    store = get_typestore(Stores.EMPTY)
    with RosbagsReader(out) as reader:
        types = {}
        for conn in reader.connections:
            types.update(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        store.register(types)
        n = 0
        per_topic: dict[str, int] = {}
        for conn, _t, raw in reader.messages():
            store.deserialize_cdr(raw, conn.msgtype)
            per_topic[conn.topic] = per_topic.get(conn.topic, 0) + 1
            n += 1
        assert n == reader.message_count > 0
        for conn in reader.connections:
            assert per_topic.get(conn.topic, 0) == conn.msgcount
    assert per_topic["/quadmanip/sim/measurement"] >= int(SIM_BEFORE_SIGNAL * 1000)
    # every node process the runner started (their command lines name files in the bag directory) is gone
    assert not _processes_naming(str(out)), "node processes left running"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_the_bench_stops_the_nodes_it_started(tmp_path, sig):
    """The bench runs the graph through the runner; a signal must reach its clean-up (before SIGTERM
    was handled, the node processes of the soak outlived the bench)."""
    env = {**os.environ, "TMPDIR": str(tmp_path)}   # the bench's work directory, named by every node
    cmd = [sys.executable, "-m", "quadmanip_bringup.cli", "bench", "--no-lockstep", "--no-realtime",
           "--no-engine", "--soak", "120", "--out", str(tmp_path / "results")]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env,
                         start_new_session=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(p.stderr), daemon=True).start()
    rc = _signal_when(p, lines, lambda: len(_processes_naming(str(tmp_path))) >= 3,   # recorder, plant, controllers
                      "the bench started no nodes", sig, 120)
    assert rc == 128 + int(sig), "".join(lines[-30:])
    deadline = time.monotonic() + 10
    while _processes_naming(str(tmp_path)) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = _processes_naming(str(tmp_path))
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, "node processes outlived the bench"


def test_a_stalled_recorder_loses_nothing_in_lockstep(tmp_path):
    """Lockstep promises a complete bag: the recorder stopped (SIGSTOP) for 6 s in the middle of a
    run, ~6000 ticks at this machine's lockstep rate. Over DDS (session 11) the writers' keep-last
    1000 histories lost ~3000 messages a topic; through the record tap the node processes spill
    what the pipe does not take and go on (a controller blocked for 6 s would trip the plant's 5 s
    command watchdog), and the recorder catches up."""
    out = tmp_path / "bag"
    p, lines = _start(out, "ros", duration=30.0)
    try:
        deadline = time.monotonic() + 120
        while _sim_reached(lines) <= 0.0:          # the loop runs (the first progress line past 0 s)
            assert p.poll() is None, "".join(lines[-30:])
            assert time.monotonic() < deadline, "no progress:\n" + "".join(lines[-30:])
            time.sleep(0.2)
        recorders = [pid for pid in _processes_naming(str(out))
                     if b"quadmanip_bringup.recorder_node" in Path(f"/proc/{pid}/cmdline").read_bytes()]
        assert len(recorders) == 1, recorders
        os.kill(recorders[0], signal.SIGSTOP)
        try:
            time.sleep(6.0)
        finally:
            os.kill(recorders[0], signal.SIGCONT)
        rc = p.wait(timeout=240)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    text = "".join(lines)
    assert rc == 0 and "bag is incomplete" not in text, text[-3000:]
    # the stall did fill the pipes: the node processes spilled, dropped nothing and never waited
    import json
    taps = [json.loads(line[len("TAP "):]) for log in (out / "logs").glob("*.log")
            for line in log.read_text(errors="replace").splitlines() if line.startswith("TAP ")]
    assert len(taps) == 2, taps
    assert sum(t["spilled"] for t in taps) > 1000 and not any(t["dropped"] for t in taps), taps
    assert all(t["closed"] for t in taps), taps     # each wrote out its spill and its end frame
