"""A recorded run as numpy arrays: one :class:`TopicData` per topic, gathered in a :class:`RunData`.

Messages are read with :class:`~.bagfile.BagReader` and decoded with
``rclpy.serialization.deserialize_message`` and the installed message class (fast, our own types); a
type that is not importable here (or whose bytes the installed class cannot decode, e.g. another
stack's variant of the type) is decoded from the definition embedded in the bag (``rosbags``, types
built from the ``ros2msg`` schema, as docs/bags.md shows). ``load_run(..., columnar=True)`` instead reads
the bytes chunk by chunk (:mod:`.mcapraw`) and decodes every topic whose type has no sequence in one
numpy pass from the embedded definition (:mod:`.cdr`; same columns, dtypes and values), the others
message by message as above: what replay uses.

Every numeric field becomes one array with one row per message: a scalar -> ``(N,)``, a fixed array
-> ``(N, k)`` (``GroundTruth.chi_e`` -> ``(N, 6)``), a nested message -> dotted names
(``wrench.force.x``). ``header.stamp`` becomes ``t`` [s], ``tick`` the loop tick; a message without a
tick (``WrenchStamped``) gets the tick of its stamp on the run's tick grid (``tick_from_stamp``).
Strings and sequences of messages are left out (``/diagnostics`` can keep its decoded messages).

Beside ``metadata.yaml`` a runner writes ``scenario.yaml``, ``params.yaml`` (ros__parameters form) and
``run.json``; they are read when present (``RunData.scenario``, ``.params``, ``.run``).
"""
from __future__ import annotations

import array
import dataclasses
import importlib
import json
import math
import os
from dataclasses import dataclass, field
from operator import attrgetter
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import yaml

from .bagfile import BagError, BagReader

NAMESPACE = "/quadmanip"
DT = 1e-3  # the loop period t_k = k dt (docs/interfaces.md) unless params.yaml says otherwise

MEASUREMENT = f"{NAMESPACE}/sim/measurement"
GROUND_TRUTH = f"{NAMESPACE}/sim/ground_truth"
CONTACT_WRENCH_TRUE = f"{NAMESPACE}/sim/contact_wrench_true"
REFERENCE = f"{NAMESPACE}/reference"
ACTUATOR_CMD = f"{NAMESPACE}/control/actuator_cmd"
DOB_OUTPUT = f"{NAMESPACE}/control/dob"
CONTACT_WRENCH_ESTIMATE = f"{NAMESPACE}/contact_wrench_estimate"
ENVIRONMENT_ESTIMATE = f"{NAMESPACE}/estimation/environment"
DIAGNOSTICS = "/diagnostics"

# topic -> type the report and replay expect (docs/bags.md, "Required topics for report and replay")
TOPIC_TYPES: dict[str, str] = {
    MEASUREMENT: "quadmanip_msgs/msg/Measurement",
    GROUND_TRUTH: "quadmanip_msgs/msg/GroundTruth",
    CONTACT_WRENCH_TRUE: "geometry_msgs/msg/WrenchStamped",
    REFERENCE: "quadmanip_msgs/msg/TaskReference",
    ACTUATOR_CMD: "quadmanip_msgs/msg/ActuatorCommand",
    DOB_OUTPUT: "quadmanip_msgs/msg/DObOutput",
    CONTACT_WRENCH_ESTIMATE: "geometry_msgs/msg/WrenchStamped",
    ENVIRONMENT_ESTIMATE: "quadmanip_msgs/msg/EnvironmentEstimate",
    DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
}
REPORT_REQUIRED: tuple[str, ...] = (ENVIRONMENT_ESTIMATE, REFERENCE, MEASUREMENT)
REPORT_OPTIONAL: tuple[str, ...] = (GROUND_TRUTH, ACTUATOR_CMD, DOB_OUTPUT, CONTACT_WRENCH_ESTIMATE,
                                    CONTACT_WRENCH_TRUE, DIAGNOSTICS)
RUN_FILES = ("scenario.yaml", "params.yaml", "run.json")
_WRENCH_FIELDS = ("wrench.force.x", "wrench.force.y", "wrench.force.z",
                  "wrench.torque.x", "wrench.torque.y", "wrench.torque.z")


