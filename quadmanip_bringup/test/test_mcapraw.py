"""mcapraw: the chunk-level reader and the chunk-copying writer, checked against BagReader, rosbags (types
from the embedded schemas only), the mcap reader with mcap_ros2 and repair()."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from rclpy.serialization import deserialize_message, serialize_message

from quadmanip_bringup.bagfile import BagError, BagReader, BagWriter, bag_information, read_metadata, repair
from quadmanip_bringup.cdr import FixedEncoder
from quadmanip_bringup.definitions import message_definition
from quadmanip_bringup.mcapraw import CopyUnsupported, NewTopic, copy_with, read_raw
from quadmanip_msgs.msg import ActuatorCommand, Measurement

MS = 1_000_000
ACT = "quadmanip_msgs/msg/ActuatorCommand"


def _meas(k: int) -> bytes:
    m = Measurement()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * MS, 10**9)
    m.header.frame_id = "world" if k % 3 else "w"      # two message sizes
    m.q = np.arange(8) * 0.5 + k
    m.tick = k
    return serialize_message(m)


def _act(k: int) -> bytes:
    a = ActuatorCommand()
    a.tick = k
    a.u = np.full(6, 0.25 * k)
    return serialize_message(a)


def write_source(path: Path, ticks: int = 1500, **kw) -> Path:
    with BagWriter(path, chunk_wall_s=None, custom_data={"origin": "test"}, **kw) as w:
        w.add_topic("/m", "quadmanip_msgs/msg/Measurement")
        w.add_topic("/a", ACT)
        for k in range(ticks):
            w.write("/m", _meas(k), k * MS)
            if k % 2 == 0:
                w.write("/a", _act(k), k * MS)
    return path


def added(ticks: int = 1500) -> NewTopic:
    enc = FixedEncoder(ACT, message_definition(ACT).text, {"header.frame_id": "world"})
    k = np.arange(ticks)
    rows = enc.encode(ticks, {"header.stamp": k * MS, "tick": k, "u": np.outer(k, np.ones(6)) * -1.0,
                              "status": k % 2})
    return NewTopic("/new", message_definition(ACT), k * MS, rows)


def test_read_raw_of_chunked_and_unchunked_files(tmp_path):
    src = write_source(tmp_path / "src")
    r = BagReader(src)
    raw = read_raw(r, ["/m", "/a"])
    for t in ("/m", "/a"):
        assert [(int(raw[t].log_time_ns[i]), raw[t].message(i)) for i in range(len(raw[t]))] == \
            [(log, data) for _, log, data in r.messages([t])]
    assert raw["/m"].rows.shape[1] == max(len(_meas(1)), len(_meas(0)))
    # an MCAP file without chunks (the linear path)
    from mcap.writer import Writer
    flat = tmp_path / "flat"
    flat.mkdir()
    with open(flat / "flat_0.mcap", "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start(profile="ros2", library="test")
        d = message_definition("quadmanip_msgs/msg/Measurement")
        sid = w.register_schema(d.type_name, "ros2msg", d.text.encode())
        cid = w.register_channel("/m", "cdr", sid)
        written = [_meas(k) for k in range(20)]     # rclpy's padding bytes differ from call to call
        for k in range(20):
            w.add_message(cid, k * MS, written[k], k * MS)
        w.finish()
    (flat / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": {
        **bag_information([], []), "relative_file_paths": ["flat_0.mcap"], "message_count": 20,
        "topics_with_message_count": [{"topic_metadata": {"name": "/m", "type": d.type_name}, "message_count": 20}]}}))
    fr = read_raw(BagReader(flat), ["/m"])["/m"]
    assert [fr.message(i) for i in range(20)] == written


def test_read_raw_of_a_corrupt_chunk_names_the_file(tmp_path):
    src = write_source(tmp_path / "src")
    mcap = next(src.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError, match=f"{mcap.name} is corrupt"):
        read_raw(BagReader(src), ["/m", "/a"])
    with pytest.raises(BagError, match=f"{mcap.name} is corrupt"):
        copy_with(BagReader(src), tmp_path / "out", [added()])
    assert not (tmp_path / "out").exists()          # nothing left behind


def test_copy_keeps_every_source_message_and_adds_the_new_topic(tmp_path):
    src = write_source(tmp_path / "src")
    out = tmp_path / "out"
    new = added()
    info = copy_with(BagReader(src), out, [new], {"replay": "yes"})
    a, b = BagReader(src), BagReader(out)
    for t in ("/m", "/a"):
        assert [(log, d) for _, log, d in a.messages([t])] == [(log, d) for _, log, d in b.messages([t])]
        assert b.topics[t].type_name == a.topics[t].type_name and b.topics[t].qos_yaml == a.topics[t].qos_yaml
    got = [(log, d) for _, log, d in b.messages(["/new"])]
    assert got == [(int(new.log_time_ns[i]), new.data[i].tobytes()) for i in range(len(got))] and len(got) == 1500
    assert deserialize_message(got[7][1], ActuatorCommand).u[0] == -7.0
    # file order: each new message right after the source chunk that spans its log time
    order = [t for t, _, _ in b.messages()]
    assert order.index("/new") < order.index("/m", 1000)
    assert info["message_count"] == 1500 + 750 + 1500 == b.message_count
    assert b.metadata["custom_data"] == {"replay": "yes"}
    assert b.topics["/new"].type_hash == message_definition(ACT).type_hash
    # repair() reads the file linearly to its footer and finds the same
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    report = repair(copy)
    assert not report.rewritten and report.topic_counts == {"/m": 1500, "/a": 750, "/new": 1500}
    assert read_metadata(copy)["topics_with_message_count"] == read_metadata(out)["topics_with_message_count"]


def test_copy_is_read_by_rosbags_and_mcap_ros2(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    out = tmp_path / "out"
    copy_with(BagReader(write_source(tmp_path / "src")), out, [added()])
    store = get_typestore(Stores.EMPTY)
    with Reader(out) as reader:
        types = {}
        for conn in reader.connections:
            types.update(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        store.register(types)
        logs, counts = [], {}
        for conn, log, raw in reader.messages():
            logs.append(log)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == "/new":
                assert msg.tick * MS == log and msg.u[0] == -float(msg.tick)
    assert logs == sorted(logs) and counts == {"/m": 1500, "/a": 750, "/new": 1500}
    with open(next(out.glob("*.mcap")), "rb") as f:
        n = sum(1 for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/new"]))
    assert n == 1500


def test_copy_refuses_what_it_cannot_copy(tmp_path):
    src = write_source(tmp_path / "src", ticks=50)
    clash = added(50)
    clash.name = "/a"
    with pytest.raises(CopyUnsupported, match="already has"):
        copy_with(BagReader(src), tmp_path / "o1", [clash])
    with pytest.raises(BagError, match="not empty"):
        (tmp_path / "o2").mkdir()
        (tmp_path / "o2" / "x").write_text("x")
        copy_with(BagReader(src), tmp_path / "o2", [added(50)])
    assert not (tmp_path / "o1").exists()
