"""The CDR writer (quadmanip_ros.cdr) against rclpy's serialize_message: for every message class of
quadmanip_msgs and of the common_interfaces packages, filled at random (empty and non-empty
sequences, non-ASCII strings, nested lists), the writer's bytes have rclpy's length, deserialise with
rclpy to an equal message, and equal rclpy's bytes everywhere except padding (zeros here, whatever was
in Fast CDR's buffer there). What the writer does not take goes to rclpy."""
from __future__ import annotations

import array
import importlib
import inspect
import random

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosidl_parser import definition as d

from quadmanip_ros import cdr

PACKAGES = ["quadmanip_msgs", "std_msgs", "geometry_msgs", "sensor_msgs", "diagnostic_msgs", "nav_msgs",
            "rosgraph_msgs", "trajectory_msgs", "visualization_msgs", "shape_msgs", "stereo_msgs",
            "builtin_interfaces", "actionlib_msgs", "unique_identifier_msgs", "lifecycle_msgs"]

_INT_RANGE = {"int8": (-128, 127), "uint8": (0, 255), "int16": (-2**15, 2**15 - 1), "uint16": (0, 2**16 - 1),
              "int32": (-2**31, 2**31 - 1), "uint32": (0, 2**32 - 1), "int64": (-2**63, 2**63 - 1),
              "uint64": (0, 2**64 - 1)}
_NP = {"int8": np.int8, "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16, "int32": np.int32,
       "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64, "float": np.float32, "double": np.float64}
_TEXT = "abcxyzäöü°µ✓ "


def _classes():
    out = []
    for pkg in PACKAGES:
        try:
            mod = importlib.import_module(f"{pkg}.msg")
        except ImportError:
            continue
        for name, cls in inspect.getmembers(mod, inspect.isclass):
            if hasattr(cls, "SLOT_TYPES") and hasattr(cls, "_fields_and_field_types"):
                out.append(cls)
    return out


def _basic(t: d.BasicType, rng: random.Random):
    n = t.typename
    if n == "boolean":
        return rng.random() < 0.5
    if n == "octet":
        return bytes([rng.randrange(256)])
    if n in _INT_RANGE:
        lo, hi = _INT_RANGE[n]
        return rng.choice([lo, hi, 0, rng.randint(lo, hi)])
    if n == "float":
        return float(np.float32(rng.uniform(-1e6, 1e6)))
    if n == "double":
        return rng.choice([rng.uniform(-1e9, 1e9), -0.0, 1e-300, float("inf")])
    raise AssertionError(n)


def _text(t, rng: random.Random) -> str:
    n = rng.randrange(0, 9)
    if isinstance(t, d.BoundedString):
        n = min(n, t.maximum_size)
    return "".join(rng.choice(_TEXT) for _ in range(n))


def _value(t, rng: random.Random, depth: int):
    if isinstance(t, d.BasicType):
        return _basic(t, rng)
    if isinstance(t, d.AbstractString):
        return _text(t, rng)
    if isinstance(t, d.NamespacedType):
        mod = importlib.import_module(".".join(t.namespaces))
        return _fill(getattr(mod, t.name)(), rng, depth + 1)
    if isinstance(t, (d.Array, d.AbstractSequence)):
        if isinstance(t, d.Array):
            n = t.size
        else:
            n = rng.choice([0, 1, 3]) if depth < 3 else 0
            if isinstance(t, d.BoundedSequence):
                n = min(n, t.maximum_size)
        vt = t.value_type
        items = [_value(vt, rng, depth) for _ in range(n)]
        if isinstance(vt, d.BasicType) and vt.typename in _NP:
            return np.array(items, dtype=_NP[vt.typename])
        return items
    raise AssertionError(t)


def _fill(msg, rng: random.Random, depth: int = 0):
    for name, t in zip(msg.get_fields_and_field_types(), type(msg).SLOT_TYPES):
        setattr(msg, name, _value(t, rng, depth))
    return msg


def _agrees_but_padding(ours: bytes, theirs: bytes) -> bool:
    """Equal but where ours is zero (padding), and ``theirs`` may be longer: ``serialize_message``
    reports rmw's estimate of the size, which counts the alignment of empty sequences and rounds a
    bounded type up to 4 bytes; its tail past the data is whatever was in the buffer. The bytes on the
    wire end where the data ends (tests/test_cdr_wire.py)."""
    return len(ours) <= len(theirs) and all(a == b or a == 0 for a, b in zip(ours, theirs))


CLASSES = _classes()


def test_the_packages_are_there():
    names = {f"{c.__module__.split('.')[0]}/{c.__name__}" for c in CLASSES}
    for want in ("quadmanip_msgs/Measurement", "quadmanip_msgs/GroundTruth", "geometry_msgs/WrenchStamped",
                 "rosgraph_msgs/Clock", "diagnostic_msgs/DiagnosticArray", "sensor_msgs/PointCloud2"):
        assert want in names
    assert len(CLASSES) > 100                            # 137 with the Jazzy wheels here


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: f"{c.__module__.split('.')[0]}.{c.__name__}")
def test_random_messages_serialise_as_rclpy_does(cls):
    rng = random.Random(hash(cls.__name__) & 0xFFFF)
    for trial in range(6):
        msg = cls() if trial == 0 else _fill(cls(), rng)
        theirs = serialize_message(msg)
        ours = cdr.fast_serialize(msg)
        if cdr.serializer(cls) is None:                  # rclpy's both times: padding may differ
            assert len(ours) == len(theirs) and deserialize_message(ours, cls) == msg
            continue
        else:
            assert _agrees_but_padding(ours, theirs), (cls.__name__, trial, ours.hex(), theirs.hex())
        assert deserialize_message(ours, cls) == msg


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: f"{c.__module__.split('.')[0]}.{c.__name__}")
def test_random_messages_deserialise_as_rclpy_does(cls):
    rng = random.Random(hash(cls.__name__) & 0xFFF0)
    for trial in range(6):
        msg = cls() if trial == 0 else _fill(cls(), rng)
        for data in (serialize_message(msg), cdr.fast_serialize(msg)):
            ours = cdr.fast_deserialize(data, cls)
            theirs = deserialize_message(data, cls)
            assert type(ours) is cls and ours == theirs == msg, (cls.__name__, trial)
            _same_kinds(ours, theirs)


