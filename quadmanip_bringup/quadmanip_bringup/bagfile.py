"""rosbag2 bags in MCAP storage, written and read the way ``ros2 bag record -s mcap`` (Jazzy) does it.

Plain Python on the ``mcap`` library, no rclpy. A bag is a directory ``<dir>/`` holding

- ``<dir>_0.mcap``: MCAP with profile ``ros2``; one ``ros2msg`` schema per message type, named
  ``pkg/msg/Type``, whose data is the full definition text (see :mod:`.definitions`); one channel per
  topic with message encoding ``cdr`` and the metadata ``offered_qos_profiles`` (a YAML string) and
  ``topic_type_hash``; one ``rosbag2`` metadata record (key ``serialized_metadata``) at the start and
  one at the end, as the rosbag2 MCAP storage plugin writes them;
- ``metadata.yaml``: ``rosbag2_bagfile_information`` version 9, written on ``close()``.

Crash safety: messages are buffered in a chunk that is written out (and handed to the OS) when it
exceeds ``chunk_size`` bytes, spans ``chunk_duration_ns`` of log time, or has been open for
``chunk_wall_s`` seconds of wall time. A SIGKILL loses the open chunk at most; :func:`repair` turns
what is left into a complete bag again.

Memory: an MCAP file ends with one chunk index per chunk, so a writer keeps them until it closes.
The ``mcap`` library keeps each as a Python object (~1.3 kB with ten channels), and at 2-3 chunks a
second that was the recorder's whole growth over a 10-minute soak (~2 MB; issue 10). The writer
here keeps them as the bytes of their summary records instead (~0.2 kB each: :class:`_PackedRecords`).
"""
from __future__ import annotations

import math
import os
import re
import struct
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterable, Iterator, Mapping, NamedTuple, Sequence

import yaml
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.data_stream import RecordBuilder
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as _McapWriter

from .definitions import DefinitionError, MessageDefinition, full_type_name, message_definition

METADATA_VERSION = 9
STORAGE_ID = "mcap"
PROFILE = "ros2"
SERIALIZATION_FORMAT = "cdr"
METADATA_FILE = "metadata.yaml"
LIBRARY = "quadmanip_bringup.bagfile 0.1.0 (mcap-python)"
MCAP_MAGIC = b"\x89MCAP0\r\n"
INT64_MAX = 2**63 - 1
# MCAP Message record: opcode, length, channel id, sequence, log time, publish time
_MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
_COMPRESSION = {"zstd": CompressionType.ZSTD, "none": CompressionType.NONE, "lz4": CompressionType.LZ4}


class BagError(Exception):
    """A bag that cannot be written, read or repaired: the message says which file and why."""


class _PackedRecords:
    """A stand-in for the list in which ``mcap.writer.Writer`` collects its chunk indexes until
    ``finish()``: each record is serialised when it is appended, and ``finish()``'s loop, which only
    calls ``write(builder)`` on each item, writes the same bytes. The summary is byte for byte the
    library's own (test_bagfile.py)."""

    ATTRIBUTE = "_Writer__chunk_indices"   # mcap 1.x: a list, appended to and iterated, nothing else

    def __init__(self) -> None:
        self._data = bytearray()
        self._count = 0

    @classmethod
    def install(cls, writer: _McapWriter) -> "_PackedRecords | None":
        """Replace the writer's list (empty, before the first chunk); None if this mcap version keeps
        them differently, which leaves the writer as it is."""
        current = getattr(writer, cls.ATTRIBUTE, None)
        if not isinstance(current, list) or current:
            return None
        packed = cls()
        setattr(writer, cls.ATTRIBUTE, packed)
        return packed

    def append(self, record: Any) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self._data += builder.end()
        self._count += 1

    def __len__(self) -> int:
        return self._count

    @property
    def nbytes(self) -> int:
        return len(self._data)

    def __iter__(self) -> Iterator["_PackedRecords._Raw"]:
        if self._count:
            yield self._Raw(bytes(self._data))

    class _Raw:
        def __init__(self, data: bytes) -> None:
            self.data = data

        def write(self, builder: RecordBuilder) -> None:
            builder.write(self.data)


