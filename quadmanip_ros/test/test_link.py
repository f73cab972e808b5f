"""Loop links (quadmanip_ros.link) through real pipes, without ROS: the hello sets the routes only
where one side publishes and the other subscribes with the same type; a linked publish reaches the
peer before DDS, whole and in order; a full pipe waits at most block_s and then drops and counts; a
peer that goes away ends its links without an error; a silent peer gets no link; bad set-ups are
refused."""
from __future__ import annotations

import os
import threading
import time

import pytest

from quadmanip_ros.link import (ENV_BLOCK, ENV_IN, ENV_NAME, ENV_OUT, LinkError, Links, links_enabled,
                                make_links)
from quadmanip_ros.tap import make_pipe

M = "pkg/msg/M"


@pytest.fixture
def pair():
    """Two processes' links, A and B, each with a pipe to the other."""
    ab_r, ab_w = make_pipe(64 << 10)
    ba_r, ba_w = make_pipe(64 << 10)
    a = Links("A", {"B": ab_w}, {"B": ba_r}, block_s=0.0)
    b = Links("B", {"A": ba_w}, {"A": ab_r}, block_s=0.0)
    yield a, b
    a.close()
    b.close()


def _handshake(a, b, a_topics, b_topics, timeout_s=5.0):
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("a", a.handshake(*a_topics, timeout_s=timeout_s)))
    t.start()
    out["b"] = b.handshake(*b_topics, timeout_s=timeout_s)
    t.join(10)
    return out


class _Pub:
    def __init__(self, topic, events):
        self.topic_name = topic
        self.events = events

    def publish(self, msg):
        self.events.append(("dds", msg))


def _read_all(links, n, timeout_s=5.0):
    got = []
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        got += list(links.read_ready(links.readable))
        time.sleep(0.001)
    return got


def test_the_hello_routes_only_matching_topics(pair):
    a, b = pair
    heard = _handshake(a, b, ({"/m": M, "/x": M, "/typed": M}, {}),
                       ({"/back": M}, {"/m": M, "/typed": "pkg/msg/Other", "/nobody": M}))
    assert heard["b"]["A"]["name"] == "A" and heard["a"]["B"]["subscribes"]["/m"] == M
    assert list(a.routes) == ["/m"] and [o.peer for o in a.routes["/m"]] == ["B"]
    assert b.served == {"/m": M}              # /typed: another type; /nobody: nobody publishes it
    assert a.served == {} and b.routes == {}  # A subscribes to nothing


def test_a_linked_publish_goes_to_the_peer_first_then_to_dds_and_in_order(pair):
    a, b = pair
    _handshake(a, b, ({"/m": M}, {}), ({}, {"/m": M}))
    events: list = []
    pub = _Pub("/m", events)
    assert a.wrap(pub, serialize=lambda msg: msg.encode())
    assert not a.wrap(_Pub("/other", events), serialize=bytes)
    for k in range(500):
        pub.publish(f"message {k}")
        if k == 0:      # the frame is in B's pipe before the DDS publish is called
            assert events == [("dds", b"message 0")]
    pub.publish(b"raw bytes")                 # bytes (a deferred publish of the tap's) go as they are
    got = _read_all(b, 501)
    assert [d for _, d in got] == [f"message {k}".encode() for k in range(500)] + [b"raw bytes"]
    assert {t for t, _ in got} == {"/m"}
    assert [e[1] for e in events] == [f"message {k}".encode() for k in range(500)] + [b"raw bytes"]
    assert a.counts()["out"]["B"]["sent"] == {"hello": 1, "/m": 501}
    assert b.counts()["in"]["A"]["received"] == {"/m": 501}


