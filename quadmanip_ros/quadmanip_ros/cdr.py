"""A CDR writer for rosidl-generated Python messages: the bytes ``rclpy.serialization.serialize_message``
gives (what rmw_fastrtps puts on the wire and what a rosbag2 MCAP bag stores: XCDR1, little endian,
encapsulation ``00 01 00 00``), written in Python from the message's slots, without the conversion to
a C message that ``serialize_message`` does first.

Why: every recorded message is serialised once per publish (the record tap, ``quadmanip_ros.tap``;
the in-process engine's bag). In the lockstep loop that conversion cost ~11 µs a message
(docs/performance.md, "Session 13"), ~10 messages a tick.

``serializer(cls)`` generates, once per message class, a function ``msg -> bytes`` from the class's
``SLOT_TYPES`` (rosidl_parser definitions). Consecutive primitives whose alignment is known when the
function is generated are packed by one ``struct.pack``; fixed numeric arrays (numpy arrays in rclpy)
are appended as their buffers; strings and sequences make the alignment of what follows known only at
run time, and the padding is computed there. Padding bytes are zeros (Fast CDR leaves them as they
were in its buffer: the one difference from ``serialize_message``'s output).

``quadmanip_bringup.cdr`` has the columnar counterpart for bags (many messages of one type at once,
from numpy columns and the ``.msg`` text: replay, export); this one writes one message object as it is
published, in the node processes, which do not import the bringup package.

What it does not write itself, and leaves to ``serialize_message`` (``fast_serialize`` falls back for
the whole message): wide strings, ``long double``, classes without fields (their dummy member), and any
value that is not what the class's setters store (a numpy array of another dtype or size, an
``array.array`` of another typecode): the generated function raises ``_Fallback`` and rclpy serialises
that message, with its own checks and errors. A big-endian host uses rclpy for everything.
"""
from __future__ import annotations

import array
import struct
import sys
from typing import Any, Callable

import numpy as np
from rosidl_parser import definition as d

#: CDR primitive -> (struct code, size = alignment [bytes], numpy dtype, array.array typecode)
_PRIMS: dict[str, tuple[str, int, Any, str | None]] = {
    "boolean": ("?", 1, np.dtype(np.bool_), None),
    "octet": ("c", 1, None, None),          # rclpy: bytes of length 1 (a ``byte`` field)
    "uint8": ("B", 1, np.dtype(np.uint8), "B"),
    "int8": ("b", 1, np.dtype(np.int8), "b"),
    "int16": ("h", 2, np.dtype(np.int16), "h"),
    "uint16": ("H", 2, np.dtype(np.uint16), "H"),
    "int32": ("i", 4, np.dtype(np.int32), "i"),
    "uint32": ("I", 4, np.dtype(np.uint32), "I"),
    "int64": ("q", 8, np.dtype(np.int64), "q"),
    "uint64": ("Q", 8, np.dtype(np.uint64), "Q"),
    "float": ("f", 4, np.dtype(np.float32), "f"),
    "double": ("d", 8, np.dtype(np.float64), "d"),
}
ENCAPSULATION = b"\x00\x01\x00\x00"     # CDR_LE: little endian, no options
_HEAD = len(ENCAPSULATION)


class Unsupported(TypeError):
    """A message class this writer does not generate a function for (``serializer`` returns None)."""


class _Fallback(Exception):
    """A value that is not what the class's setters store: serialise this message with rclpy."""


