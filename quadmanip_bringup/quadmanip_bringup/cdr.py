"""Columnar CDR: decode and encode many ROS 2 messages of one type at once with numpy. No rclpy.

The layout of a type comes from its ``ros2msg`` definition text (the MCAP schema of a bag, or
:func:`.definitions.message_definition`), so a bag is read with the types it was written with. The wire
format is plain CDR little endian (XCDR1, encapsulation ``00 01``, what rmw_fastrtps writes in Jazzy):
a 4-byte encapsulation header, then every field in order, each primitive aligned to its size (8 at
most) relative to the end of the header; a string is a uint32 length (NUL included) and its bytes;
nested messages add no alignment of their own.

:class:`ColumnDecoder` turns N messages (the rows of a uint8 array) into the columns ``bagdata`` makes
from decoded messages: every numeric leaf as one array (scalars ``(N,)``, fixed arrays ``(N, k)``,
nested fields by dotted name), ``sec``/``nanosec`` pairs (``builtin_interfaces/Time``, ``Duration``) as
int64 nanoseconds, integer scalars and unsigned arrays as int64, float scalars as float64, signed and
float arrays in their own dtype (as rclpy returns them); strings, ``byte`` and ``char`` leave no
column. Types with a sequence (``T[]``, ``T[<=N]``) or a ``wstring`` are not supported
(:class:`CdrUnsupported`): the caller decodes those message by message.

:class:`FixedEncoder` writes N messages of a type whose strings are given constants (e.g.
``header.frame_id = "world"``) into one ``(N, size)`` uint8 array; padding bytes are zero (rclpy
leaves them uninitialised, so only the field bytes are comparable).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Mapping

import numpy as np

__all__ = ["CdrError", "CdrUnsupported", "ColumnDecoder", "Field", "FixedEncoder", "MessageType",
           "parse_definition"]

SEPARATOR_LINE = re.compile(r"^={3,}\s*$")
_PRIMITIVES: dict[str, str] = {       # ros2msg type -> numpy little-endian dtype
    "bool": "u1", "byte": "u1", "char": "u1", "uint8": "u1", "int8": "i1", "uint16": "<u2",
    "int16": "<i2", "uint32": "<u4", "int32": "<i4", "uint64": "<u8", "int64": "<i8",
    "float32": "<f4", "float64": "<f8",
}
_NO_COLUMN = ("byte", "char")           # rclpy returns bytes / str for these: not numeric
_CONSTANT = re.compile(r"^[A-Za-z][A-Za-z0-9_]*\s*=")
_TYPE = re.compile(r"^([A-Za-z][A-Za-z0-9_/]*)(<=\d+)?(\[(<=)?(\d*)\])?$")
CDR_LE = (0, 1)


class CdrError(ValueError):
    """Bytes that do not decode as the type (cut off, wrong lengths) or a definition that cannot be read."""


class CdrUnsupported(CdrError):
    """A type or encoding the columnar codec does not handle (sequences, wstring, big endian, ...)."""


@dataclass(frozen=True)
class Field:
    name: str
    base: str                  # primitive name, 'string', or 'pkg/Type'
    array: int | None = None   # fixed array length, None for a single value
    sequence: bool = False     # T[] or T[<=N]


@dataclass(frozen=True)
class MessageType:
    name: str                                   # pkg/Type
    fields: tuple[Field, ...]
    types: Mapping[str, "MessageType"]          # every type of the definition, by pkg/Type

    def nested(self, f: Field) -> "MessageType":
        try:
            return self.types[f.base]
        except KeyError:
            raise CdrError(f"definition of {self.name}: field {f.name} has type {f.base}, which the "
                           "definition text does not define") from None


# ------------------------------------------------------------------------------------- parsing


def _short(type_name: str) -> str:
    parts = type_name.strip().split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return f"{parts[0]}/{parts[2]}"
    if len(parts) == 2:
        return f"{parts[0]}/{parts[1]}"
    raise CdrError(f"message type name {type_name!r} is not of the form pkg/msg/Type")


def _parse_fields(text: str, package: str, where: str) -> tuple[Field, ...]:
    fields = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split(None, 1)
        if len(parts) < 2:
            raise CdrError(f"definition of {where}, line {lineno}: cannot parse {raw!r}")
        token, rest = parts
        if _CONSTANT.match(rest):
            continue
        m = _TYPE.match(token)
        if not m:
            raise CdrError(f"definition of {where}, line {lineno}: cannot parse field type {token!r}")
        base, _bound, arr, _le, size = m.groups()
        name = rest.split()[0]
        if base not in _PRIMITIVES and base not in ("string", "wstring"):
            if "/" in base:
                base = _short(base)
            elif base == "Header":
                base = "std_msgs/Header"
            else:
                base = f"{package}/{base}"
        sequence = arr is not None and (size == "" or _le is not None)
        fields.append(Field(name, base, int(size) if arr is not None and not sequence else None, sequence))
    return tuple(fields)


def parse_definition(type_name: str, text: str) -> MessageType:
    """The type ``type_name`` (``pkg/msg/Type``) from a full ``ros2msg`` definition text."""
    root = _short(type_name)
    sections: list[tuple[str, list[str]]] = [(root, [])]
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if SEPARATOR_LINE.match(line) and i + 1 < len(lines) and lines[i + 1].startswith("MSG:"):
            sections.append((_short(lines[i + 1][4:].strip()), []))
            i += 2
            continue
        sections[-1][1].append(line)
        i += 1
    types: dict[str, MessageType] = {}
    for name, body in sections:
        if name in types:
            continue
        types[name] = MessageType(name, _parse_fields("\n".join(body), name.split("/")[0], name), types)
    return types[root]


# ---------------------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class _Op:
    kind: str                 # 'prim' | 'string' | 'time'
    column: str | None        # None: read (for the position) but no column
    dtype: str = ""           # numpy dtype of one element ('prim'); 'time': sec dtype
    count: int = 1            # elements ('prim')
    array: bool = False       # a fixed array (column (N, count))
    base: str = ""            # ros2msg primitive name
    dtype2: str = ""          # 'time': nanosec dtype


def _is_time(t: MessageType) -> bool:
    return (len(t.fields) == 2 and [f.name for f in t.fields] == ["sec", "nanosec"]
            and all(f.base in _PRIMITIVES and f.array is None and not f.sequence for f in t.fields))


def _ops(t: MessageType, prefix: str, column: bool, depth: int = 0) -> list[_Op]:
    if depth > 64:
        raise CdrUnsupported(f"{t.name}: nesting deeper than 64 levels")
    if not t.fields:
        raise CdrUnsupported(f"{t.name} has no fields")
    out: list[_Op] = []
    for f in t.fields:
        path = f"{prefix}{f.name}"
        if f.sequence:
            raise CdrUnsupported(f"{t.name}.{f.name} is a sequence")
        if f.base == "wstring":
            raise CdrUnsupported(f"{t.name}.{f.name} is a wstring")
        reps = f.array if f.array is not None else 1
        if f.base == "string":
            out += [_Op("string", None)] * reps
        elif f.base in _PRIMITIVES:
            keep = column and f.base not in _NO_COLUMN
            out.append(_Op("prim", path if keep else None, _PRIMITIVES[f.base], reps, f.array is not None, f.base))
        else:
            sub = t.nested(f)
            if f.array is not None:            # arrays of messages: no columns (as bagdata's decoder)
                for _ in range(reps):
                    out += _ops(sub, "", False, depth + 1)
            elif _is_time(sub):
                out.append(_Op("time", path if column else None, _PRIMITIVES[sub.fields[0].base],
                               dtype2=_PRIMITIVES[sub.fields[1].base]))
            else:
                out += _ops(sub, path + ".", column, depth + 1)
    return out


def _align(pos, size: int):
    a = min(size, 8)
    return (pos + (a - 1)) & ~(a - 1)


# ---------------------------------------------------------------------------------------- decode


class ColumnDecoder:
    """Decode the rows of an ``(N, L)`` uint8 array (message i = ``rows[i, :lengths[i]]``) into columns."""

    def __init__(self, type_name: str, text: str):
        self.type_name = type_name
        self.type = parse_definition(type_name, text)
        self._ops = _ops(self.type, "", True)

    def decode(self, rows: np.ndarray, lengths: np.ndarray) -> dict[str, np.ndarray]:
        rows = np.asarray(rows, dtype=np.uint8)
        n = rows.shape[0]
        lengths = np.asarray(lengths, dtype=np.int64)
        if n == 0:
            raise CdrError(f"{self.type_name}: no messages to decode")
        if (lengths < 4).any():
            i = int(np.argmax(lengths < 4))
            raise CdrError(f"message {i} ({self.type_name}) is {int(lengths[i])} bytes: no CDR header")
        if not ((rows[:, 0] == CDR_LE[0]) & (rows[:, 1] == CDR_LE[1])).all():
            raise CdrUnsupported(f"{self.type_name}: an encapsulation other than CDR little endian")
        body = lengths - 4
        pos: int | np.ndarray = 0
        out: dict[str, np.ndarray] = {}

        def take(p, nbytes: int, dtype: str, count: int) -> np.ndarray:
            bad = p + nbytes > body
            if bad.any():
                i = int(np.argmax(bad))
                raise CdrError(f"message {i} ({self.type_name}, {int(lengths[i])} bytes) is cut off")
            if isinstance(p, np.ndarray):
                idx = (p + 4)[:, None] + np.arange(nbytes)
                block = np.take_along_axis(rows, idx, axis=1)
            else:
                block = rows[:, 4 + p:4 + p + nbytes]
            return np.ascontiguousarray(block).view(dtype).reshape(n, count)

        for op in self._ops:
            if op.kind == "prim":
                size = np.dtype(op.dtype).itemsize
                pos = _align(pos, size)
                if op.column is not None:
                    v = take(pos, size * op.count, op.dtype, op.count)
                    out[op.column] = _column(v, op)
                else:
                    take(pos, size * op.count, "u1", size * op.count)   # bounds check only
                pos = pos + size * op.count
            elif op.kind == "time":
                s1, s2 = np.dtype(op.dtype).itemsize, np.dtype(op.dtype2).itemsize
                pos = _align(pos, s1)
                sec = take(pos, s1, op.dtype, 1)[:, 0].astype(np.int64)
                pos = _align(pos + s1, s2)
                nsec = take(pos, s2, op.dtype2, 1)[:, 0].astype(np.int64)
                pos = pos + s2
                if op.column is not None:
                    out[op.column] = sec * 1_000_000_000 + nsec
            else:   # string: uint32 length (NUL included), bytes
                pos = _align(pos, 4)
                strlen = take(pos, 4, "<u4", 1)[:, 0].astype(np.int64)
                pos = pos + 4 + strlen
                if isinstance(pos, np.ndarray) and (pos == pos[0]).all():
                    pos = int(pos[0])
        return out


def _column(v: np.ndarray, op: _Op) -> np.ndarray:
    """As bagdata's decoder makes them from rclpy messages: Python ints/floats for scalars, numpy
    arrays of the field's dtype for fixed arrays (unsigned -> int64), lists for bool arrays."""
    if op.base == "bool":
        v = v != 0
        return v if op.array else v[:, 0]
    if not op.array:
        v = v[:, 0]
        return v.astype(np.float64) if v.dtype.kind == "f" else v.astype(np.int64)
    if v.dtype.kind == "u":
        return v.astype(np.int64)
    return v.astype(v.dtype.newbyteorder("="), copy=True)