class _FastMessages:
    """``mcap.writer.Writer.add_message`` in one pass, for a chunked writer that never finalises a
    chunk by itself (the :class:`BagWriter` decides when): the same Message record bytes, appended
    to the open chunk's buffer with one ``struct.pack``, the same message index (kept flat, written
    with one ``tobytes``) and the same statistics. The library's path builds a ``Message`` object, a
    ``MessageIndex`` tuple and nine small writes per message (~20 µs, the recorder's largest Python
    cost per message; docs/performance.md). The file is byte for byte the library's own
    (test_bagfile.py)."""

    _HEADER = struct.Struct("<BQHIQQ")      # opcode, record length, channel id, sequence, log, publish
    _INDEX_HEADER = struct.Struct("<BQHI")  # opcode, record length, channel id, byte length of the pairs

    def __init__(self, writer: _McapWriter) -> None:
        self._stats = writer._Writer__statistics
        self._chunk = writer._Writer__chunk_builder

    @classmethod
    def install(cls, writer: _McapWriter) -> "_FastMessages | None":
        """None if this mcap version keeps its state differently (or this machine is big-endian):
        the writer's own ``add_message`` is used then."""
        import sys
        chunk = getattr(writer, "_Writer__chunk_builder", None)
        stats = getattr(writer, "_Writer__statistics", None)
        buf = getattr(getattr(chunk, "record_writer", None), "_buffer", None)
        if (sys.byteorder != "little" or chunk is None or stats is None or buf is None
                or not hasattr(buf, "tell") or not isinstance(getattr(chunk, "message_indices", None), dict)
                or not isinstance(getattr(stats, "channel_message_counts", None), dict)
                or not all(hasattr(chunk, a) for a in ("num_messages", "message_start_time", "message_end_time"))
                or not all(hasattr(stats, a) for a in ("message_count", "message_start_time", "message_end_time"))):
            return None
        return cls(writer)

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int) -> None:
        st, ch = self._stats, self._chunk
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        if ch.num_messages == 0 or log_time < ch.message_start_time:
            ch.message_start_time = log_time
        if log_time > ch.message_end_time:
            ch.message_end_time = log_time
        buf = ch.record_writer._buffer           # a new BytesIO after each chunk
        index = ch.message_indices.get(channel_id)
        if index is None:
            index = ch.message_indices[channel_id] = self._Index(channel_id)
        index.flat.append(log_time)
        index.flat.append(buf.tell())
        ch.num_messages += 1
        buf.write(self._HEADER.pack(0x05, 22 + len(data), channel_id, 0, log_time, publish_time))
        buf.write(data)

    class _Index:
        """A chunk's MessageIndex of one channel: (log time, offset) pairs as one array of uint64."""

        __slots__ = ("channel_id", "flat")

        def __init__(self, channel_id: int) -> None:
            import array
            self.channel_id = channel_id
            self.flat = array.array("Q")

        def write(self, builder: RecordBuilder) -> None:
            pairs = self.flat.tobytes()
            builder.write(_FastMessages._INDEX_HEADER.pack(0x07, 6 + len(pairs), self.channel_id, len(pairs)))
            builder.write(pairs)


# ---------------------------------------------------------------------------------------------- QoS


@dataclass(frozen=True)
class Duration:
    sec: int
    nsec: int


INFINITE = Duration(9223372036, 854775807)  # RMW_DURATION_INFINITE, as rmw reports "unspecified"


@dataclass(frozen=True)
class QosProfile:
    """An offered QoS profile, with the policy names of rmw's string conversions (rosbag2 >= v9)."""

    history: str = "keep_last"            # keep_last | keep_all | system_default | unknown
    depth: int = 1000
    reliability: str = "reliable"         # reliable | best_effort | system_default | best_available
    durability: str = "volatile"          # volatile | transient_local | system_default
    deadline: Duration = INFINITE
    lifespan: Duration = INFINITE
    liveliness: str = "automatic"         # automatic | manual_by_topic | system_default
    liveliness_lease_duration: Duration = INFINITE
    avoid_ros_namespace_conventions: bool = False

    def as_dict(self) -> dict[str, Any]:
        def d(x: Duration) -> dict[str, int]:
            return {"sec": x.sec, "nsec": x.nsec}
        return {
            "history": self.history, "depth": self.depth, "reliability": self.reliability,
            "durability": self.durability, "deadline": d(self.deadline), "lifespan": d(self.lifespan),
            "liveliness": self.liveliness, "liveliness_lease_duration": d(self.liveliness_lease_duration),
            "avoid_ros_namespace_conventions": self.avoid_ros_namespace_conventions,
        }