class _Gen:
    """Source of one generated function. ``rem``/``mod``: the offset from the start of the CDR data
    is ``rem`` modulo ``mod`` (``mod`` 8 = fully known for alignment, 1 = unknown)."""

    def __init__(self, consts: dict):
        self.lines: list[str] = []
        self.consts = consts
        self.rem, self.mod = 0, 8
        self.fmt = ""                   # pending struct format (little endian, no auto alignment)
        self.args: list[str] = []       # its value expressions
        self.n_vars = 0

    def var(self, prefix: str) -> str:
        self.n_vars += 1
        return f"{prefix}{self.n_vars}"

    def const(self, value, prefix: str) -> str:
        for k, v in self.consts.items():
            if v is value:
                return k
        name = f"_{prefix}{len(self.consts)}"
        self.consts[name] = value
        return name

    def emit(self, line: str) -> None:
        self.flush()
        self.lines.append(line)

    def flush(self) -> None:
        if self.fmt:
            if self.args:
                packer = self.const(struct.Struct("<" + self.fmt).pack, "pk")
                self.lines.append(f"b += {packer}({', '.join(self.args)})")
            else:
                self.lines.append(f"b += {self.const(bytes(struct.calcsize('<' + self.fmt)), 'z')}")
            self.fmt, self.args = "", []

    def align(self, a: int) -> None:
        if a == 1:
            return
        if a <= self.mod:               # known here: static padding
            pad = (-self.rem) % a
            if pad:
                self.fmt += f"{pad}x"
                self.advance(pad)
            return
        self.emit(f"b += _PAD{a}[len(b) % {a}]")   # the data start is 4 bytes in: (4 - len) % a
        self.rem, self.mod = 0, a

    def advance(self, n: int) -> None:
        self.rem = (self.rem + n) % self.mod

    def unknown(self) -> None:
        self.rem, self.mod = 0, 1


def _pad_table(a: int) -> tuple[bytes, ...]:
    # index len(b) % a -> the zeros that align the data offset len(b) - 4 to a
    return tuple(bytes((_HEAD - i) % a) for i in range(a))


def _gen_struct(g: _Gen, cls, expr: str, depth: int) -> None:
    slots = [s for s in cls.__slots__ if s != "_check_fields"]
    types = list(cls.SLOT_TYPES)
    if not types or len(types) != len(slots):
        raise Unsupported(f"{cls.__module__}.{cls.__name__}: no fields (or slots and types differ)")
    if depth > 32:
        raise Unsupported(f"{cls.__name__}: nesting deeper than 32")
    for slot, t in zip(slots, types):
        _gen_field(g, t, f"{expr}.{slot}", depth)


def _message_class(t: d.NamespacedType):
    import importlib
    mod = importlib.import_module(".".join(t.namespaces))
    return getattr(mod, t.name)


def _gen_field(g: _Gen, t, expr: str, depth: int) -> None:
    if isinstance(t, d.BasicType):
        code, size, _, _ = _prim(t)
        g.align(size)
        g.fmt += code
        g.args.append(expr)
        g.advance(size)
    elif isinstance(t, (d.AbstractWString,)):
        raise Unsupported("wide strings")
    elif isinstance(t, d.AbstractString):
        var = g.var("s")
        g.emit(f"{var} = {expr}.encode()")
        g.align(4)
        g.emit(f"b += _U32(len({var}) + 1); b += {var}; b += _NUL")
        g.unknown()
    elif isinstance(t, d.NamespacedType):
        _gen_struct(g, _message_class(t), expr, depth + 1)
    elif isinstance(t, d.Array):
        _gen_array(g, t.value_type, expr, t.size, depth)
    elif isinstance(t, d.AbstractSequence):
        _gen_sequence(g, t.value_type, expr, depth)
    else:
        raise Unsupported(f"type {t!r}")


def _prim(t: d.BasicType):
    p = _PRIMS.get(t.typename)
    if p is None:
        raise Unsupported(f"primitive {t.typename}")
    return p


def _gen_array(g: _Gen, vt, expr: str, n: int, depth: int) -> None:
    var = g.var("a")
    if isinstance(vt, d.BasicType) and vt.typename == "octet":
        raise Unsupported("octet arrays")
    if isinstance(vt, d.BasicType) and vt.typename != "boolean":
        code, size, dtype, _ = _prim(vt)
        dt = g.const(dtype, "dt")
        g.emit(f"{var} = {expr}")
        # (a dtype equal to the planned one need not be the same object: numba's results are not)
        g.emit(f"if type({var}) is not _ndarray or ({var}.dtype is not {dt} and {var}.dtype != {dt}) "
               f"or {var}.size != {n}: raise _Fallback")
        g.align(size)
        g.emit(f"b += {var}.tobytes()")
        g.advance(size * n)
        return
    # booleans, strings, messages: one element after the other (a list in rclpy)
    g.emit(f"{var} = {expr}")
    g.emit(f"if len({var}) != {n}: raise _Fallback")
    if isinstance(vt, d.BasicType):
        code, size, _, _ = _prim(vt)
        g.align(size)
        packer = g.const(struct.Struct(f"<{n}{code}").pack, "pk")
        g.emit(f"b += {packer}(*{var})")
        g.advance(size * n)
        return
    _gen_elements(g, vt, var, depth)


