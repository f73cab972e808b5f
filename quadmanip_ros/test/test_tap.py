"""The record tap (quadmanip_ros.tap) through real pipes: frames arrive whole, in order and byte for
byte; a full pipe spills instead of blocking or losing; the spill's limit blocks or drops by the
policy; the end frame carries the counts; bad set-ups are refused."""
from __future__ import annotations

import os
import threading
import time

import pytest

from quadmanip_ros.tap import BATCH_BYTES, END, FRAME, FrameParser, RecordTap, TapError, make_pipe

TOPICS = ["/a", "/b", "/c"]


def _payload(k: int) -> bytes:
    return bytes([k % 251]) * (50 + k % 300)


def _read_all(r: int, parser: FrameParser, n: int, timeout_s: float = 10.0) -> list:
    got: list = []
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        chunk = os.read(r, 1 << 16)
        if not chunk:
            break
        got += list(parser.feed(chunk))
    return got


def _read_to_end(r: int, parser: FrameParser) -> list:
    """Every frame until the writer closes the pipe."""
    got: list = []
    while True:
        chunk = os.read(r, 1 << 16)
        if not chunk:
            return got
        got += list(parser.feed(chunk))


@pytest.fixture(params=[0, 700, BATCH_BYTES], ids=["per-frame", "batch-700", "batch-default"])
def batch(request) -> int:
    """The tap's ``batch_bytes``: one write per frame, a batch smaller than the 4 KiB pipe, the default."""
    return request.param


@pytest.fixture
def pipe():
    r, w = make_pipe(4096)          # the smallest pipe: the spill is exercised at once
    yield r, w
    for fd in (r, w):
        try:
            os.close(fd)
        except OSError:
            pass