@dataclass
class TopicData:
    """The messages of one topic as arrays (one row per message, in the order they were written)."""

    name: str
    type_name: str
    tick: np.ndarray                     # int64 (N,)
    t: np.ndarray                        # float64 (N,) header stamp [s] (log time if no header)
    log_time_ns: np.ndarray              # int64 (N,)
    fields: dict[str, np.ndarray]        # numeric fields, (N,) or (N, k)
    tick_from_stamp: bool = False        # no tick in the message: derived from the stamp
    decoder: str = "rclpy"               # "rclpy" | "schema" | "cdr" (columnar, load_run(columnar=True))
    dropped: tuple[str, ...] = ()        # numeric sequences whose length varied between messages
    messages: list[Any] | None = None    # the decoded messages, only where asked for
    stamp_ns: np.ndarray | None = None   # int64 (N,) header stamp [ns] (None if no header)

    def __len__(self) -> int:
        return int(self.log_time_ns.shape[0])

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.fields[name]
        except KeyError:
            raise BagError(f"topic {self.name} ({self.type_name}) has no numeric field {name!r}; "
                           f"it has {sorted(self.fields)}") from None

    def wrench(self) -> np.ndarray:
        """(N, 6) [force x y z, torque x y z] of a ``geometry_msgs/WrenchStamped`` topic."""
        return np.column_stack([self[f] for f in _WRENCH_FIELDS])


@dataclass
class RunData:
    """A bag directory's topics as arrays, its metadata and the run files beside it."""

    directory: Path
    topics: dict[str, TopicData]
    types: dict[str, str]                # every topic of the bag -> pkg/msg/Type
    counts: dict[str, int]               # every topic of the bag -> message count (metadata.yaml)
    metadata: dict[str, Any]
    dt: float = DT
    scenario: dict[str, Any] | None = None
    params: dict[str, Any] | None = None     # the parameter tree (ros__parameters unwrapped)
    run: dict[str, Any] | None = None
    warnings: list[str] = field(default_factory=list)

    def has(self, topic: str) -> bool:
        return topic in self.topics and len(self.topics[topic]) > 0

    def __getitem__(self, topic: str) -> TopicData:
        try:
            return self.topics[topic]
        except KeyError:
            raise BagError(f"topic {topic} was not loaded from bag {self.directory}; "
                           f"loaded: {sorted(self.topics)}") from None


# --------------------------------------------------------------------------------------- decoding


def _field_names(msg: Any) -> list[str]:
    if hasattr(msg, "get_fields_and_field_types"):       # rclpy message
        return list(msg.get_fields_and_field_types())
    if dataclasses.is_dataclass(msg):                     # rosbags message
        return [f.name for f in dataclasses.fields(msg) if not f.name.startswith("__")]
    return []


def _is_time(value: Any) -> bool:
    return _field_names(value) == ["sec", "nanosec"]


def _numeric(value: Any) -> bool:
    if isinstance(value, (bool, int, float, np.number, np.bool_)):
        return True
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "biuf"
    if isinstance(value, array.array):
        return True
    if isinstance(value, (list, tuple)):
        return all(isinstance(v, (bool, int, float, np.number)) for v in value)
    return False


def _plan(msg: Any, prefix: str = "") -> list[tuple[str, str]]:
    """(column name, attribute path) of every numeric leaf; Time leaves are marked with a '@'."""
    out: list[tuple[str, str]] = []
    for name in _field_names(msg):
        path = f"{prefix}{name}"
        value = getattr(msg, name)
        if _is_time(value):
            out.append((path, "@" + path))
        elif _field_names(value):
            out.extend(_plan(value, path + "."))
        elif _numeric(value) and not (isinstance(value, (list, tuple)) and not value):
            out.append((path, path))
        elif isinstance(value, np.ndarray) and value.size == 0 and value.dtype.kind in "biuf":
            out.append((path, path))
    return out