def _gen_sequence(g: _Gen, vt, expr: str, depth: int) -> None:
    var = g.var("q")
    g.emit(f"{var} = {expr}")
    g.align(4)
    g.emit(f"b += _U32(len({var}))")
    g.advance(4)
    if isinstance(vt, d.BasicType) and vt.typename == "octet":
        raise Unsupported("octet sequences")
    if isinstance(vt, d.BasicType) and vt.typename != "boolean":
        code, size, _, tc = _prim(vt)
        g.emit(f"if type({var}) is not _pyarray or {var}.typecode != {tc!r}: raise _Fallback")
        if size > g.mod:                    # padding known only now
            pad = f"b += _PAD{size}[len(b) % {size}]; "
        else:
            n = (-g.rem) % size
            pad = f"b += {g.const(bytes(n), 'z')}; " if n else ""
        g.emit(f"if {var}: {pad}b += {var}.tobytes()")     # an empty sequence: no padding (Fast CDR)
        g.unknown()
        return
    if isinstance(vt, d.BasicType):             # booleans: a list
        g.emit(f"b += _struct_pack('<%d?' % len({var}), *{var})")
        g.unknown()
        return
    _gen_elements(g, vt, var, depth)


def _gen_elements(g: _Gen, vt, var: str, depth: int) -> None:
    """Elements of a list, each written by a function of its own (generated with unknown alignment)."""
    if isinstance(vt, d.NamespacedType):
        fn = _writer(_message_class(vt), g.consts)
        name = g.const(fn, "w")
        g.emit(f"for x in {var}: {name}(b, x)")
    elif isinstance(vt, d.AbstractWString):
        raise Unsupported("wide strings")
    elif isinstance(vt, d.AbstractString):
        g.emit(f"for x in {var}:")
        g.emit(f"    e = x.encode(); b += _PAD4[len(b) % 4]; b += _U32(len(e) + 1); b += e; b += _NUL")
    else:
        raise Unsupported(f"element type {vt!r}")
    g.unknown()


def _define(head: str, lines: list[str], tail: str, ns: dict, label: str) -> Callable:
    """Compile the function ``head`` + ``lines`` (its body, indented here) + ``tail`` in ``ns``; the
    function keeps its source (``.source``) for a reader of the generated code."""
    src = head + "".join(f"    {ln}\n" for ln in lines) + tail
    exec(compile(src, f"<cdr {label}>", "exec"), ns)
    fn = ns[head.split()[1].split("(")[0]]
    fn.source = src
    return fn


_WRITERS: dict = {}


def _globals(consts: dict) -> dict:
    return {"_PAD2": _pad_table(2), "_PAD4": _pad_table(4), "_PAD8": _pad_table(8), "_U32": struct.Struct("<I").pack,
            "_NUL": b"\x00", "_ndarray": np.ndarray, "_pyarray": array.array, "_Fallback": _Fallback,
            "_struct_pack": struct.pack, **consts}


def _writer(cls, consts: dict) -> Callable:
    """``write(b, msg)``: append ``msg`` to the bytearray ``b`` at any alignment (elements of lists)."""
    fn = _WRITERS.get(cls)
    if fn is None:
        local: dict = {}
        g = _Gen(local)
        g.unknown()
        _gen_struct(g, cls, "m", 0)
        g.flush()
        fn = _WRITERS[cls] = _define("def write(b, m):\n", g.lines or ["pass"], "", _globals(local),
                                     f"writer {cls.__name__}")
    return fn


_SERIALIZERS: dict = {}