DEFAULT_QOS = QosProfile()


class _Dumper(yaml.SafeDumper):
    """Block YAML with sequences indented under their key, as yaml-cpp (rosbag2) emits it."""

    def increase_indent(self, flow: bool = False, indentless: bool = False) -> None:
        return super().increase_indent(flow, False)


def _dump(data: Any) -> str:
    return yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=False,
                     allow_unicode=True, width=2**16)


def qos_yaml(profiles: Sequence[QosProfile] = (DEFAULT_QOS,)) -> str:
    """The ``offered_qos_profiles`` string of an MCAP channel (a YAML sequence, yaml-cpp style)."""
    return _dump([p.as_dict() for p in profiles]).rstrip("\n")


_qos_yaml = qos_yaml  # BagWriter.add_topic has a parameter of the same name


def parse_qos_yaml(text: str | list | None) -> list[dict[str, Any]]:
    """``offered_qos_profiles`` (YAML string or already a list) as a list of mappings."""
    if text is None or text == "":
        return []
    if isinstance(text, list):
        return text
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise BagError(f"offered_qos_profiles is not valid YAML: {exc}") from None
    if data is None:
        return []
    if not isinstance(data, list) or not all(isinstance(p, dict) for p in data):
        raise BagError(f"offered_qos_profiles is not a list of profiles: {text!r}")
    return data


# ------------------------------------------------------------------------------------------ metadata


@dataclass
class TopicInfo:
    """One topic of a bag, as metadata.yaml describes it."""

    name: str
    type_name: str
    qos_yaml: str = ""
    type_hash: str = ""
    message_count: int = 0
    serialization_format: str = SERIALIZATION_FORMAT


@dataclass
class FileInfo:
    """One storage file of a bag: relative path and the log-time range of its messages."""

    path: str
    message_count: int = 0
    start_ns: int = INT64_MAX
    end_ns: int = 0

    def add(self, log_time_ns: int) -> None:
        self.message_count += 1
        self.start_ns = min(self.start_ns, log_time_ns)
        self.end_ns = max(self.end_ns, log_time_ns)

    @property
    def duration_ns(self) -> int:
        return self.end_ns - self.start_ns if self.message_count else 0


def ros_distro() -> str:
    return os.environ.get("ROS_DISTRO") or "jazzy"