class _Collector:
    """Turns the decoded messages of one topic into columns."""

    def __init__(self, first: Any, keep_messages: bool):
        self.columns: list[tuple[str, Callable[[Any], Any], bool]] = []
        for name, path in _plan(first):
            is_time = path.startswith("@")
            self.columns.append((name, attrgetter(path.lstrip("@")), is_time))
        self.values: dict[str, list[Any]] = {name: [] for name, _, _ in self.columns}
        self.messages: list[Any] | None = [] if keep_messages else None

    def add(self, msg: Any) -> None:
        for name, get, is_time in self.columns:
            v = get(msg)
            if is_time:
                self.values[name].append(int(v.sec) * 1_000_000_000 + int(v.nanosec))
            else:
                self.values[name].append(v)
        if self.messages is not None:
            self.messages.append(msg)

    def arrays(self) -> tuple[dict[str, np.ndarray], list[str]]:
        out: dict[str, np.ndarray] = {}
        dropped: list[str] = []
        for name, _, is_time in self.columns:
            vals = self.values[name]
            if is_time:
                out[name] = np.asarray(vals, dtype=np.int64)
                continue
            try:
                arr = np.asarray([np.asarray(v) for v in vals])
            except ValueError:   # ragged: a variable-length sequence
                dropped.append(name)
                continue
            if arr.dtype.kind not in "biuf":
                dropped.append(name)
                continue
            if arr.dtype.kind == "u":
                arr = arr.astype(np.int64)
            out[name] = arr
        return out, dropped


class _Decoders:
    """Per type: the installed rclpy class, or a decoder built from the bag's embedded schema."""

    def __init__(self, reader: BagReader, force_schema: bool = False):
        self._reader = reader
        self._force_schema = force_schema
        self._classes: dict[str, Any] = {}
        self._store: Any = None

    def rclpy_class(self, type_name: str) -> Any | None:
        if self._force_schema:
            return None
        if type_name not in self._classes:
            try:
                pkg, kind, name = type_name.split("/")
                self._classes[type_name] = getattr(importlib.import_module(f"{pkg}.{kind}"), name)
            except (ImportError, AttributeError, ValueError):
                self._classes[type_name] = None
        return self._classes[type_name]

    def schema_decoder(self, type_name: str) -> Callable[[bytes], Any]:
        if self._store is None:
            from rosbags.typesys import Stores, get_types_from_msg, get_typestore
            store = get_typestore(Stores.EMPTY)
            for name, text in self._reader.definitions().items():
                try:
                    store.register(get_types_from_msg(text, name))
                except Exception as exc:  # rosbags raises several kinds on a bad definition
                    raise BagError(f"bag {self._reader.directory}: the embedded definition of {name} "
                                   f"cannot be parsed ({type(exc).__name__}: {exc})") from None
            self._store = store
        store = self._store
        if type_name not in store.types:
            raise BagError(f"bag {self._reader.directory}: type {type_name} is neither installed nor "
                           "defined by a schema in the bag")
        return lambda raw: store.deserialize_cdr(raw, type_name)


def _deserializer(decoders: _Decoders, topic: str, type_name: str, first: bytes
                  ) -> tuple[Callable[[bytes], Any], str]:
    cls = decoders.rclpy_class(type_name)
    if cls is not None:
        from rclpy.serialization import deserialize_message
        try:
            deserialize_message(first, cls)
            return (lambda raw: deserialize_message(raw, cls)), "rclpy"
        except Exception:  # the installed class does not match these bytes: use the bag's schema
            pass
    decode = decoders.schema_decoder(type_name)
    try:
        decode(first)
    except Exception as exc:  # rosbags raises several kinds on bad CDR
        raise BagError(f"bag {decoders._reader.directory}: messages on {topic} cannot be decoded as "
                       f"{type_name} ({type(exc).__name__}: {exc})") from None
    return decode, "schema"


# ------------------------------------------------------------------------------------ run files