def serializer(cls) -> Callable[[Any], bytes] | None:
    """The generated ``msg -> bytes`` of ``cls`` (cached), or None where it is unsupported (see the
    module docstring). The function raises ``_Fallback`` for a value it does not write itself: call
    it through :func:`fast_serialize`, or catch that."""
    if cls in _SERIALIZERS:
        return _SERIALIZERS[cls]
    fn = None
    if sys.byteorder == "little":
        try:
            consts: dict = {}
            g = _Gen(consts)
            _gen_struct(g, cls, "m", 0)
            g.flush()
            fn = _define("def serialize(m):\n    b = bytearray(_ENC)\n", g.lines, "    return bytes(b)\n",
                         {**_globals(consts), "_ENC": ENCAPSULATION}, f"serializer {cls.__name__}")
        except Unsupported:
            fn = None
    _SERIALIZERS[cls] = fn
    return fn


def fast_serialize(msg) -> bytes:
    """``serialize_message(msg)``'s bytes (padding zeroed), from the generated writer where there is
    one, from rclpy otherwise (and for a value the writer does not take, see the module docstring)."""
    cls = type(msg)
    fn = _SERIALIZERS.get(cls, False)
    if fn is False:
        fn = serializer(cls)
    if fn is not None:
        try:
            return fn(msg)
        except _Fallback:
            pass
        except (AttributeError, TypeError, struct.error, UnicodeEncodeError):
            pass            # rclpy raises its own, clearer error for the same value (or serialises it)
    from rclpy.serialization import serialize_message
    return serialize_message(msg)


# ---------------------------------------------------------------------------------------- reading
class _RGen:
    """Source of one generated reader: ``o`` is the read offset into ``b`` (the encapsulation
    included); ``rem``/``mod`` what is known of ``o - 4`` when the function is generated."""

    def __init__(self, consts: dict):
        self.lines: list[str] = []
        self.consts = consts
        self.rem, self.mod = 0, 8
        self.fmt = ""
        self.targets: list[str] = []
        self.n_vars = 0

    def var(self, prefix: str) -> str:
        self.n_vars += 1
        return f"{prefix}{self.n_vars}"

    const = _Gen.const

    def emit(self, line: str) -> None:
        self.flush()
        self.lines.append(line)

    def flush(self) -> None:
        if self.fmt:
            st = struct.Struct("<" + self.fmt)
            if self.targets:
                name = self.const(st.unpack_from, "up")
                lhs = ", ".join(self.targets) + ("," if len(self.targets) == 1 else "")
                self.lines.append(f"{lhs} = {name}(b, o)")
            self.lines.append(f"o += {st.size}")
            self.fmt, self.targets = "", []

    def align(self, a: int) -> None:
        if a == 1:
            return
        if a <= self.mod:
            pad = (-self.rem) % a
            if pad:
                self.fmt += f"{pad}x"
                self.rem = (self.rem + pad) % self.mod
            return
        self.emit(f"o += (4 - o) % {a}")
        self.rem, self.mod = 0, a

    def advance(self, n: int) -> None:
        self.rem = (self.rem + n) % self.mod

    def unknown(self) -> None:
        self.rem, self.mod = 0, 1


def _check_fields_default(cls) -> bool:
    """What a message's constructor sets ``_check_fields`` to (ROS_PYTHON_CHECK_FIELDS)."""
    mod = sys.modules.get(cls.__module__)
    return getattr(mod, "ros_python_check_fields", "") == "1"


def _rstruct(g: _RGen, cls, target: str, depth: int) -> None:
    """Create the ``cls`` object ``target`` and read its fields into its slots."""
    slots = [x for x in cls.__slots__ if x != "_check_fields"]
    types = list(cls.SLOT_TYPES)
    if not types or len(types) != len(slots):
        raise Unsupported(f"{cls.__module__}.{cls.__name__}: no fields (or slots and types differ)")
    if depth > 32:
        raise Unsupported(f"{cls.__name__}: nesting deeper than 32")
    c = g.const(cls, "C")
    g.emit(f"{target} = _new({c})")
    if "_check_fields" in cls.__slots__:
        g.emit(f"{target}._check_fields = {_check_fields_default(cls)!r}")
    for slot, t in zip(slots, types):
        _rfield(g, t, f"{target}.{slot}", depth)