def bag_information(topics: Iterable[TopicInfo], files: Sequence[FileInfo],
                    custom_data: Mapping[str, str] | None = None, distro: str | None = None) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping (version 9) of a bag."""
    topics = list(topics)
    counted = [f for f in files if f.message_count]
    start = min((f.start_ns for f in counted), default=INT64_MAX)
    end = max((f.end_ns for f in counted), default=start)
    return {
        "version": METADATA_VERSION,
        "storage_identifier": STORAGE_ID,
        "duration": {"nanoseconds": end - start if counted else 0},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": sum(t.message_count for t in topics),
        "topics_with_message_count": [
            {"topic_metadata": {"name": t.name, "type": t.type_name,
                                "serialization_format": t.serialization_format,
                                "offered_qos_profiles": parse_qos_yaml(t.qos_yaml),
                                "type_description_hash": t.type_hash},
             "message_count": t.message_count}
            for t in topics],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [f.path for f in files],
        "files": [{"path": f.path, "starting_time": {"nanoseconds_since_epoch": f.start_ns},
                   "duration": {"nanoseconds": f.duration_ns}, "message_count": f.message_count}
                  for f in files],
        "custom_data": dict(custom_data) if custom_data else None,
        "ros_distro": distro or ros_distro(),
    }


def _write_metadata_file(directory: Path, info: Mapping[str, Any]) -> None:
    tmp = directory / f".{METADATA_FILE}.tmp"
    tmp.write_text(_dump({"rosbag2_bagfile_information": dict(info)}), encoding="utf-8")
    os.replace(tmp, directory / METADATA_FILE)


def read_metadata(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping of a bag directory; BagError if missing or invalid."""
    path = Path(directory) / METADATA_FILE
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BagError(f"{path} is missing (if the recorder was killed: ./quadmanip bag repair "
                       f"{directory})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BagError(f"cannot read {path}: {exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise BagError(f"{path} is not valid YAML: {exc}") from None
    info = data.get("rosbag2_bagfile_information") if isinstance(data, dict) else None
    if not isinstance(info, dict):
        raise BagError(f"{path} has no rosbag2_bagfile_information mapping")
    for key, kind in (("version", int), ("storage_identifier", str), ("relative_file_paths", list),
                      ("topics_with_message_count", list), ("message_count", int)):
        if not isinstance(info.get(key), kind):
            raise BagError(f"{path}: key {key!r} missing or not a {kind.__name__}")
    if not 1 <= info["version"] <= METADATA_VERSION:
        raise BagError(f"{path}: rosbag2 metadata version {info['version']} is not supported "
                       f"(1..{METADATA_VERSION})")
    if info["storage_identifier"] != STORAGE_ID:
        raise BagError(f"{path}: storage {info['storage_identifier']!r} is not supported (only mcap)")
    return info


def _topics_from_metadata(info: Mapping[str, Any], where: Path) -> dict[str, TopicInfo]:
    topics: dict[str, TopicInfo] = {}
    for entry in info["topics_with_message_count"]:
        try:
            meta = entry["topic_metadata"]
            qos = meta.get("offered_qos_profiles", "")
            topics[meta["name"]] = TopicInfo(
                name=str(meta["name"]), type_name=str(meta["type"]),
                qos_yaml=qos if isinstance(qos, str) else qos_yaml_from_dicts(qos),
                type_hash=str(meta.get("type_description_hash", "") or ""),
                message_count=int(entry["message_count"]),
                serialization_format=str(meta.get("serialization_format", SERIALIZATION_FORMAT)))
        except (KeyError, TypeError, ValueError) as exc:
            raise BagError(f"{where}: malformed topics_with_message_count entry {entry!r}: {exc}") from None
    return topics


def qos_yaml_from_dicts(profiles: Sequence[Mapping[str, Any]]) -> str:
    return _dump([dict(p) for p in profiles]).rstrip("\n") if profiles else ""


# -------------------------------------------------------------------------------------------- writer


def mcap_file_name(directory: Path, index: int = 0) -> str:
    return f"{directory.name}_{index}.mcap"


class BagWriter:
    """Writes one rosbag2 directory with a single MCAP file. Not thread safe; use from one thread.

    :param directory: the bag directory; created, must not exist or be empty.
    :param chunk_size: bytes of (uncompressed) message data after which a chunk is written.
    :param chunk_duration_ns: log-time span after which a chunk is written (default 0.5 s).
    :param chunk_wall_s: wall-clock age after which an open chunk is written, checked on every
        ``write`` and ``flush_due``; None disables it.
    :param compression: chunk compression, ``'zstd'`` or ``'none'`` (``'lz4'`` also works).
    :param custom_data: string key/values for metadata.yaml ``custom_data``.
    :param pack_indexes: keep the chunk indexes as record bytes (:class:`_PackedRecords`); False
        keeps the ``mcap`` library's objects (the same file; for the test that compares them).
    :param fast_messages: append messages with :class:`_FastMessages`; False uses the ``mcap``
        library's ``add_message`` (the same file; for the test that compares them).
    """

    def __init__(self, directory: str | os.PathLike[str], *, chunk_size: int = 1024 * 1024,
                 chunk_duration_ns: int = 500_000_000, chunk_wall_s: float | None = 0.5,
                 compression: str = "zstd", custom_data: Mapping[str, str] | None = None,
                 pack_indexes: bool = True, fast_messages: bool = True):
        if compression not in _COMPRESSION:
            raise BagError(f"compression {compression!r} is not one of {sorted(_COMPRESSION)}")
        if chunk_size <= 0 or chunk_duration_ns <= 0 or (chunk_wall_s is not None and chunk_wall_s <= 0):
            raise BagError("chunk_size, chunk_duration_ns and chunk_wall_s must be positive")
        self.directory = Path(directory)
        if self.directory.exists() and (not self.directory.is_dir() or any(self.directory.iterdir())):
            raise BagError(f"bag directory {self.directory} already exists and is not empty; "
                           "a bag is never overwritten")
        self.custom_data = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self._chunk_size = chunk_size
        self._chunk_duration_ns = chunk_duration_ns
        self._chunk_wall_s = chunk_wall_s
        self._file = FileInfo(mcap_file_name(self.directory))
        self.path = self.directory / self._file.path
        self.topics: dict[str, TopicInfo] = {}
        self._channel_ids: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._chunk_bytes = 0
        self._chunk_min = INT64_MAX
        self._chunk_max = -1
        self._chunk_opened = 0.0
        self._closed = False
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._stream = open(self.path, "xb")
        except OSError as exc:
            raise BagError(f"cannot create {self.path}: {exc}") from None
        self._mcap = _McapWriter(self._stream, chunk_size=2**62, compression=_COMPRESSION[compression],
                                 index_types=IndexType.ALL, enable_crcs=True)
        self._chunk_indexes = _PackedRecords.install(self._mcap) if pack_indexes else None
        self._fast = _FastMessages.install(self._mcap) if fast_messages else None
        self._add_message = self._fast.add if self._fast is not None else self._mcap.add_message
        self._mcap.start(profile=PROFILE, library=LIBRARY)
        self._write_rosbag2_record()
        self._mcap.flush()

    # -- topics and messages

    def add_topic(self, name: str, type_name: str, qos_yaml: str | None = None, *,
                  definition: MessageDefinition | None = None) -> TopicInfo:
        """Declare a topic (before its first message). ``qos_yaml``: offered_qos_profiles string."""
        self._check_open()
        if not name.startswith("/"):
            raise BagError(f"topic name {name!r} is not fully qualified (must start with '/')")
        if name in self.topics:
            raise BagError(f"topic {name} is already in the bag")
        try:
            full = full_type_name(type_name)
            if definition is None:
                definition = message_definition(full)
        except DefinitionError as exc:
            raise BagError(f"topic {name}: {exc}") from None
        qos = qos_yaml if qos_yaml is not None else _qos_yaml()
        parse_qos_yaml(qos)  # refuse a malformed profile now, not when the bag is read
        schema_id = self._schema_ids.get(full)
        if schema_id is None:
            schema_id = self._mcap.register_schema(full, definition.encoding, definition.text.encode())
            self._schema_ids[full] = schema_id
        self._channel_ids[name] = self._mcap.register_channel(
            name, SERIALIZATION_FORMAT, schema_id,
            {"offered_qos_profiles": qos, "topic_type_hash": definition.type_hash})
        info = TopicInfo(name, full, qos, definition.type_hash)
        self.topics[name] = info
        return info

    def write(self, topic: str, data: bytes | bytearray | memoryview, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one CDR-serialised message; log time = receive time (ns), as rosbag2 records it."""
        self._check_open()
        channel_id = self._channel_ids.get(topic)
        if channel_id is None:
            raise BagError(f"topic {topic} was not added to the bag")
        if not 0 <= log_time_ns <= INT64_MAX:
            raise BagError(f"log time {log_time_ns} of a message on {topic} is out of range")
        if self._chunk_bytes and (max(self._chunk_max, log_time_ns) - min(self._chunk_min, log_time_ns)
                                  >= self._chunk_duration_ns):
            self.flush()
        if not self._chunk_bytes:
            self._chunk_opened = time.monotonic()
        payload = data if isinstance(data, bytes) else bytes(data)
        self._add_message(channel_id, log_time_ns, payload,
                          log_time_ns if publish_time_ns is None else publish_time_ns)
        self._chunk_bytes += len(payload) + _MESSAGE_OVERHEAD
        self._chunk_min = min(self._chunk_min, log_time_ns)
        self._chunk_max = max(self._chunk_max, log_time_ns)
        self.topics[topic].message_count += 1
        self._file.add(log_time_ns)
        if self._chunk_bytes >= self._chunk_size:
            self.flush()
        else:
            self.flush_due()

    def flush_due(self) -> bool:
        """Write the open chunk if it is older than ``chunk_wall_s``; call it periodically when idle."""
        if (self._chunk_bytes and self._chunk_wall_s is not None and not self._closed
                and time.monotonic() - self._chunk_opened >= self._chunk_wall_s):
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Write the open chunk (if any) and hand everything to the OS."""
        self._check_open()
        self._mcap.flush()
        self._chunk_bytes = 0
        self._chunk_min = INT64_MAX
        self._chunk_max = -1

    # -- lifecycle

    @property
    def message_count(self) -> int:
        return self._file.message_count

    def counts(self) -> dict[str, int]:
        """Messages written per topic."""
        return {name: t.message_count for name, t in self.topics.items()}

    def information(self) -> dict[str, Any]:
        """The metadata.yaml content for what has been written so far."""
        return bag_information(self.topics.values(), [self._file], self.custom_data)

    def close(self) -> dict[str, Any]:
        """Finish the MCAP file (summary, footer) and write metadata.yaml; idempotent."""
        if self._closed:
            return self.information()
        self.flush()
        self._write_rosbag2_record()
        self._mcap.finish()
        self._stream.close()
        self._closed = True
        info = self.information()
        _write_metadata_file(self.directory, info)
        return info

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"bag {self.directory} is already closed")

    def _write_rosbag2_record(self) -> None:
        self._mcap.add_metadata("rosbag2", {"serialized_metadata": _dump(self.information())})


# -------------------------------------------------------------------------------------------- reader


class BagMessage(NamedTuple):
    topic: str
    log_time_ns: int
    data: bytes


def _check_complete(path: Path) -> None:
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(max(0, size - 8))
            tail = f.read(8)
    except FileNotFoundError:
        raise BagError(f"bag file {path} is missing") from None
    except OSError as exc:
        raise BagError(f"cannot read {path}: {exc}") from None
    if head != MCAP_MAGIC:
        raise BagError(f"{path} is not an MCAP file (bad magic)")
    if size < 8 + 9 + 20 + 8 or tail != MCAP_MAGIC:
        raise BagError(f"{path} is truncated (no MCAP footer): the writer did not finish; "
                       f"run ./quadmanip bag repair {path.parent}")


class BagReader:
    """Reads a rosbag2 MCAP directory written by :class:`BagWriter` or ``ros2 bag record -s mcap``."""

    def __init__(self, directory: str | os.PathLike[str]):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise BagError(f"bag directory {self.directory} does not exist")
        self.metadata = read_metadata(self.directory)
        self.topics = _topics_from_metadata(self.metadata, self.directory / METADATA_FILE)
        self.paths = [self.directory / p for p in self.metadata["relative_file_paths"]]
        for path in self.paths:
            _check_complete(path)
        self._schemas: dict[str, str] | None = None

    @property
    def message_count(self) -> int:
        return int(self.metadata["message_count"])

    @property
    def start_time_ns(self) -> int:
        return int(self.metadata.get("starting_time", {}).get("nanoseconds_since_epoch", 0))

    @property
    def duration_ns(self) -> int:
        return int(self.metadata.get("duration", {}).get("nanoseconds", 0))

    @property
    def types(self) -> dict[str, str]:
        """Topic name -> ``pkg/msg/Type``."""
        return {name: t.type_name for name, t in self.topics.items()}

    def definitions(self) -> dict[str, str]:
        """``pkg/msg/Type`` -> full definition text, from the schemas embedded in the files."""
        if self._schemas is None:
            out: dict[str, str] = {}
            for path in self.paths:
                with self._open(path) as (_, summary):
                    for schema in summary.schemas.values():
                        out.setdefault(schema.name, schema.data.decode("utf-8", "replace"))
            self._schemas = out
        return dict(self._schemas)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Messages in file order (the order they were written): (topic, log_time_ns, cdr bytes)."""
        wanted = None if topics is None else set(topics)
        if wanted is not None and (unknown := wanted - set(self.topics)):
            raise BagError(f"topics {sorted(unknown)} are not in bag {self.directory}")
        for path in self.paths:
            with self._open(path) as (reader, _):
                it = reader.iter_messages(topics=wanted, log_time_order=False)
                while True:
                    try:
                        _, channel, message = next(it)
                    except StopIteration:
                        break
                    except Exception as exc:  # the mcap library raises many kinds on corrupt data
                        raise BagError(f"{path} is corrupt: {type(exc).__name__}: {exc}; try "
                                       f"./quadmanip bag repair {self.directory}") from None
                    yield BagMessage(channel.topic, message.log_time, message.data)

    def __iter__(self) -> Iterator[BagMessage]:
        return self.messages()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    @staticmethod
    @contextmanager
    def _open(path: Path) -> Iterator[tuple[Any, Any]]:
        try:
            stream = open(path, "rb")
        except OSError as exc:
            raise BagError(f"cannot open {path}: {exc}") from None
        with stream:
            try:
                reader = make_reader(stream, validate_crcs=True)
                summary = reader.get_summary()
            except Exception as exc:  # the mcap library raises many kinds on corrupt data
                raise BagError(f"{path}: unreadable MCAP summary ({type(exc).__name__}: {exc})") from None
            if summary is None:
                raise BagError(f"{path} has no MCAP summary section")
            yield reader, summary


# -------------------------------------------------------------------------------------------- repair


@dataclass
class RepairReport:
    """What :func:`repair` found and did."""

    directory: Path
    message_count: int
    topic_counts: dict[str, int]
    files: list[str]
    rewritten: list[str] = field(default_factory=list)   # files that were incomplete and rebuilt
    problems: list[str] = field(default_factory=list)    # why each rebuilt file stopped being readable
    dropped_bytes: int = 0                               # bytes of rebuilt files past the readable part


@dataclass
class _Scan:
    topics: dict[str, TopicInfo]
    file: FileInfo
    rosbag2: dict[str, Any] | None
    complete: bool       # footer reached, every record readable, every chunk CRC correct
    problem: str = ""
    dropped_bytes: int = 0


def _parse_serialized(record: Metadata) -> dict[str, Any] | None:
    try:
        data = yaml.safe_load(record.metadata.get("serialized_metadata", ""))
    except yaml.YAMLError:
        return None
    return data if isinstance(data, dict) else None


class _Copier:
    """Takes the records of one MCAP file in order; counts them and, given a stream, copies them."""

    def __init__(self, rel: str, out: IO[bytes] | None):
        self.out = out
        self.writer: _McapWriter | None = None
        self.topics: dict[str, TopicInfo] = {}
        self.file = FileInfo(rel)
        self.rosbag2: dict[str, Any] | None = None
        self._schemas: dict[int, Schema] = {}
        self._schema_ids: dict[int, int] = {}
        self._channel_ids: dict[int, int] = {}
        self._channel_topics: dict[int, str] = {}

    def start(self, header: Header) -> None:
        if self.out is not None:
            self.writer = _McapWriter(self.out, chunk_size=2**62, compression=CompressionType.ZSTD,
                                      enable_crcs=True)
            self.writer.start(profile=header.profile, library=header.library)

    def end_chunk(self) -> None:
        if self.writer is not None:
            self.writer.flush()  # one chunk out for one chunk in

    def finish(self) -> None:
        if self.writer is not None:
            self.writer.finish()

    def take(self, record: Any) -> None:
        w = self.writer
        if isinstance(record, Schema):
            if record.id not in self._schemas:
                self._schemas[record.id] = record
                if w is not None:
                    self._schema_ids[record.id] = w.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id in self._channel_topics:
                return
            schema = self._schemas.get(record.schema_id)
            if record.schema_id and schema is None:
                raise ValueError(f"channel {record.topic} refers to unknown schema {record.schema_id}")
            self._channel_topics[record.id] = record.topic
            if w is not None:
                self._channel_ids[record.id] = w.register_channel(
                    record.topic, record.message_encoding, self._schema_ids.get(record.schema_id, 0),
                    dict(record.metadata))
            self.topics.setdefault(record.topic, TopicInfo(
                record.topic, schema.name if schema else "", record.metadata.get("offered_qos_profiles", ""),
                record.metadata.get("topic_type_hash", ""), 0, record.message_encoding))
        elif isinstance(record, Message):
            topic = self._channel_topics.get(record.channel_id)
            if topic is None:
                raise ValueError(f"message on unknown channel {record.channel_id}")
            if w is not None:
                w.add_message(self._channel_ids[record.channel_id], record.log_time, record.data,
                              record.publish_time, record.sequence)
            self.topics[topic].message_count += 1
            self.file.add(record.log_time)
        elif isinstance(record, Metadata):
            if record.name == "rosbag2":
                self.rosbag2 = _parse_serialized(record) or self.rosbag2
            if w is not None:
                w.add_metadata(record.name, dict(record.metadata))


def _scan(path: Path, rel: str, out: IO[bytes] | None = None) -> _Scan:
    """Read ``path`` linearly up to its end or its first damaged record (a damaged chunk counts as one
    record: it is decoded and CRC-checked before any of its messages is taken); with ``out``, write
    every readable record to a new, finished MCAP file."""
    size = path.stat().st_size
    copier = _Copier(rel, out)
    complete = False
    problem = ""
    good = 0  # end of the last record read completely
    with open(path, "rb") as src:
        records = StreamReader(src, emit_chunks=True, validate_crcs=True, record_size_limit=size).records
        try:
            first = next(records)
            if not isinstance(first, Header):
                raise BagError(f"{path}: the first MCAP record is not a header")
            if first.profile != PROFILE:
                raise BagError(f"{path}: MCAP profile {first.profile!r} is not {PROFILE!r}")
        except BagError:
            raise
        except Exception as exc:  # the mcap library raises many kinds on damaged data
            raise BagError(f"{path} has no readable MCAP header ({type(exc).__name__}): "
                           "nothing to repair") from None
        copier.start(first)
        good = src.tell()
        try:
            for record in records:
                if isinstance(record, Chunk):
                    for inner in breakup_chunk(record, validate_crc=True):
                        copier.take(inner)
                    copier.end_chunk()
                elif isinstance(record, Footer):
                    complete = True
                else:
                    copier.take(record)
                good = src.tell()
        except (EndOfFile, struct.error):
            problem = f"truncated: readable up to byte {good} of {size}"
        except Exception as exc:  # corrupt: keep what was read before it
            problem = f"damaged record after byte {good} of {size} ({type(exc).__name__}: {exc})"
    copier.finish()
    if not complete and not problem:
        problem = f"no footer: readable up to byte {good} of {size}"
    return _Scan(copier.topics, copier.file, copier.rosbag2, complete and not problem, problem,
                 0 if complete and not problem else size - good)


_INDEX = re.compile(r"_(\d+)\.mcap$")


def _mcap_files(directory: Path) -> list[str]:
    try:
        listed = read_metadata(directory)["relative_file_paths"]
        if listed and all((directory / p).is_file() for p in listed):
            return [str(p) for p in listed]
    except BagError:
        pass
    found = [p.name for p in directory.glob("*.mcap") if p.is_file()]
    return sorted(found, key=lambda n: (int(m.group(1)) if (m := _INDEX.search(n)) else math.inf, n))


def repair(directory: str | os.PathLike[str], *, keep_damaged: bool = True) -> RepairReport:
    """Rebuild metadata.yaml of a bag from its .mcap files, e.g. after the recorder was SIGKILLed.

    Every file is read linearly (the mcap stream reader, chunk CRCs checked). One that reads cleanly to
    its footer is only counted. One that does not (cut off by a SIGKILL, or damaged) is read up to its
    first damaged record, and what was readable is written to a new, finished file under the same name,
    so that every MCAP reader opens it (rosbags needs the footer); the original is kept as
    ``<name>.damaged`` unless ``keep_damaged`` is False. Counts in the new metadata.yaml are the
    records actually readable.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise BagError(f"bag directory {directory} does not exist")
    names = _mcap_files(directory)
    if not names:
        raise BagError(f"{directory} holds no .mcap file: nothing to repair")
    scans: list[_Scan] = []
    report = RepairReport(directory, 0, {}, names)
    for name in names:
        path = directory / name
        scan = _scan(path, name)
        if not scan.complete:
            tmp = directory / f".{name}.repair"
            try:
                with open(tmp, "wb") as out:
                    scan = _scan(path, name, out)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
            if keep_damaged:
                os.replace(path, directory / f"{name}.damaged")
            os.replace(tmp, path)
            report.rewritten.append(name)
            report.problems.append(f"{name}: {scan.problem}")
            report.dropped_bytes += scan.dropped_bytes
        scans.append(scan)
    topics: dict[str, TopicInfo] = {}
    for scan in scans:
        for name, t in scan.topics.items():
            if name in topics:
                topics[name].message_count += t.message_count
            else:
                topics[name] = TopicInfo(t.name, t.type_name, t.qos_yaml, t.type_hash, t.message_count,
                                         t.serialization_format)
    stored = next((s.rosbag2 for s in reversed(scans) if s.rosbag2), None) or {}
    custom = stored.get("custom_data") if isinstance(stored.get("custom_data"), dict) else None
    distro = stored.get("ros_distro") if isinstance(stored.get("ros_distro"), str) else None
    info = bag_information(topics.values(), [s.file for s in scans], custom, distro)
    _write_metadata_file(directory, info)
    report.message_count = info["message_count"]
    report.topic_counts = {name: t.message_count for name, t in topics.items()}
    return report


__all__ = [
    "BagError", "BagMessage", "BagReader", "BagWriter", "DEFAULT_QOS", "Duration", "FileInfo",
    "INFINITE", "QosProfile", "RepairReport", "TopicInfo", "bag_information", "parse_qos_yaml",
    "qos_yaml", "read_metadata", "repair",
]