def test_frames_round_trip_in_order_through_the_spill(pipe, batch):
    r, w = pipe
    tap = RecordTap(w, TOPICS, batch_bytes=batch)
    n = 3000
    for k in range(n):              # nobody reads meanwhile: the pipe fills, the rest spills
        tap.put(k % 3, _payload(k), k)
    tap.release()
    assert tap.spilled > 0 and tap.spill_bytes > 0 and not any(tap.dropped)
    parser = FrameParser(len(TOPICS))
    got = []
    while len(got) < n:             # read while the spill moves into the pipe
        got += list(parser.feed(os.read(r, 1 << 16)))
        tap.flush()
    assert [(i, d, t) for i, d, t in got] == [(k % 3, _payload(k), k) for k in range(n)]
    assert tap.close()
    assert list(parser.feed(os.read(r, 1 << 16))) == [] and os.read(r, 1) == b""
    assert parser.end["published"] == {t: n // 3 for t in TOPICS} and parser.end["dropped"] == {}
    assert parser.pending_bytes == 0


def test_the_parser_takes_any_chunking():
    frames = [(k % 3, _payload(k), 1000 + k) for k in range(40)]
    stream = b"".join(FRAME.pack(len(d), i, t) + d for i, d, t in frames)
    for step in (1, 7, 22, 4096):
        parser = FrameParser(len(TOPICS))
        got = []
        for pos in range(0, len(stream), step):
            got += list(parser.feed(stream[pos:pos + step]))
        assert got == frames and parser.pending_bytes == 0


def test_a_frame_cut_short_stays_pending():
    parser = FrameParser(1)
    frame = FRAME.pack(10, 0, 5) + b"0123456789"
    assert list(parser.feed(frame[:-3])) == []
    assert parser.pending_bytes == len(frame) - 3


def test_an_unknown_topic_index_is_an_error():
    parser = FrameParser(2)
    with pytest.raises(TapError, match="topic index 2"):
        list(parser.feed(FRAME.pack(1, 2, 0) + b"x"))


def test_drop_policy_drops_past_the_limit_and_counts(pipe, batch):
    r, w = pipe
    tap = RecordTap(w, TOPICS, full="drop", spill_limit=20_000, batch_bytes=batch)
    n = 2000
    for k in range(n):
        tap.put(0, _payload(k), k)
    tap.release()
    assert tap.spill_bytes <= 20_000
    dropped, sent = tap.dropped[0], tap.published[0]
    assert dropped > 0 and sent + dropped == n and tap.waits == 0
    parser = FrameParser(len(TOPICS))
    closer = threading.Thread(target=tap.close)
    closer.start()
    got = _read_to_end(r, parser)
    closer.join()
    assert len(got) == sent
    stamps = [t for _, _, t in got]
    assert stamps == sorted(stamps)            # what was kept is in order
    assert parser.end["dropped"] == {"/a": dropped} and parser.end["published"] == {"/a": sent}


def test_block_policy_waits_for_the_reader_past_the_limit(pipe, batch):
    r, w = pipe
    tap = RecordTap(w, TOPICS, full="block", spill_limit=20_000, batch_bytes=batch)
    n = 2000
    parser = FrameParser(len(TOPICS))
    got: list = []

    def late_reader():
        time.sleep(0.3)
        while True:
            chunk = os.read(r, 1 << 16)
            if not chunk:
                return
            got.extend(parser.feed(chunk))
    t = threading.Thread(target=late_reader)
    t.start()
    for k in range(n):
        tap.put(1, _payload(k), k)
    tap.release()
    assert tap.waits > 0 and not any(tap.dropped)
    assert tap.close()
    t.join(10)
    assert [s for _, _, s in got] == list(range(n))
    assert parser.end["published"] == {"/b": n} and parser.end["waits"] == tap.waits


def test_a_closed_reader_breaks_the_tap_without_raising(pipe, batch):
    r, w = pipe
    os.close(r)
    tap = RecordTap(w, TOPICS, batch_bytes=batch)
    tap.put(2, b"abc", 0)
    tap.put(2, b"def", 1)
    tap.release()
    assert tap.broken and tap.dropped[2] == 2 and tap.published[2] == 0
    assert not tap.close(timeout_s=1.0)


def test_close_gives_up_after_its_timeout_and_counts_the_spill_as_dropped(pipe, batch):
    r, w = pipe
    tap = RecordTap(w, TOPICS, batch_bytes=batch)
    for k in range(500):
        tap.put(0, _payload(k), k)
    tap.release()
    # the frames still in the spill (``spilled`` counts those that went through it: with batches some
    # left it again, a frame that fitted where the batch before it did not)
    in_spill = len(tap.spill)
    assert in_spill > 0 and tap.spilled >= in_spill
    t0 = time.monotonic()
    assert not tap.close(timeout_s=0.2)
    assert time.monotonic() - t0 < 5.0
    assert tap.dropped[0] == in_spill and tap.published[0] == 500 - in_spill


def test_wrap_publishes_to_dds_first_then_taps(pipe, batch):
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import deserialize_message

    from quadmanip_ros.cdr import fast_serialize
    r, w = pipe
    calls: list = []

    class Pub:
        topic_name = "/c"

        def publish(self, msg):
            calls.append(("dds", msg))

    class Other:
        topic_name = "/not_tapped"

        def publish(self, msg):
            calls.append(("other", msg))
    tap = RecordTap(w, TOPICS, batch_bytes=batch)
    pub, other = Pub(), Other()
    assert tap.wrap(pub) and not tap.wrap(other)
    msg = WrenchStamped()
    msg.wrench.force.x = 1.5
    pub.publish(msg)
    pub.publish(b"raw-bytes")
    other.publish(msg)
    tap.release()
    assert [c[0] for c in calls] == ["dds", "dds", "other"]
    assert calls[0][1] == fast_serialize(msg) and calls[1][1] == b"raw-bytes"   # serialised once: DDS gets the bytes
    got = list(FrameParser(len(TOPICS)).feed(os.read(r, 1 << 16)))
    assert [i for i, _, _ in got] == [2, 2]
    assert got[0][1] == fast_serialize(msg)
    assert deserialize_message(got[0][1], WrenchStamped).wrench.force.x == 1.5
    assert got[1][1] == b"raw-bytes"
    assert tap.close()


def test_from_env_refuses_bad_setups(tmp_path, pipe):
    _, w = pipe
    assert RecordTap.from_env({}) is None
    with pytest.raises(TapError, match="not a file descriptor"):
        RecordTap.from_env({"QUADMANIP_TAP_FD": "x", "QUADMANIP_TAP_TOPICS": "/a"})
    with pytest.raises(TapError, match="names no topic"):
        RecordTap.from_env({"QUADMANIP_TAP_FD": str(w)})
    with pytest.raises(TapError, match="must be one of"):
        RecordTap.from_env({"QUADMANIP_TAP_FD": str(w), "QUADMANIP_TAP_TOPICS": "/a", "QUADMANIP_TAP_FULL": "wait"})
    f = open(tmp_path / "file", "wb")
    try:
        with pytest.raises(TapError, match="not a pipe"):
            RecordTap.from_env({"QUADMANIP_TAP_FD": str(f.fileno()), "QUADMANIP_TAP_TOPICS": "/a"})
    finally:
        f.close()
    tap = RecordTap.from_env({"QUADMANIP_TAP_FD": str(w), "QUADMANIP_TAP_TOPICS": "/a,/b", "QUADMANIP_TAP_FULL": "drop"})
    assert tap.topics == ["/a", "/b"] and tap.drop


def test_end_index_is_reserved():
    with pytest.raises(TapError, match="at most"):
        r, w = make_pipe()
        try:
            RecordTap(w, [f"/t{i}" for i in range(END)])
        finally:
            os.close(r)
            os.close(w)


def test_wrap_can_leave_the_serialisation_to_dds(pipe, batch):
    from geometry_msgs.msg import WrenchStamped

    from quadmanip_ros.cdr import fast_serialize
    r, w = pipe
    calls: list = []

    class Pub:
        topic_name = "/a"

        def publish(self, msg):
            calls.append(msg)
    tap = RecordTap(w, TOPICS, batch_bytes=batch)
    pub = Pub()
    tap.wrap_nodes([type("N", (), {"publishers": [pub]})()], publish_bytes=False)
    msg = WrenchStamped()
    pub.publish(msg)
    tap.release()
    assert calls == [msg]
    got = list(FrameParser(len(TOPICS)).feed(os.read(r, 1 << 16)))
    assert [(i, d) for i, d, _ in got] == [(0, fast_serialize(msg))]
    with pytest.raises(TapError, match="QUADMANIP_TAP_PUBLISH"):
        os.environ["QUADMANIP_TAP_PUBLISH"] = "json"
        try:
            tap.wrap_nodes([])
        finally:
            del os.environ["QUADMANIP_TAP_PUBLISH"]


def _readable(fd: int) -> bool:
    import select
    return bool(select.select([fd], [], [], 0)[0])


def test_a_batch_waits_for_release_then_goes_in_one_write():
    """Frames put under ``batch_bytes`` stay in the process until ``release`` (the loop's turn ends),
    then go in one ``write``, in order; a batch that reaches ``batch_bytes`` is written by ``put``."""
    r, w = make_pipe()
    try:
        tap = RecordTap(w, TOPICS, batch_bytes=4000)
        for k in range(11):                     # one tick of the flight: ~11 frames
            tap.put(k % 3, _payload(k), k)
        assert not _readable(r) and tap.writes == 0 and tap.published == [0, 0, 0]
        tap.release()
        assert tap.writes == 1 and tap.published == [4, 4, 3]
        parser = FrameParser(len(TOPICS))
        got = list(parser.feed(os.read(r, 1 << 16)))
        assert got == [(k % 3, _payload(k), k) for k in range(11)]
        tap.release()                           # nothing held: nothing written
        assert tap.writes == 1
        k = 11
        while tap.writes == 1:                  # past batch_bytes: put writes the batch itself
            tap.put(0, _payload(k), k)
            k += 1
        assert sum(len(_payload(j)) + FRAME.size for j in range(11, k)) >= 4000
        assert sum(len(_payload(j)) + FRAME.size for j in range(11, k - 1)) < 4000
        got = list(parser.feed(os.read(r, 1 << 16)))
        assert got == [(0, _payload(j), j) for j in range(11, k)]
        assert tap.close()                      # the end frame
        assert list(parser.feed(os.read(r, 1 << 16))) == [] and parser.end["published"]["/a"] == 4 + (k - 11)
        assert parser.end["writes"] == 2 and tap.writes == 3     # the two batches; then the end frame
        assert parser.end["batch_bytes"] == 4000
    finally:
        os.close(r)


def test_close_writes_a_batch_never_released(pipe, batch):
    r, w = pipe
    tap = RecordTap(w, TOPICS, batch_bytes=batch)
    for k in range(5):
        tap.put(1, _payload(k), k)
    assert tap.close()
    parser = FrameParser(len(TOPICS))
    got = _read_to_end(r, parser)
    assert got == [(1, _payload(k), k) for k in range(5)] and parser.end["published"] == {"/b": 5}


def test_from_env_takes_the_batch_size():
    r, w = make_pipe()
    try:
        env = {"QUADMANIP_TAP_FD": str(w), "QUADMANIP_TAP_TOPICS": "/a"}
        assert RecordTap.from_env(env).batch_bytes == BATCH_BYTES
        assert RecordTap.from_env({**env, "QUADMANIP_TAP_BATCH": "0"}).batch_bytes == 0
        assert RecordTap.from_env({**env, "QUADMANIP_TAP_BATCH": "512"}).batch_bytes == 512
        with pytest.raises(TapError, match="QUADMANIP_TAP_BATCH='lots'"):
            RecordTap.from_env({**env, "QUADMANIP_TAP_BATCH": "lots"})
        with pytest.raises(TapError, match="must be >= 0"):
            RecordTap.from_env({**env, "QUADMANIP_TAP_BATCH": "-1"})
    finally:
        os.close(r)
        os.close(w)