def _read_run_files(directory: Path) -> tuple[dict | None, dict | None, dict | None, list[str]]:
    warnings: list[str] = []
    loaded: dict[str, Any] = {}
    for name in RUN_FILES:
        path = directory / name
        if not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
            data = json.loads(text) if name.endswith(".json") else yaml.safe_load(text)
        except (OSError, UnicodeDecodeError, ValueError, yaml.YAMLError) as exc:
            warnings.append(f"{path} is unreadable and was ignored ({type(exc).__name__}: {exc})")
            continue
        if not isinstance(data, dict):
            warnings.append(f"{path} is not a mapping and was ignored")
            continue
        loaded[name] = data
    params = loaded.get("params.yaml")
    if params is not None:   # ros__parameters form: {"/**": {"ros__parameters": tree}}
        for node in params.values():
            if isinstance(node, dict) and isinstance(node.get("ros__parameters"), dict):
                params = node["ros__parameters"]
                break
    return loaded.get("scenario.yaml"), params, loaded.get("run.json"), warnings


def _dt_from_params(params: Mapping[str, Any] | None) -> float:
    try:
        rate = float(params["sensors"]["rate"])  # type: ignore[index]
        if rate > 0 and math.isfinite(rate):
            return 1.0 / rate
    except (KeyError, TypeError, ValueError):
        pass
    return DT


# ----------------------------------------------------------------------------------------- load


def check_topics(reader: BagReader, required: Iterable[str]) -> None:
    """BagError naming every required topic that is missing, empty or of another type."""
    problems = []
    for topic in required:
        want = TOPIC_TYPES.get(topic)
        if topic not in reader.topics:
            problems.append(f"{topic} ({want or 'any type'}) is missing")
        elif want is not None and reader.topics[topic].type_name != want:
            problems.append(f"{topic} has type {reader.topics[topic].type_name}, expected {want}")
        elif reader.topics[topic].message_count == 0:
            problems.append(f"{topic} has no messages")
    if problems:
        raise BagError(f"bag {reader.directory}: required topic " + "; ".join(problems)
                       + f" (the bag has: {', '.join(sorted(reader.topics)) or 'no topics'})")


def load_run(directory: str | os.PathLike[str], topics: Iterable[str] | None = None, *,
             required: Sequence[str] = (), keep_messages: Iterable[str] = (DIAGNOSTICS,),
             force_schema: bool = False, columnar: bool = False) -> RunData:
    """Load ``topics`` (default: every topic of the bag; names not in the bag are skipped) of the bag
    at ``directory``. BagError if a topic of ``required`` is missing, empty or of the wrong type, or if
    the bag is unreadable. ``force_schema``: decode everything from the embedded schemas.
    ``columnar``: read the bytes chunk by chunk (:func:`.mcapraw.read_raw`) and decode every topic
    whose type the columnar CDR decoder handles (:mod:`.cdr`, from the bag's embedded definition) in
    one numpy pass (``decoder == "cdr"``); the rest (and ``keep_messages``) message by message as
    without it. Same columns, dtypes and values either way (test_bagdata)."""
    directory = Path(directory)
    reader = BagReader(directory)
    check_topics(reader, required)
    wanted = list(reader.topics) if topics is None else [t for t in dict.fromkeys(topics) if t in reader.topics]
    for t in required:
        if t not in wanted:
            wanted.append(t)
    scenario, params, run, warnings = _read_run_files(directory)
    dt = _dt_from_params(params)
    keep = set(keep_messages)
    decoders = _Decoders(reader, force_schema)
    columns: dict[str, tuple[dict[str, np.ndarray], list[str], str, list[Any] | None]] = {}
    log_times: dict[str, np.ndarray] = {}
    if columnar and not force_schema:
        from . import cdr
        from .mcapraw import read_raw
        raws = read_raw(reader, wanted)
        definitions = reader.definitions()
        for topic in wanted:
            raw = raws[topic]
            log_times[topic] = raw.log_time_ns
            type_name = reader.topics[topic].type_name
            text = definitions.get(type_name)
            if len(raw) and topic not in keep and text:
                try:
                    fields = cdr.ColumnDecoder(type_name, text).decode(raw.rows, raw.length)
                    columns[topic] = (fields, [], "cdr", None)
                    continue
                except cdr.CdrError:    # unsupported, or bytes that do not fit the definition: one by one
                    pass
            columns[topic] = _decode_each(decoders, directory, topic, type_name,
                                          (raw.message(i) for i in range(len(raw))), topic in keep)
    else:
        per_topic: dict[str, list[bytes]] = {t: [] for t in wanted}
        logs: dict[str, list[int]] = {t: [] for t in wanted}
        for topic, log_time_ns, raw in reader.messages(wanted):
            per_topic[topic].append(raw)
            logs[topic].append(log_time_ns)
        for topic in wanted:
            log_times[topic] = np.asarray(logs[topic], dtype=np.int64)
            columns[topic] = _decode_each(decoders, directory, topic, reader.topics[topic].type_name,
                                          per_topic[topic], topic in keep)
    data: dict[str, TopicData] = {}
    for topic in wanted:
        logs_ns = log_times[topic]
        fields, dropped, how, messages = columns[topic]
        stamp = fields.pop("header.stamp", None)
        t = stamp / 1e9 if stamp is not None else logs_ns / 1e9
        tick = fields.pop("tick", None)
        data[topic] = TopicData(
            name=topic, type_name=reader.topics[topic].type_name,
            tick=np.asarray(tick, dtype=np.int64) if tick is not None else np.zeros(0, np.int64),
            t=np.asarray(t, dtype=np.float64), log_time_ns=logs_ns, fields=fields,
            tick_from_stamp=tick is None, decoder=how, dropped=tuple(dropped), messages=messages,
            stamp_ns=np.asarray(stamp, dtype=np.int64) if stamp is not None else None)
    _derive_ticks(data, dt)
    return RunData(directory=directory, topics=data, types=reader.types,
                   counts={n: t.message_count for n, t in reader.topics.items()},
                   metadata=reader.metadata, dt=dt, scenario=scenario, params=params, run=run,
                   warnings=warnings)