def test_a_full_pipe_drops_and_counts_without_waiting_in_realtime(pair):
    a, b = pair
    _handshake(a, b, ({"/m": M}, {}), ({}, {"/m": M}))
    pub = _Pub("/m", [])
    a.wrap(pub, serialize=lambda m: m)
    payload = bytes(1000)
    t0 = time.monotonic()
    for _ in range(200):                      # 200 kB into a 64 KiB pipe nobody reads
        pub.publish(payload)
    assert time.monotonic() - t0 < 1.0
    c = a.counts()["out"]["B"]
    assert c["dropped"]["/m"] > 0 and c["sent"]["/m"] + c["dropped"]["/m"] == 200
    got = _read_all(b, c["sent"]["/m"])
    assert len(got) == c["sent"]["/m"] and all(d == payload for _, d in got)   # whole frames only


def test_a_full_pipe_waits_block_s_for_the_reader():
    r, w = make_pipe(64 << 10)
    r2, w2 = make_pipe(64 << 10)
    a = Links("A", {"B": w}, {"B": r2}, block_s=2.0)
    b = Links("B", {"A": w2}, {"A": r}, block_s=2.0)
    try:
        _handshake(a, b, ({"/m": M}, {}), ({}, {"/m": M}))
        pub = _Pub("/m", [])
        a.wrap(pub, serialize=lambda m: m)
        got: list = []

        def reader():
            time.sleep(0.3)                   # the writer fills the pipe meanwhile and must wait
            deadline = time.monotonic() + 10.0
            while len(got) < 300 and time.monotonic() < deadline:
                got.extend(b.read_ready(b.readable))
                time.sleep(0.001)
        t = threading.Thread(target=reader)
        t.start()
        t0 = time.monotonic()
        for _ in range(300):
            pub.publish(bytes(1000))
        waited = time.monotonic() - t0
        t.join(15)
        assert waited >= 0.2                  # it did wait for the reader (64 KiB hold ~65 frames)
        assert a.counts()["out"]["B"]["dropped"] == {} and len(got) == 300
    finally:
        a.close()
        b.close()


def test_a_peer_that_goes_away_ends_its_links_quietly(pair):
    a, b = pair
    _handshake(a, b, ({"/m": M}, {}), ({}, {"/m": M}))
    pub = _Pub("/m", [])
    a.wrap(pub, serialize=lambda m: m)
    for i in b.ins:                           # B's process ends: its reading end closes
        os.close(i.fd)
    b.ins = []
    pub.publish(b"x")
    pub.publish(b"y")
    c = a.counts()["out"]["B"]
    assert c["broken"] and c["dropped"]["/m"] == 2 and len(pub.events) == 2    # DDS still gets them
    for o in a.outs:                          # A's process ends: B's pipe from A reaches EOF
        os.close(o.fd)
    a.outs = []


def test_eof_takes_the_pipe_out_of_the_wait():
    r, w = make_pipe()
    b = Links("B", {}, {"A": r})
    try:
        os.close(w)
        assert b.readable == [r]
        assert list(b.read_ready([r])) == []
        assert b.readable == [] and b.counts()["in"]["A"]["eof"]
    finally:
        b.close()


def test_a_silent_peer_gets_no_link(pair):
    a, _b = pair
    t0 = time.monotonic()
    heard = a.handshake({"/m": M}, {"/n": M}, timeout_s=0.3)
    assert time.monotonic() - t0 >= 0.3
    assert heard == {"B": None} and a.routes == {} and a.served == {}


def test_bad_set_ups_are_refused():
    assert Links.from_env({}) is None
    with pytest.raises(LinkError, match="is not peer=fd"):
        Links.from_env({ENV_OUT: "justtext", ENV_NAME: "A"})
    with pytest.raises(LinkError, match="not a file descriptor"):
        Links.from_env({ENV_OUT: "B=x", ENV_NAME: "A"})
    with pytest.raises(LinkError, match="QUADMANIP_LINK_NAME"):
        Links.from_env({ENV_IN: "B=3"})
    r, w = make_pipe()
    os.close(r)
    os.close(w)
    with pytest.raises(LinkError, match="not open"):
        Links.from_env({ENV_IN: f"B={r}", ENV_NAME: "A"})
    r, w = make_pipe()
    try:
        with pytest.raises(LinkError, match="QUADMANIP_LINK_BLOCK_S"):
            Links.from_env({ENV_IN: f"B={r}", ENV_NAME: "A", ENV_BLOCK: "-1"})
        links = Links.from_env({ENV_IN: f"B={r}", ENV_NAME: "A", ENV_BLOCK: "0.25"})
        assert links.block_s == 0.25 and links.readable == [r]
    finally:
        os.close(r)
        os.close(w)
    assert links_enabled("1") and not links_enabled("0") and links_enabled("")
    with pytest.raises(LinkError, match="QUADMANIP_LINKS"):
        links_enabled("yes")


