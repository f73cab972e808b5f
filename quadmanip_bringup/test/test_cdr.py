"""Columnar CDR (quadmanip_bringup.cdr) against the reference (de)serialisers: rclpy for the project's
messages (bags of the in-process engine and the synthetic run), rosbags for a definition with every
kind of field the decoder takes; the chunk-level reader against BagReader."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from quadmanip_bringup import bagdata as bd
from quadmanip_bringup.bagfile import BagReader, BagWriter
from quadmanip_bringup.cdr import CdrError, CdrUnsupported, ColumnDecoder, FixedEncoder
from quadmanip_bringup.definitions import message_definition
from quadmanip_bringup.engine import Engine
from quadmanip_bringup.mcapraw import read_raw
from quadmanip_bringup.scenario import load


def _bits(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    return a.view(np.uint8) if a.dtype.kind == "f" else a


def assert_same_topic(a: bd.TopicData, b: bd.TopicData) -> None:
    assert sorted(a.fields) == sorted(b.fields), a.name
    for name in a.fields:
        x, y = a.fields[name], b.fields[name]
        assert x.dtype == y.dtype and x.shape == y.shape, (a.name, name, x.dtype, y.dtype, x.shape, y.shape)
        np.testing.assert_array_equal(_bits(x), _bits(y), err_msg=f"{a.name} {name}")
    for attr in ("tick", "t", "log_time_ns"):
        np.testing.assert_array_equal(_bits(getattr(a, attr)), _bits(getattr(b, attr)), err_msg=f"{a.name} {attr}")
    assert a.tick_from_stamp == b.tick_from_stamp
    if a.stamp_ns is not None or b.stamp_ns is not None:
        np.testing.assert_array_equal(a.stamp_ns, b.stamp_ns)


@pytest.fixture(scope="module")
def engine_bag(tmp_path_factory) -> Path:
    bag = tmp_path_factory.mktemp("cdr") / "engine"
    scenario = load("paper", ["duration=0.3"])
    with BagWriter(bag) as writer:
        Engine(scenario, writer).run()
    scenario.write(bag)
    return bag


def test_columnar_load_equals_rclpy_on_every_engine_topic(engine_bag):
    slow = bd.load_run(engine_bag, keep_messages=())
    fast = bd.load_run(engine_bag, keep_messages=(), columnar=True)
    assert set(fast.topics) == set(slow.topics) and len(fast.topics) >= 10
    for name, td in slow.topics.items():
        assert td.decoder == "rclpy" and fast[name].decoder == "cdr", name
        assert_same_topic(td, fast[name])


def test_columnar_load_on_the_synthetic_run(synthetic_bag, synth):
    slow = bd.load_run(synthetic_bag)
    fast = bd.load_run(synthetic_bag, columnar=True)
    for name, td in slow.topics.items():
        assert_same_topic(td, fast[name])
    # DiagnosticArray has sequences: decoded message by message, messages kept as asked
    assert fast[synth.T_DIAG].decoder == "rclpy" and len(fast[synth.T_DIAG].messages) == 5
    assert fast[synth.T_GT].decoder == "cdr"
    assert np.isnan(fast[synth.T_GT]["chi_e_ref"]).all()


def test_read_raw_equals_bag_reader(engine_bag):
    reader = BagReader(engine_bag)
    topics = list(reader.topics)
    raw = read_raw(reader, topics)
    for t in topics:
        ref = [(log, data) for _, log, data in reader.messages([t])]
        assert len(raw[t]) == len(ref) > 0
        assert [(int(raw[t].log_time_ns[i]), raw[t].message(i)) for i in range(len(ref))] == ref


# ------------------------------------------------------------------ the decoder on every field kind

DEFINITION = """\
# a comment
std_msgs/Header header
bool flag
byte b
char c
int8 i8
uint8 u8
int16 i16
uint16 u16
int32 i32
uint32 u32
int64 i64
uint64 u64
float32 f32
float64 f64
string name
int32 CONSTANT=7
string<=10 bounded
float32[3] f32a
int16[2] i16a
uint32[2] u32a
bool[2] flags
Inner inner
Inner[2] inners
builtin_interfaces/Duration span
float64 last
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: builtin_interfaces/Duration
int32 sec
uint32 nanosec
================================================================================
MSG: test_msgs/Inner
uint8 small
float64 value
string label
"""


def _rosbags_store():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    store = get_typestore(Stores.EMPTY)
    types = {}
    for i, part in enumerate(DEFINITION.split("=" * 80 + "\nMSG: ")):
        if i == 0:
            types.update(get_types_from_msg(part, "test_msgs/msg/Everything"))
        else:
            name, text = part.split("\n", 1)
            types.update(get_types_from_msg(text, name.replace("/", "/msg/")))
    store.register(types)
    return store


def _messages(store, n: int) -> list:
    T = store.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Duration, Inner = T["builtin_interfaces/msg/Duration"], T["test_msgs/msg/Inner"]
    out = []
    rng = np.random.default_rng(3)
    for k in range(n):
        out.append(T["test_msgs/msg/Everything"](
            header=Header(stamp=Time(sec=k, nanosec=1000 * k), frame_id="w" * (k % 5)),
            flag=bool(k % 2), b=k % 256, c=65, i8=-k % 100, u8=k % 250, i16=-300 * k, u16=7 * k, i32=-70000 * k,
            u32=4_000_000_000 - k, i64=-(2**40) * k, u64=2**63 + k, f32=float(np.float32(0.1 * k)),
            f64=rng.normal(), name="x" * (k % 7), bounded="b" * (k % 3),
            f32a=np.array([k, -k, 0.5], np.float32), i16a=np.array([k, -k], np.int16),
            u32a=np.array([k, 2 * k], np.uint32), flags=np.array([k % 2 == 0, True]),
            inner=Inner(small=3, value=1.5 * k, label="i" * (k % 4)),
            inners=[Inner(small=1, value=2.0, label="ab"), Inner(small=2, value=-k, label="")],
            span=Duration(sec=-1, nanosec=5), last=float(k) / 3.0))
    return out


def test_decoder_equals_rosbags_on_every_field_kind():
    store = _rosbags_store()
    msgs = _messages(store, 37)
    raws = [bytes(store.serialize_cdr(m, "test_msgs/msg/Everything")) for m in msgs]
    width = max(len(r) for r in raws)
    assert len({len(r) for r in raws}) > 1          # strings of several lengths: positions differ per message
    rows = np.zeros((len(raws), width), np.uint8)
    for i, r in enumerate(raws):
        rows[i, :len(r)] = np.frombuffer(r, np.uint8)
    cols = ColumnDecoder("test_msgs/msg/Everything", DEFINITION).decode(rows, np.array([len(r) for r in raws]))
    assert "b" not in cols and "c" not in cols and "name" not in cols and "inners" not in cols
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs]
    np.testing.assert_array_equal(cols["header.stamp"], stamps)
    np.testing.assert_array_equal(cols["span"], [-10**9 + 5] * len(msgs))
    for name in ("flag", "i8", "u8", "i16", "u16", "i32", "u32", "i64", "f32", "f64", "last"):
        want = np.asarray([getattr(m, name) for m in msgs])
        got = cols[name]
        assert got.dtype == (np.bool_ if name == "flag" else np.float64 if name.startswith(("f", "l")) else np.int64)
        np.testing.assert_array_equal(got, want.astype(got.dtype), err_msg=name)
    np.testing.assert_array_equal(cols["u64"], np.asarray([m.u64 for m in msgs], np.uint64).astype(np.int64))
    for name, dtype in (("f32a", np.float32), ("i16a", np.int16), ("u32a", np.int64), ("flags", np.bool_)):
        assert cols[name].dtype == dtype and cols[name].shape == (len(msgs), len(getattr(msgs[0], name)))
        np.testing.assert_array_equal(cols[name], np.stack([getattr(m, name) for m in msgs]).astype(dtype))
    np.testing.assert_array_equal(cols["inner.value"], [m.inner.value for m in msgs])
    np.testing.assert_array_equal(cols["inner.small"], [3] * len(msgs))


def test_decoder_refuses_what_it_cannot_read():
    text = message_definition("quadmanip_msgs/msg/Measurement").text
    dec = ColumnDecoder("quadmanip_msgs/msg/Measurement", text)
    raw = np.frombuffer(serialize_message(_measurement(3)), np.uint8)
    rows = np.tile(raw, (4, 1))
    lengths = np.full(4, raw.size)
    lengths[2] = raw.size - 9                      # message 2 cut off in its tick
    with pytest.raises(CdrError, match="message 2 .* is cut off"):
        dec.decode(rows, lengths)
    big = rows.copy()
    big[:, 1] = 0                                  # big-endian encapsulation
    with pytest.raises(CdrUnsupported):
        dec.decode(big, np.full(4, raw.size))
    diag = message_definition("diagnostic_msgs/msg/DiagnosticArray").text
    with pytest.raises(CdrUnsupported, match="sequence"):
        ColumnDecoder("diagnostic_msgs/msg/DiagnosticArray", diag)
    with pytest.raises(CdrError, match="does not define"):
        ColumnDecoder("a/msg/B", "a/C c\n")


def _measurement(k: int):
    from quadmanip_msgs.msg import Measurement
    m = Measurement()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(k * 1_000_000, 10**9)
    m.header.frame_id = "world"
    m.q = np.arange(8) * 0.1 + k
    m.tick = k
    return m


# ----------------------------------------------------------------------------------- the encoder

def _filled(type_name: str, k: int):
    from quadmanip_ros.topics import msg_class
    msg = msg_class(type_name)()
    rng = np.random.default_rng(k)
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(1_700_000_000_123_456_789 + k, 10**9)
    msg.header.frame_id = "world"
    cols = {"header.stamp": 1_700_000_000_123_456_789 + k}
    for name, typ in msg.get_fields_and_field_types().items():
        if name == "header":
            continue
        value = getattr(msg, name)
        if typ.startswith("double["):
            v = rng.normal(size=len(value))
            setattr(msg, name, v)
            cols[name] = v
        elif typ == "double":
            setattr(msg, name, float(rng.normal()))
            cols[name] = getattr(msg, name)
        elif typ in ("uint32", "uint64"):
            setattr(msg, name, k * 7 + 1)
            cols[name] = k * 7 + 1
        elif typ == "geometry_msgs/Wrench":
            for part in ("force", "torque"):
                for ax in "xyz":
                    v = float(rng.normal())
                    setattr(getattr(msg.wrench, part), ax, v)
                    cols[f"wrench.{part}.{ax}"] = v
    return msg, cols


@pytest.mark.parametrize("type_name", ["quadmanip_msgs/msg/EnvironmentEstimate", "quadmanip_msgs/msg/DObOutput",
                                       "quadmanip_msgs/msg/ActuatorCommand", "quadmanip_msgs/msg/Measurement",
                                       "quadmanip_msgs/msg/GroundTruth", "geometry_msgs/msg/WrenchStamped"])
def test_encoder_matches_rclpy(type_name):
    enc = FixedEncoder(type_name, message_definition(type_name).text, {"header.frame_id": "world"})
    msgs, cols = zip(*(_filled(type_name, k) for k in range(5)))
    columns = {c: np.asarray([col[c] for col in cols]) for c in cols[0]}
    rows = enc.encode(5, columns)
    mask = enc.field_mask()
    cls = type(msgs[0])
    for k, msg in enumerate(msgs):
        ref = np.frombuffer(serialize_message(msg), np.uint8)
        assert ref.size == enc.size
        np.testing.assert_array_equal(rows[k][mask], ref[mask])      # padding: rclpy leaves it uninitialised
        back = deserialize_message(rows[k].tobytes(), cls)
        assert back == msg
    assert not (rows[:, ~mask]).any()


def test_encoder_refuses_unknown_fields():
    text = message_definition("quadmanip_msgs/msg/ActuatorCommand").text
    with pytest.raises(CdrError, match="no string field"):
        FixedEncoder("quadmanip_msgs/msg/ActuatorCommand", text, {"frame": "x"})
    enc = FixedEncoder("quadmanip_msgs/msg/ActuatorCommand", text, {"header.frame_id": "world"})
    with pytest.raises(CdrError, match="no numeric field"):
        enc.encode(1, {"nope": [1]})


def test_a_message_that_does_not_decode_is_named_either_way(tmp_path):
    bag = tmp_path / "bad"
    with BagWriter(bag) as w:
        w.add_topic("/quadmanip/sim/measurement", "quadmanip_msgs/msg/Measurement")
        for k in range(6):
            raw = serialize_message(_measurement(k))
            w.write("/quadmanip/sim/measurement", raw[:30] if k == 3 else raw, k * 1_000_000)
    for columnar in (False, True):
        with pytest.raises(bd.BagError, match="message 3 on /quadmanip/sim/measurement cannot be decoded"):
            bd.load_run(bag, columnar=columnar)


def test_replay_imports_no_rclpy(engine_bag, tmp_path):
    import subprocess
    import sys
    code = ("import sys\nfrom quadmanip_bringup.replay import replay\n"
            f"c = replay({str(engine_bag)!r}, [], {str(tmp_path / 'out')!r})\n"
            "assert c['identical'] and c['dob']['identical'], c\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosidl_parser'))\n"
            "assert not bad, bad\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