def _same_kinds(a, b) -> None:
    """The slots hold the same kinds of value as rclpy's (numpy arrays of the dtype, writable;
    array.array of the typecode; lists; nested messages), recursively."""
    for slot in type(a).__slots__:
        x, y = getattr(a, slot), getattr(b, slot)
        assert type(x) is type(y), (type(a).__name__, slot, type(x), type(y))
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and x.flags.writeable
        elif isinstance(x, array.array):
            assert x.typecode == y.typecode
        elif hasattr(type(x), "_fields_and_field_types"):
            _same_kinds(x, y)
        elif isinstance(x, list):
            for u, v in zip(x, y):
                if hasattr(type(u), "_fields_and_field_types"):
                    _same_kinds(u, v)


def test_bad_data_gets_rclpys_error():
    from quadmanip_msgs.msg import Measurement
    good = cdr.fast_serialize(Measurement(tick=5))
    assert cdr.fast_deserialize(good + b"trailing", Measurement).tick == 5
    for bad in (good[:30], b"\x01\x00\x00\x00" + good[4:]):     # cut short; big-endian encapsulation
        with pytest.raises(Exception) as ours:
            cdr.fast_deserialize(bad, Measurement)
        with pytest.raises(Exception) as theirs:
            deserialize_message(bad, Measurement)
        assert type(ours.value) is type(theirs.value)


def test_the_loop_messages_have_a_writer_and_empty_classes_do_not():
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import WrenchStamped
    from quadmanip_msgs import msg as q
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Empty, String
    for cls in (q.Measurement, q.GroundTruth, q.ActuatorCommand, q.DObOutput, q.EnvironmentEstimate,
                q.JointAccelCommand, q.TaskReference, WrenchStamped, Clock, Time, String, DiagnosticArray):
        assert cdr.serializer(cls) is not None, cls
    assert cdr.serializer(Empty) is None                 # rclpy writes its dummy member
    e = cdr.fast_serialize(Empty())
    assert e[:5] == serialize_message(Empty())[:5] and deserialize_message(e, Empty) == Empty()


def test_padding_is_zero_and_the_layout_is_cdr():
    from quadmanip_msgs.msg import Measurement
    m = Measurement()
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = 3, 4000, "world"
    m.q[:] = np.arange(8) * 0.5
    m.tick = 12345
    b = cdr.fast_serialize(m)
    assert b[:4] == cdr.ENCAPSULATION
    assert b[4:12] == (3).to_bytes(4, "little") + (4000).to_bytes(4, "little")
    assert b[12:16] == (6).to_bytes(4, "little") and b[16:22] == b"world\x00"
    assert b[22:28] == bytes(6)                          # data offset 18 -> 24 for the float64 array
    assert np.frombuffer(b[28:92], "<f8").tolist() == m.q.tolist()
    assert int.from_bytes(b[92:100], "little") == 12345 and len(b) == 100


def test_a_value_the_setters_would_not_store_goes_to_rclpy():
    from quadmanip_msgs.msg import Measurement
    from sensor_msgs.msg import JointState
    m = Measurement()
    m._q = np.arange(8, dtype=np.float32)                # slot written past the setter: wrong dtype
    theirs = serialize_message(m)                         # rclpy converts what it is given
    assert cdr.fast_serialize(m) == theirs
    js = JointState(position=[1.0, 2.0])
    js._position = array.array("f", [1.0, 2.0])          # a float32 buffer for a float64 sequence
    assert cdr.fast_serialize(js) == serialize_message(js)


def test_an_equal_dtype_that_is_another_object_is_written_not_handed_to_rclpy(monkeypatch):
    import pickle

    from quadmanip_msgs.msg import TaskReference
    m = TaskReference()
    m.chi = np.arange(6.0)
    m.dchi = pickle.loads(pickle.dumps(np.ones(6)))         # dtype float64, not the singleton
    assert m.dchi.dtype is not np.dtype(np.float64) and m.dchi.dtype == np.float64
    import rclpy.serialization
    monkeypatch.setattr(rclpy.serialization, "serialize_message", lambda msg: pytest.fail("fell back"))
    assert deserialize_message(cdr.fast_serialize(m), TaskReference) == m


def test_a_non_contiguous_array_is_written_in_order():
    from quadmanip_msgs.msg import Measurement
    m = Measurement()
    m._q = np.arange(16, dtype=np.float64)[::2]
    assert _agrees_but_padding(cdr.fast_serialize(m), serialize_message(m))
    assert deserialize_message(cdr.fast_serialize(m), Measurement).q.tolist() == list(range(0, 16, 2))


def test_the_default_serializer_is_the_writer_unless_rclpy_is_asked_for(monkeypatch):
    monkeypatch.delenv(cdr.ENV, raising=False)
    assert cdr.default_serializer() is cdr.fast_serialize
    monkeypatch.setenv(cdr.ENV, "rclpy")
    assert cdr.default_serializer() is serialize_message
    monkeypatch.setenv(cdr.ENV, "fast")
    with pytest.raises(ValueError, match="QUADMANIP_CDR='fast'"):
        cdr.default_serializer()