def test_make_links_gives_every_process_a_pipe_to_every_other():
    env, fds, made = make_links(["p", "q", "r"], 0.0)
    try:
        assert len(made) == 12 and sorted(f for v in fds.values() for f in v) == sorted(made)
        for n in "pqr":
            e = env[n]
            assert e[ENV_NAME] == n and e[ENV_BLOCK] == "0"
            outs = dict(x.split("=") for x in e[ENV_OUT].split(","))
            ins = dict(x.split("=") for x in e[ENV_IN].split(","))
            assert set(outs) == set(ins) == set("pqr") - {n}
        # p's pipe to q is the one q reads from p
        w = int(dict(x.split("=") for x in env["p"][ENV_OUT].split(","))["q"])
        r = int(dict(x.split("=") for x in env["q"][ENV_IN].split(","))["p"])
        os.write(w, b"hi")
        assert os.read(r, 2) == b"hi"
    finally:
        for fd in made:
            os.close(fd)


def test_wait_readable_blocks_polls_and_reports_a_poll_that_ran_out():
    """link.wait_readable: what the lean loop waits on between ticks. Data already there comes back
    at once, with or without polling; data that comes while it polls is taken by the poll; nothing
    at all comes back empty after the timeout, and only then does a poll count as run out."""
    import threading

    from quadmanip_ros.link import wait_readable

    r, w = os.pipe()
    try:
        assert wait_readable([], 10_000_000, 1_000_000) == ([], False)
        assert wait_readable([r], 20_000_000, 0) == ([], False)            # blocking, nothing came
        assert wait_readable([r], 20_000_000, 5_000_000) == ([], True)     # polled 5 ms, then blocked
        # the poll never outlasts the timeout; it did not run out, as no blocking wait followed it
        assert wait_readable([r], 20_000_000, 50_000_000) == ([], False)
        os.write(w, b"x")
        assert wait_readable([r], 20_000_000, 0) == ([r], False)
        assert wait_readable([r], 20_000_000, 5_000_000) == ([r], False)
        os.read(r, 1)
        writer = threading.Timer(0.01, os.write, (w, b"y"))     # comes while it polls (up to 2 s)
        writer.start()
        try:
            assert wait_readable([r], 5_000_000_000, 2_000_000_000) == ([r], False)
        finally:
            writer.join()
    finally:
        os.close(r)
        os.close(w)


def test_a_deferred_poll_blocks_first_and_returns_what_came_meanwhile():
    """poll_in_ns: the wait blocks that long before it polls. Input that comes while it blocks comes
    back at once (no poll ran out); input that comes in the poll is taken by the poll; nothing at all
    ends empty after the timeout, the poll counted as run out only if a blocking wait followed it."""
    import threading

    from quadmanip_ros.link import wait_readable

    r, w = os.pipe()
    try:
        assert wait_readable([r], 30_000_000, 5_000_000, 10_000_000) == ([], True)
        assert wait_readable([r], 30_000_000, 50_000_000, 10_000_000) == ([], False)  # polled to the timeout
        assert wait_readable([r], 10_000_000, 5_000_000, 40_000_000) == ([], False)   # blocked to the timeout
        writer = threading.Timer(0.01, os.write, (w, b"a"))     # comes while it blocks (up to 2 s)
        writer.start()
        try:
            assert wait_readable([r], 5_000_000_000, 1_000_000, 2_000_000_000) == ([r], False)
        finally:
            writer.join()
        os.read(r, 1)
        writer = threading.Timer(0.02, os.write, (w, b"b"))     # comes while it polls (from 1 ms, up to 2 s)
        writer.start()
        try:
            assert wait_readable([r], 5_000_000_000, 2_000_000_000, 1_000_000) == ([r], False)
        finally:
            writer.join()
    finally:
        os.close(r)
        os.close(w)


