"""BagWriter / BagReader / repair: round trips through tmp_path, read back by tools that know nothing of
this project (rosbags with types from the embedded schemas only, the plain mcap reader with mcap_ros2)."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml
from geometry_msgs.msg import WrenchStamped
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader as RosbagsReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosgraph_msgs.msg import Clock

from quadmanip_bringup.bagfile import (
    BagError,
    _FastMessages,
    _PackedRecords,
    BagReader,
    BagWriter,
    QosProfile,
    qos_yaml,
    read_metadata,
    repair,
)
from quadmanip_bringup.definitions import SEPARATOR, message_definition
from quadmanip_msgs.msg import Measurement

MS = 1_000_000
TOPICS = {"/qm/measurement": "quadmanip_msgs/msg/Measurement",
          "/qm/wrench": "geometry_msgs/msg/WrenchStamped",
          "/clock": "rosgraph_msgs/msg/Clock"}


def measurement(k: int) -> Measurement:
    m = Measurement()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * MS, 10**9)
    m.header.frame_id = "world"
    m.q = [k + 0.125 * i for i in range(8)]
    m.tick = k
    return m


def wrench(k: int) -> WrenchStamped:
    w = WrenchStamped()
    w.header.stamp.sec, w.header.stamp.nanosec = divmod(k * MS, 10**9)
    w.header.frame_id = "ee"
    w.wrench.force.x, w.wrench.force.y, w.wrench.force.z = 0.5 * k, -1.0 * k, 2.0
    w.wrench.torque.x, w.wrench.torque.y, w.wrench.torque.z = 1e-3 * k, 0.0, -0.25
    return w


def clock(k: int) -> Clock:
    c = Clock()
    c.clock.sec, c.clock.nanosec = divmod(k * MS, 10**9)
    return c


def write_bag(path: Path, ticks: int, written: list | None = None, **kw) -> dict[str, int]:
    """ticks x (clock, measurement, wrench every 2nd tick) at 1 kHz log time; returns counts.
    ``written``: if given, gets the (topic, bytes) of the first 10 records, as written."""
    counts = dict.fromkeys(TOPICS, 0)

    def put(topic, data, t, **kw2):
        if written is not None and len(written) < 10:
            written.append((topic, data))
        w.write(topic, data, t, **kw2)
    with BagWriter(path, **kw) as w:
        for name, type_name in TOPICS.items():
            w.add_topic(name, type_name)
        for k in range(ticks):
            t = 1_000_000_000 + k * MS
            put("/clock", serialize_message(clock(k)), t)
            put("/qm/measurement", serialize_message(measurement(k)), t, publish_time_ns=t - 5)
            counts["/clock"] += 1
            counts["/qm/measurement"] += 1
            if k % 2 == 0:
                put("/qm/wrench", serialize_message(wrench(k)), t)
                counts["/qm/wrench"] += 1
    return counts


def check_plain(topic: str, msg, k: int) -> None:
    """Fields of a message decoded by a foreign library equal what was serialised for tick k."""
    if topic == "/clock":
        assert (msg.clock.sec, msg.clock.nanosec) == divmod(k * MS, 10**9)
    elif topic == "/qm/measurement":
        assert msg.tick == k and msg.header.frame_id == "world"
        assert list(msg.q) == [k + 0.125 * i for i in range(8)]
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(k * MS, 10**9)
    else:
        assert msg.header.frame_id == "ee"
        f, t = msg.wrench.force, msg.wrench.torque
        assert (f.x, f.y, f.z, t.x, t.y, t.z) == (0.5 * k, -1.0 * k, 2.0, 1e-3 * k, 0.0, -0.25)


def rosbags_read(path: Path) -> list[tuple[str, int, object]]:
    """All messages of a bag through rosbags, types registered from the bag's own schemas only."""
    store = get_typestore(Stores.EMPTY)
    out = []
    with RosbagsReader(path) as reader:
        types = {}
        for conn in reader.connections:
            types.update(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        store.register(types)
        for conn, t, raw in reader.messages():
            out.append((conn.topic, t, store.deserialize_cdr(raw, conn.msgtype)))
    return out


def tick_of(topic: str, log_time: int) -> int:
    return (log_time - 1_000_000_000) // MS


# ------------------------------------------------------------------------------------ round trips


def test_roundtrip_rosbags(tmp_path: Path):
    bag = tmp_path / "run"
    counts = write_bag(bag, 1500)
    with RosbagsReader(bag) as reader:
        assert reader.message_count == sum(counts.values())
        by_topic = {c.topic: c for c in reader.connections}
        assert set(by_topic) == set(TOPICS)
        for name, conn in by_topic.items():
            assert conn.msgtype == TOPICS[name]
            assert conn.msgcount == counts[name]
            assert conn.digest == message_definition(TOPICS[name]).type_hash
            qos = conn.ext.offered_qos_profiles[0]
            assert qos.depth == 1000 and qos.reliability.name == "RELIABLE"
        assert reader.ros_distro == "jazzy"
    msgs = rosbags_read(bag)
    assert len(msgs) == sum(counts.values())
    for topic, t, msg in msgs:
        check_plain(topic, msg, tick_of(topic, t))


def test_roundtrip_mcap_reader_with_embedded_schemas(tmp_path: Path):
    bag = tmp_path / "run"
    counts = write_bag(bag, 600, compression="none")
    path = bag / "run_0.mcap"
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        assert reader.get_header().library
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == set(TOPICS.values())
        for s in schemas.values():
            assert s.encoding == "ros2msg"
            assert s.data.decode() == message_definition(s.name).text
        assert f"\n{SEPARATOR}\nMSG: std_msgs/Header\n" in schemas["quadmanip_msgs/msg/Measurement"].data.decode()
        for ch in summary.channels.values():
            assert ch.message_encoding == "cdr"
            assert yaml.safe_load(ch.metadata["offered_qos_profiles"])[0]["history"] == "keep_last"
            assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
        got = dict.fromkeys(TOPICS, 0)
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            check_plain(channel.topic, decoded, tick_of(channel.topic, message.log_time))
            got[channel.topic] += 1
            if channel.topic == "/qm/measurement":
                assert message.publish_time == message.log_time - 5
    assert got == counts


def test_metadata_yaml_as_jazzy_writes_it(tmp_path: Path):
    bag = tmp_path / "run_a"
    counts = write_bag(bag, 1000, custom_data={"scenario": "paper"})
    info = read_metadata(bag)
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["run_a_0.mcap"]
    assert info["message_count"] == sum(counts.values())
    assert info["starting_time"]["nanoseconds_since_epoch"] == 1_000_000_000
    assert info["duration"]["nanoseconds"] == 999 * MS
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    assert info["files"] == [{"path": "run_a_0.mcap", "starting_time": {"nanoseconds_since_epoch": 1_000_000_000},
                              "duration": {"nanoseconds": 999 * MS}, "message_count": sum(counts.values())}]
    assert info["custom_data"] == {"scenario": "paper"} and info["ros_distro"] == "jazzy"
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    for name, entry in topics.items():
        meta = entry["topic_metadata"]
        assert entry["message_count"] == counts[name]
        assert meta["type"] == TOPICS[name] and meta["serialization_format"] == "cdr"
        assert meta["type_description_hash"] == message_definition(TOPICS[name]).type_hash
        (qos,) = meta["offered_qos_profiles"]  # version 9: a YAML list, not a string
        assert qos == {"history": "keep_last", "depth": 1000, "reliability": "reliable",
                       "durability": "volatile", "deadline": {"sec": 9223372036, "nsec": 854775807},
                       "lifespan": {"sec": 9223372036, "nsec": 854775807}, "liveliness": "automatic",
                       "liveliness_lease_duration": {"sec": 9223372036, "nsec": 854775807},
                       "avoid_ros_namespace_conventions": False}
    # the same metadata is embedded in the file, as the rosbag2 MCAP plugin does
    with open(bag / "run_a_0.mcap", "rb") as f:
        records = [m for m in make_reader(f).iter_metadata() if m.name == "rosbag2"]
    assert yaml.safe_load(records[-1].metadata["serialized_metadata"])["message_count"] == info["message_count"]
    # counts equal the records
    with open(bag / "run_a_0.mcap", "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == info["message_count"]


def test_qos_yaml_string():
    text = qos_yaml([QosProfile(depth=7, reliability="best_effort")])
    assert text.startswith("- history: keep_last\n  depth: 7\n  reliability: best_effort\n")
    assert not text.endswith("\n")


def test_chunks_are_bounded_in_time_and_size(tmp_path: Path):
    write_bag(tmp_path / "t", 2000, chunk_wall_s=None)
    write_bag(tmp_path / "s", 2000, chunk_size=8192, chunk_wall_s=None)
    with open(tmp_path / "t" / "t_0.mcap", "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) == 4
    assert all(c.message_end_time - c.message_start_time < 500 * MS for c in chunks)
    with open(tmp_path / "s" / "s_0.mcap", "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) > 20
    # a chunk is written once its message bytes pass chunk_size: it overshoots by one message at most
    # (the first one also holds the schema and channel records)
    assert all(8192 <= c.uncompressed_size < 8192 + 512 for c in chunks[1:-1])


def test_bag_reader(tmp_path: Path):
    bag = tmp_path / "run"
    written: list = []
    counts = write_bag(bag, 300, written)
    with BagReader(bag) as r:
        assert r.types == TOPICS
        assert {n: t.message_count for n, t in r.topics.items()} == counts
        assert r.message_count == sum(counts.values())
        assert r.definitions()["geometry_msgs/msg/WrenchStamped"] == \
            message_definition("geometry_msgs/msg/WrenchStamped").text
        msgs = list(r.messages())
        assert len(msgs) == r.message_count
        assert [m.topic for m in msgs[:5]] == ["/clock", "/qm/measurement", "/qm/wrench", "/clock",
                                               "/qm/measurement"]
        # the very bytes written (not a fresh serialize_message: rclpy leaves CDR padding bytes
        # uninitialised, so two serialisations of one message may differ there)
        assert [(m.topic, m.data) for m in msgs[:10]] == written
        assert deserialize_message(msgs[1].data, Measurement) == measurement(0)
        assert sum(1 for _ in r.messages(["/qm/wrench"])) == counts["/qm/wrench"]
        with pytest.raises(BagError, match="not in bag"):
            list(r.messages(["/nope"]))


# ------------------------------------------------------------------------------------ domain errors


def test_writer_refuses_bad_use(tmp_path: Path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(BagError, match="not empty"):
        BagWriter(tmp_path / "full")
    with pytest.raises(BagError, match="compression"):
        BagWriter(tmp_path / "c", compression="brotli")
    with BagWriter(tmp_path / "w") as w:
        with pytest.raises(BagError, match="no definition"):
            w.add_topic("/x", "quadmanip_msgs/msg/Nope")
        with pytest.raises(BagError, match="fully qualified"):
            w.add_topic("x", "rosgraph_msgs/msg/Clock")
        w.add_topic("/x", "rosgraph_msgs/msg/Clock")
        with pytest.raises(BagError, match="already"):
            w.add_topic("/x", "rosgraph_msgs/msg/Clock")
        with pytest.raises(BagError, match="not added"):
            w.write("/y", b"", 0)
    with pytest.raises(BagError, match="closed"):
        w.write("/x", serialize_message(clock(0)), 0)
    assert read_metadata(tmp_path / "w")["message_count"] == 0


def test_reader_errors_are_bag_errors(tmp_path: Path):
    with pytest.raises(BagError, match="does not exist"):
        BagReader(tmp_path / "missing")
    bag = tmp_path / "run"
    write_bag(bag, 1200, chunk_wall_s=None)
    meta = (bag / "metadata.yaml").read_text()
    mcap = (bag / "run_0.mcap").read_bytes()

    (bag / "metadata.yaml").unlink()
    with pytest.raises(BagError, match="repair"):
        BagReader(bag)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [1, 2\n")
    with pytest.raises(BagError, match="not valid YAML"):
        BagReader(bag)
    (bag / "metadata.yaml").write_text(meta.replace("storage_identifier: mcap", "storage_identifier: sqlite3"))
    with pytest.raises(BagError, match="sqlite3"):
        BagReader(bag)
    (bag / "metadata.yaml").write_text(meta.replace("version: 9", "version: 99"))
    with pytest.raises(BagError, match="version 99"):
        BagReader(bag)
    (bag / "metadata.yaml").write_text(meta)

    (bag / "run_0.mcap").write_bytes(mcap[: len(mcap) // 2])
    with pytest.raises(BagError, match="truncated"):
        BagReader(bag)
    (bag / "run_0.mcap").write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(BagError, match="not an MCAP"):
        BagReader(bag)
    (bag / "run_0.mcap").unlink()
    with pytest.raises(BagError, match="missing"):
        BagReader(bag)

    # a flipped byte inside a chunk: reading stops with a BagError, not a library traceback
    (bag / "run_0.mcap").write_bytes(corrupt_second_chunk(mcap, bag))
    r = BagReader(bag)
    with pytest.raises(BagError, match="corrupt"):
        list(r.messages())


def corrupt_second_chunk(data: bytes, bag: Path) -> bytes:
    tmp = bag.parent / "probe.mcap"
    tmp.write_bytes(data)
    with open(tmp, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    tmp.unlink()
    c = chunks[1]
    at = c.chunk_start_offset + c.chunk_length // 2
    return data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:]


# ------------------------------------------------------------------------------------------- repair


def test_repair_truncated_anywhere(tmp_path: Path):
    src = tmp_path / "src"
    counts = write_bag(src, 1500, chunk_wall_s=None)
    data = (src / "src_0.mcap").read_bytes()
    sent = [(m.topic, m.log_time_ns) for m in BagReader(src).messages()]
    for i, cut in enumerate([40, 300, len(data) // 5, len(data) // 3, len(data) // 2, len(data) - 100,
                             len(data) - 1, len(data)]):
        bag = tmp_path / f"cut{i}"
        bag.mkdir()
        (bag / f"cut{i}_0.mcap").write_bytes(data[:cut])
        try:
            report = repair(bag)
        except BagError as exc:  # only when not even the header survived
            assert cut < 64, (cut, exc)
            continue
        got = [(m.topic, m.log_time_ns) for m in BagReader(bag).messages()]
        assert got == sent[: len(got)], cut  # a prefix of what was written, in order
        assert report.message_count == len(got)
        assert sum(report.topic_counts.values()) == len(got)
        assert len(rosbags_read(bag)) == len(got)
        if cut == len(data):
            assert report.rewritten == [] and len(got) == sum(counts.values())
        else:
            assert report.rewritten == [f"cut{i}_0.mcap"] and (bag / f"cut{i}_0.mcap.damaged").exists()
            # at most the chunk in progress is lost: 0.5 s of 1 kHz ticks, 2.5 messages per tick
            if cut > len(data) * 0.9:
                assert len(got) >= len(sent) - 1250


def test_repair_stops_at_a_corrupt_chunk(tmp_path: Path):
    bag = tmp_path / "run"
    write_bag(bag, 1500, chunk_wall_s=None)
    data = (bag / "run_0.mcap").read_bytes()
    (bag / "run_0.mcap").write_bytes(corrupt_second_chunk(data, bag))
    (bag / "metadata.yaml").unlink()
    report = repair(bag, keep_damaged=False)
    assert report.rewritten == ["run_0.mcap"] and "damaged" in report.problems[0]
    assert not (bag / "run_0.mcap.damaged").exists()
    assert report.message_count == 1250  # the first chunk: 500 ticks
    assert len(rosbags_read(bag)) == 1250


def test_repair_errors(tmp_path: Path):
    with pytest.raises(BagError, match="does not exist"):
        repair(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(BagError, match="no .mcap"):
        repair(tmp_path / "empty")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "junk_0.mcap").write_bytes(b"\x00" * 100)
    with pytest.raises(BagError, match="header"):
        repair(tmp_path / "junk")


WRITER_SCRIPT = textwrap.dedent("""
    import sys, time
    from rclpy.serialization import serialize_message
    from quadmanip_bringup.bagfile import BagWriter
    from quadmanip_msgs.msg import Measurement
    w = BagWriter(sys.argv[1], chunk_wall_s=None)
    w.add_topic("/qm/measurement", "quadmanip_msgs/msg/Measurement")
    for k in range(int(sys.argv[2])):
        m = Measurement()
        m.tick = k
        w.write("/qm/measurement", serialize_message(m), k * 1_000_000)
    print("written", flush=True)
    if sys.argv[3] == "hang":
        time.sleep(600)
    while True:  # keep writing until killed
        k += 1
        m = Measurement()
        m.tick = k
        w.write("/qm/measurement", serialize_message(m), k * 1_000_000)
""")


@pytest.mark.parametrize("mode", ["hang", "busy"])
def test_sigkill_mid_write_then_repair(tmp_path: Path, mode: str):
    bag = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", WRITER_SCRIPT, str(bag), "3200", mode],
                            stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert proc.stdout.readline().strip() == "written"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        proc.stdout.close()
    assert not (bag / "metadata.yaml").exists()
    with pytest.raises(BagError):
        BagReader(bag)
    report = repair(bag)
    ticks = [deserialize_tick(m.data) for m in BagReader(bag).messages()]
    assert ticks == list(range(len(ticks)))
    if mode == "hang":
        # 0.5 s of log time per chunk: 6 chunks of 500 are out, the 200 in the open chunk are lost
        assert len(ticks) == 3000
    else:
        assert len(ticks) >= 3000  # killed while writing on: at least what was out before
    assert report.message_count == len(ticks)
    assert [m[2].tick for m in rosbags_read(bag)] == ticks


def deserialize_tick(data: bytes) -> int:
    from rclpy.serialization import deserialize_message
    return deserialize_message(data, Measurement).tick


def test_repair_keeps_custom_data_of_the_stored_metadata(tmp_path: Path):
    bag = tmp_path / "run"
    write_bag(bag, 100, custom_data={"seed": "7"})
    shutil.copy(bag / "metadata.yaml", tmp_path / "before.yaml")
    (bag / "metadata.yaml").unlink()
    report = repair(bag)
    assert report.rewritten == []
    assert yaml.safe_load((bag / "metadata.yaml").read_text()) == yaml.safe_load((tmp_path / "before.yaml").read_text())


def _write_chunks(directory: Path, ticks: int, **kwargs) -> BagWriter:
    """Ten 1 kHz topics of 3 kB messages, chunked by size (1 MB: every ~35 ticks); returned open."""
    w = BagWriter(directory, chunk_wall_s=None, **kwargs)
    names = [f"/t{i}" for i in range(10)]
    for n in names:
        w.add_topic(n, "std_msgs/msg/String")
    payload = bytes(range(256)) * 12
    for k in range(ticks):
        for n in names:
            w.write(n, payload, k * 1_000_000, k * 1_000_000 + 7)
    return w


def test_packed_chunk_indexes_write_the_same_file(tmp_path: Path):
    packed = _write_chunks(tmp_path / "a" / "bag", 3000)
    plain = _write_chunks(tmp_path / "b" / "bag", 3000, pack_indexes=False)
    assert packed._chunk_indexes is not None and plain._chunk_indexes is None
    packed.close()
    plain.close()
    n = len(packed._chunk_indexes)
    assert n >= 50, "the bag should span many chunks"
    assert (tmp_path / "a" / "bag" / "bag_0.mcap").read_bytes() == (tmp_path / "b" / "bag" / "bag_0.mcap").read_bytes()
    with open(tmp_path / "a" / "bag" / "bag_0.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert len(summary.chunk_indexes) == n == summary.statistics.chunk_count


def test_packed_chunk_indexes_keep_the_writers_memory_per_chunk_small(tmp_path: Path):
    """What a long recording costs per chunk until the writer closes (issue 10's soak growth)."""
    import tracemalloc

    def per_chunk(pack: bool, name: str) -> float:
        w = _write_chunks(tmp_path / name, 100, pack_indexes=pack)
        names = list(w.topics)
        payload = bytes(3000)
        w.flush()
        tracemalloc.start()
        try:
            c0, a = w._mcap._Writer__statistics.chunk_count, tracemalloc.get_traced_memory()[0]
            for k in range(100, 12_100):
                for n in names:
                    w.write(n, payload, k * 1_000_000)
            w.flush()
            c1, b = w._mcap._Writer__statistics.chunk_count, tracemalloc.get_traced_memory()[0]
        finally:
            tracemalloc.stop()
            w.close()
        return (b - a) / (c1 - c0)

    packed, plain = per_chunk(True, "p"), per_chunk(False, "q")
    print(f"\nwriter memory per chunk: packed {packed:.0f} B, mcap's objects {plain:.0f} B")
    # ~200 B of record bytes per chunk (plus the open chunk's message index, ~20 kB spread over
    # ~340 chunks here); the library's objects took ~1.3 kB per chunk
    assert packed < 0.3 * plain
    assert packed < 400


def test_fast_messages_write_the_same_file_as_the_mcap_library(tmp_path: Path):
    """Messages out of log-time order, channels that skip chunks, empty and odd-sized payloads, chunks
    cut by size, by log-time span and by hand: the one-pass path must give the library's bytes."""
    import random

    def bag(name: str, fast: bool) -> bytes:
        rng = random.Random(7)
        w = BagWriter(tmp_path / name / "bag", chunk_wall_s=None, chunk_size=64 * 1024,
                      chunk_duration_ns=50_000_000, fast_messages=fast)
        assert (w._fast is not None) == fast
        names = [f"/t{i}" for i in range(5)]
        for n in names:
            w.add_topic(n, "std_msgs/msg/String")
        for k in range(4000):
            n = names[0] if k % 3 else rng.choice(names[1:] if k % 500 < 250 else names[1:2])
            t = k * 1_000_000 + rng.randint(-3_000_000, 3_000_000) + 5_000_000
            w.write(n, bytes(rng.randrange(256) for _ in range(rng.choice((0, 1, 7, 300)))), t,
                    None if k % 2 else t + 11)
            if k % 997 == 0:
                w.flush()
        w.close()
        return (tmp_path / name / "bag" / "bag_0.mcap").read_bytes()

    fast, plain = bag("fast", True), bag("plain", False)
    assert fast == plain
    with open(tmp_path / "fast" / "bag" / "bag_0.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 4000
        assert summary.statistics.chunk_count > 40
        assert sum(1 for _ in reader.iter_messages()) == 4000


def test_fast_messages_leave_an_unknown_writer_alone():
    class Other:
        pass
    assert _FastMessages.install(Other()) is None


def test_packing_leaves_an_unknown_writer_alone():
    class Other:
        _Writer__chunk_indices = ("not", "a", "list")
    assert _PackedRecords.install(Other()) is None
    class Used:
        _Writer__chunk_indices = [object()]
    assert _PackedRecords.install(Used()) is None