def _rfield(g: _RGen, t, target: str, depth: int) -> None:
    if isinstance(t, d.BasicType):
        code, size, _, _ = _prim(t)
        if t.typename == "octet":
            raise Unsupported("octet")
        g.align(size)
        g.fmt += code
        g.targets.append(target)
        g.advance(size)
    elif isinstance(t, d.AbstractWString):
        raise Unsupported("wide strings")
    elif isinstance(t, d.AbstractString):
        g.align(4)
        g.emit("n = _U32u(b, o)[0]")
        g.emit(f"{target} = b[o + 4:o + 3 + n].decode() if n else ''")
        g.emit("o += 4 + n")
        g.unknown()
    elif isinstance(t, d.NamespacedType):
        v = g.var("v")
        _rstruct(g, _message_class(t), v, depth + 1)
        g.emit(f"{target} = {v}")
    elif isinstance(t, d.Array):
        _rarray(g, t.value_type, target, t.size, depth)
    elif isinstance(t, d.AbstractSequence):
        _rsequence(g, t.value_type, target, depth)
    else:
        raise Unsupported(f"type {t!r}")


def _rarray(g: _RGen, vt, target: str, n: int, depth: int) -> None:
    if isinstance(vt, d.BasicType) and vt.typename == "octet":
        raise Unsupported("octet arrays")
    if isinstance(vt, d.BasicType) and vt.typename != "boolean":
        code, size, dtype, _ = _prim(vt)
        dt = g.const(dtype, "dt")
        g.align(size)
        g.emit(f"{target} = _frombuffer(b, {dt}, {n}, o).copy()")
        g.emit(f"o += {size * n}")
        g.advance(size * n)
        return
    if isinstance(vt, d.BasicType):                 # booleans: a list
        up = g.const(struct.Struct(f"<{n}?").unpack_from, "up")
        g.emit(f"{target} = list({up}(b, o))")
        g.emit(f"o += {n}")
        g.advance(n)
        return
    _relements(g, vt, target, str(n), depth)


def _rsequence(g: _RGen, vt, target: str, depth: int) -> None:
    if isinstance(vt, d.BasicType) and vt.typename == "octet":
        raise Unsupported("octet sequences")
    g.align(4)
    g.emit("c = _U32u(b, o)[0]")
    g.emit("o += 4")
    g.advance(4)
    if isinstance(vt, d.BasicType) and vt.typename != "boolean":
        code, size, _, tc = _prim(vt)
        if size > g.mod:
            pad = f"o += (4 - o) % {size}; "
        else:
            k = (-g.rem) % size
            pad = f"o += {k}; " if k else ""
        g.emit(f"if c: {pad}{target} = _pyarray({tc!r}, b[o:o + {size} * c]); o += {size} * c")
        g.emit(f"else: {target} = _pyarray({tc!r})")
        g.emit(f"if len({target}) != c: raise _Fallback")
        g.unknown()
        return
    if isinstance(vt, d.BasicType):
        g.emit(f"{target} = list(_struct_unpack_from('<%d?' % c, b, o)); o += c")
        g.unknown()
        return
    _relements(g, vt, target, "c", depth)


def _relements(g: _RGen, vt, target: str, count: str, depth: int) -> None:
    if isinstance(vt, d.NamespacedType):
        fn = g.const(_reader(_message_class(vt), g.consts), "r")
        lst = g.var("l")
        g.emit(f"{lst} = []")
        g.emit(f"for _ in range({count}):")
        g.emit(f"    x, o = {fn}(b, o); {lst}.append(x)")
        g.emit(f"{target} = {lst}")
    elif isinstance(vt, d.AbstractWString):
        raise Unsupported("wide strings")
    elif isinstance(vt, d.AbstractString):
        lst = g.var("l")
        g.emit(f"{lst} = []")
        g.emit(f"for _ in range({count}):")
        g.emit("    o += (4 - o) % 4; n = _U32u(b, o)[0]")
        g.emit(f"    {lst}.append(b[o + 4:o + 3 + n].decode() if n else ''); o += 4 + n")
        g.emit(f"{target} = {lst}")
    else:
        raise Unsupported(f"element type {vt!r}")
    g.unknown()