def test_the_arrival_clock_predicts_the_next_burst_a_period_after_the_last():
    """ArrivalClock: bursts a steady period apart give that period; the frames within a burst and a
    gap that is a lost tick or a pause do not move it; a lasting change of rate does, after
    RESET_AFTER odd gaps; an input a whole period overdue has no prediction."""
    from quadmanip_ros.link import ArrivalClock

    c = ArrivalClock(burst_ns=200_000)
    assert c.due(0) is None
    t = 1_000_000
    for k in range(20):
        c.arrived(t + k * 1_000_000)
        c.arrived(t + k * 1_000_000 + 50_000)          # the rest of the tick's burst
    last = t + 19 * 1_000_000
    assert c.period == pytest.approx(1_000_000)
    assert c.due(last + 10) == last + 1_000_000
    assert c.due(last + 1_999_999) == last + 1_000_000
    assert c.due(last + 2_000_000) is None               # a whole period overdue: no prediction
    c.arrived(last + 3_000_000)                          # two ticks lost: not averaged in
    assert c.period == pytest.approx(1_000_000)
    c.arrived(last + 4_100_000)                          # a late one moves the mean by 1/8 of its error
    assert c.period == pytest.approx(1_000_000 + 100_000 / 8)
    now = last + 4_100_000
    for k in range(1, ArrivalClock.RESET_AFTER + 1):     # the rate goes to 250 Hz for good
        c.arrived(now + k * 4_000_000)
    assert c.period == pytest.approx(4_000_000)
    jitter = ArrivalClock(burst_ns=200_000)               # jitter around a 1 ms period averages out
    for k, dt in enumerate([0, 40_000, -30_000, 10_000, -20_000] * 8):
        jitter.arrived(k * 1_000_000 + dt)
    assert abs(jitter.period - 1_000_000) < 20_000


def test_when_the_lean_loop_polls_comes_from_the_environment(monkeypatch):
    from quadmanip_ros.link import spin_when_from_env
    monkeypatch.delenv("QUADMANIP_SPIN_WHEN", raising=False)
    assert spin_when_from_env() == "now"
    for v, want in (("", "now"), (" due ", "due"), ("now", "now")):
        monkeypatch.setenv("QUADMANIP_SPIN_WHEN", v)
        assert spin_when_from_env() == want
    for bad in ("Due", "later", "1"):
        monkeypatch.setenv("QUADMANIP_SPIN_WHEN", bad)
        with pytest.raises(ValueError, match="must be one of now, due"):
            spin_when_from_env()


def test_the_lean_loops_poll_budget_comes_from_one_number(monkeypatch):
    from quadmanip_ros.spin import spin_ns_from_env
    monkeypatch.delenv("QUADMANIP_SPIN_US", raising=False)
    assert spin_ns_from_env() == 0
    for v, ns in (("", 0), ("0", 0), ("600", 600_000), (" 12.5 ", 12_500)):
        monkeypatch.setenv("QUADMANIP_SPIN_US", v)
        assert spin_ns_from_env() == ns
    for bad in ("controllers:600", "-1", "nan", "inf", "x"):
        monkeypatch.setenv("QUADMANIP_SPIN_US", bad)
        with pytest.raises(ValueError, match="one number of microseconds"):
            spin_ns_from_env()


def test_spin_us_takes_a_finite_number_of_microseconds():
    from quadmanip_ros.link import spin_us
    assert spin_us("") == 0.0 and spin_us(" 300 ") == 300.0 and spin_us("0.5") == 0.5
    for bad in ("-1", "nan", "inf", "-inf", "x", "plant:3"):
        with pytest.raises(ValueError, match="not a number of microseconds"):
            spin_us(bad)
