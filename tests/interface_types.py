"""The custom interface types of quadmanip_msgs, and a filler that sets every field to random values."""
from __future__ import annotations

import inspect

import numpy as np

import quadmanip_msgs.msg as qm


def message_types() -> list[tuple[str, type]]:
    return sorted((n, c) for n, c in inspect.getmembers(qm, inspect.isclass)
                  if hasattr(c, "get_fields_and_field_types") and not n.startswith("_"))


def fill(msg, rng: np.random.Generator):
    """Set every field of `msg` (recursively) to a random value of its type; returns msg."""
    for field, typ in msg.get_fields_and_field_types().items():
        value = getattr(msg, field)
        if typ.startswith("double[") or typ.startswith("float["):
            setattr(msg, field, rng.normal(size=len(value)) * 10.0 ** rng.integers(-6, 4))
        elif typ == "double" or typ == "float":
            setattr(msg, field, float(rng.normal()))
        elif typ in ("uint32", "uint64", "uint8", "uint16"):
            bits = int(typ[4:])
            setattr(msg, field, int(rng.integers(0, 2 ** min(bits, 63))))
        elif typ in ("int32", "int64"):
            setattr(msg, field, int(rng.integers(-2 ** 31, 2 ** 31)))
        elif typ == "string":
            setattr(msg, field, "frame_" + str(int(rng.integers(0, 10 ** 6))))
        elif typ == "boolean":
            setattr(msg, field, bool(rng.integers(0, 2)))
        elif hasattr(value, "get_fields_and_field_types"):
            fill(value, rng)
            if typ == "builtin_interfaces/Time":
                value.nanosec = int(rng.integers(0, 10 ** 9))
                value.sec = int(rng.integers(0, 2 ** 31))
        else:
            raise TypeError(f"no filler for field {field} of type {typ}")
    return msg


def as_plain(msg):
    """A nested plain-Python view of a message, for equality checks."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {f: as_plain(getattr(msg, f)) for f in msg.get_fields_and_field_types()}
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    return msg