# ---------------------------------------------------------------------------------------- encode


class FixedEncoder:
    """N messages of a type with constant strings -> ``(N, size)`` uint8 CDR (little endian).

    ``strings``: value of every string field by dotted path (default ""). ``encode`` takes a column
    per numeric leaf named as :class:`ColumnDecoder` names them (Time leaves as int64 nanoseconds);
    a missing column is written as zeros."""

    def __init__(self, type_name: str, text: str, strings: Mapping[str, str] | None = None):
        self.type_name = type_name
        self.type = parse_definition(type_name, text)
        strings = dict(strings or {})
        self._fields: list[tuple[str, int, str, int, str]] = []   # (column, offset, dtype, count, kind)
        self._const: list[tuple[int, bytes]] = [(0, bytes(CDR_LE) + b"\x00\x00")]
        self._string_paths: set[str] = set()
        pos = self._layout(self.type, "", strings, 0)
        self.size = 4 + pos
        if unknown := set(strings) - self._string_paths:
            raise CdrError(f"{type_name} has no string field {sorted(unknown)}")
        template = np.zeros(self.size, np.uint8)
        for off, data in self._const:
            template[off:off + len(data)] = np.frombuffer(data, np.uint8)
        self._template = template

    def _layout(self, t: MessageType, prefix: str, strings: Mapping[str, str], pos: int) -> int:
        if not t.fields:
            raise CdrUnsupported(f"{t.name} has no fields")
        for f in t.fields:
            path = f"{prefix}{f.name}"
            if f.sequence or f.base == "wstring" or f.array is not None and f.base not in _PRIMITIVES:
                raise CdrUnsupported(f"{t.name}.{f.name}: the fixed encoder writes primitives, fixed "
                                     "arrays of primitives, strings and nested messages only")
            if f.base == "string":
                if f.array is not None:
                    raise CdrUnsupported(f"{t.name}.{f.name}: string arrays")
                self._string_paths.add(path)
                data = strings.get(path, "").encode() + b"\x00"
                pos = _align(pos, 4)
                self._const.append((4 + pos, len(data).to_bytes(4, "little") + data))
                pos += 4 + len(data)
            elif f.base in _PRIMITIVES:
                dt = _PRIMITIVES[f.base]
                size = np.dtype(dt).itemsize
                pos = _align(pos, size)
                self._fields.append((path, 4 + pos, dt, f.array or 1, "prim"))
                pos += size * (f.array or 1)
            else:
                sub = t.nested(f)
                if _is_time(sub):
                    s1 = np.dtype(_PRIMITIVES[sub.fields[0].base]).itemsize
                    pos = _align(pos, s1)
                    self._fields.append((path, 4 + pos, _PRIMITIVES[sub.fields[0].base], 1, "sec"))
                    pos += s1
                    s2 = np.dtype(_PRIMITIVES[sub.fields[1].base]).itemsize
                    pos = _align(pos, s2)
                    self._fields.append((path, 4 + pos, _PRIMITIVES[sub.fields[1].base], 1, "nanosec"))
                    pos += s2
                else:
                    pos = self._layout(sub, path + ".", strings, pos)
        return pos

    @property
    def columns(self) -> list[str]:
        return list(dict.fromkeys(c for c, *_ in self._fields))

    def field_mask(self) -> np.ndarray:
        """(size,) bool: True on the bytes that carry a value (header, strings, fields), False on padding."""
        mask = np.zeros(self.size, bool)
        for off, data in self._const:
            mask[off:off + len(data)] = True
        for _, off, dt, count, _ in self._fields:
            mask[off:off + np.dtype(dt).itemsize * count] = True
        return mask

    def encode(self, n: int, columns: Mapping[str, np.ndarray | float | int]) -> np.ndarray:
        unknown = set(columns) - set(self.columns)
        if unknown:
            raise CdrError(f"{self.type_name} has no numeric field {sorted(unknown)}")
        out = np.tile(self._template, (n, 1))
        for name, off, dt, count, kind in self._fields:
            if name not in columns:
                continue
            v = np.asarray(columns[name])
            if kind == "sec":
                v = np.floor_divide(v.astype(np.int64), 1_000_000_000)
            elif kind == "nanosec":
                v = np.mod(v.astype(np.int64), 1_000_000_000)
            v = np.broadcast_to(v.reshape(v.shape[0], -1) if v.ndim else v, (n, count))
            size = np.dtype(dt).itemsize
            out[:, off:off + size * count] = np.ascontiguousarray(v, dtype=dt).view(np.uint8).reshape(n, size * count)
        return out