def _rglobals(consts: dict) -> dict:
    return {"_new": object.__new__, "_U32u": struct.Struct("<I").unpack_from, "_frombuffer": np.frombuffer,
            "_pyarray": array.array, "_Fallback": _Fallback, "_struct_unpack_from": struct.unpack_from, **consts}


_READERS: dict = {}


def _reader(cls, consts: dict) -> Callable:
    """``read(b, o) -> (msg, o)``: one ``cls`` message at offset ``o`` of any alignment (list elements)."""
    fn = _READERS.get(cls)
    if fn is None:
        local: dict = {}
        g = _RGen(local)
        g.unknown()
        _rstruct(g, cls, "m", 0)
        g.flush()
        fn = _READERS[cls] = _define("def read(b, o):\n", g.lines, "    return m, o\n", _rglobals(local),
                                     f"reader {cls.__name__}")
    return fn


_DESERIALIZERS: dict = {}


def deserializer(cls) -> Callable[[bytes], Any] | None:
    """The generated ``bytes -> msg`` of ``cls`` (cached), or None where it is unsupported. The message
    is built slot by slot, as ``deserialize_message`` would return it (numpy arrays for fixed numeric
    arrays, ``array.array`` for numeric sequences, lists otherwise, ``_check_fields`` as the
    constructor sets it); trailing bytes are ignored. Raises ``_Fallback`` (or ``struct.error``,
    ``ValueError``) for data it does not read: call it through :func:`fast_deserialize`."""
    if cls in _DESERIALIZERS:
        return _DESERIALIZERS[cls]
    fn = None
    if sys.byteorder == "little":
        try:
            consts: dict = {}
            g = _RGen(consts)
            _rstruct(g, cls, "m", 0)
            g.flush()
            fn = _define("def deserialize(b):\n    if b[:2] != _LE: raise _Fallback\n    o = 4\n", g.lines,
                         "    return m\n", {**_rglobals(consts), "_LE": ENCAPSULATION[:2]},
                         f"deserializer {cls.__name__}")
        except Unsupported:
            fn = None
    _DESERIALIZERS[cls] = fn
    return fn


def fast_deserialize(data: bytes, cls):
    """``deserialize_message(data, cls)``, from the generated reader where there is one (rclpy for
    the rest, and for data the reader does not take: rclpy's errors for bad data)."""
    fn = _DESERIALIZERS.get(cls, False)
    if fn is False:
        fn = deserializer(cls)
    if fn is not None:
        try:
            return fn(data)
        except (_Fallback, struct.error, ValueError, IndexError, UnicodeDecodeError):
            pass
    from rclpy.serialization import deserialize_message
    return deserialize_message(data, cls)


ENV = "QUADMANIP_CDR"


def default_serializer() -> Callable[[Any], bytes]:
    """What the record tap and the engine's bag serialise with: :func:`fast_serialize`, or rclpy's
    ``serialize_message`` with ``QUADMANIP_CDR=rclpy`` (the bench's same-run comparison)."""
    import os
    mode = os.environ.get(ENV, "") or "writer"
    if mode == "writer":
        return fast_serialize
    if mode == "rclpy":
        from rclpy.serialization import serialize_message
        return serialize_message
    raise ValueError(f"{ENV}={mode!r}: must be 'writer' (default) or 'rclpy'")


def default_deserializer() -> Callable[[bytes, Any], Any]:
    """What the lean loop reads the loop links' frames with (``quadmanip_ros.link``):
    :func:`fast_deserialize`, or rclpy's ``deserialize_message`` with ``QUADMANIP_CDR=rclpy``."""
    if default_serializer() is fast_serialize:
        return fast_deserialize
    from rclpy.serialization import deserialize_message
    return deserialize_message


__all__ = ["ENCAPSULATION", "ENV", "Unsupported", "default_deserializer", "default_serializer", "deserializer",
           "fast_deserialize", "fast_serialize", "serializer"]