def _decode_each(decoders: _Decoders, directory: Path, topic: str, type_name: str, raws: Iterable[bytes],
                 keep: bool) -> tuple[dict[str, np.ndarray], list[str], str, list[Any] | None]:
    """Decode one topic's messages one by one (rclpy, else the embedded schema) into columns."""
    fn: Callable[[bytes], Any] | None = None
    how = "rclpy"
    col: _Collector | None = None
    for n, raw in enumerate(raws):
        if fn is None:
            fn, how = _deserializer(decoders, topic, type_name, raw)
        try:
            msg = fn(raw)
        except Exception as exc:  # a single undecodable message: the bag is damaged
            raise BagError(f"bag {directory}: message {n} on {topic} cannot be "
                           f"decoded ({type(exc).__name__}: {exc})") from None
        if col is None:
            col = _Collector(msg, keep)
        col.add(msg)
    if col is None:
        return {}, [], how, None
    fields, dropped = col.arrays()
    return fields, dropped, how, col.messages


def _derive_ticks(data: Mapping[str, TopicData], dt: float) -> None:
    """Ticks of tick-less topics from their stamps, on the grid of the ticked topics (t_k = t0 + k dt,
    t0 from the measurement if present, else any ticked topic, else the first stamp)."""
    ticked = [d for d in data.values() if not d.tick_from_stamp and len(d)]
    ref = data.get(MEASUREMENT) if MEASUREMENT in data and not data[MEASUREMENT].tick_from_stamp else None
    ref = ref if ref is not None and len(ref) else (ticked[0] if ticked else None)
    if ref is not None:
        t0 = float(np.median(ref.t - ref.tick * dt))
    else:
        firsts = [float(d.t[0]) for d in data.values() if len(d)]
        t0 = min(firsts) if firsts else 0.0
    for d in data.values():
        if d.tick_from_stamp:
            d.tick = np.rint((d.t - t0) / dt).astype(np.int64) if len(d) else np.zeros(0, np.int64)


__all__ = [
    "ACTUATOR_CMD", "BagError", "CONTACT_WRENCH_ESTIMATE", "CONTACT_WRENCH_TRUE", "DIAGNOSTICS",
    "DOB_OUTPUT", "ENVIRONMENT_ESTIMATE", "GROUND_TRUTH", "MEASUREMENT", "REFERENCE", "REPORT_OPTIONAL",
    "REPORT_REQUIRED", "RunData", "TOPIC_TYPES", "TopicData", "check_topics", "load_run",
]
