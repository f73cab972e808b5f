"""Chunk-level access to a bag's MCAP files, with numpy instead of one Python object per message.

:func:`read_raw` gathers the CDR bytes of some topics: per chunk it decompresses once (CRC checked),
finds the topics' messages through the chunk's message indexes (or, without them, by walking the
chunk's records) and copies their bytes out with one numpy gather. A file without chunk indexes is read
through :meth:`.bagfile.BagReader.messages`.

:func:`copy_with` writes a new bag directory whose MCAP file holds every chunk of the source verbatim
(compressed bytes, message indexes and all: no message is re-parsed) and, after each, a new chunk with
the added topics' messages of that chunk's time span; schemas, channels, statistics, chunk and
metadata indexes, the two ``rosbag2`` metadata records and ``metadata.yaml`` are written as
:class:`.bagfile.BagWriter` writes them. Sources it cannot copy that way (several files, messages or
attachments outside chunks, chunks without message indexes, an added topic that is already in the
bag) raise :class:`CopyUnsupported` before anything is written; the caller copies message by message.

Plain Python on numpy, zstandard and lz4 (what the mcap library uses); no rclpy.
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Iterable, Mapping, Sequence

import numpy as np
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.records import (Channel, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex, Schema,
                          Statistics, SummaryOffset)

from .bagfile import (LIBRARY, MCAP_MAGIC, METADATA_FILE, PROFILE, SERIALIZATION_FORMAT, BagError, BagReader,
                      FileInfo, TopicInfo, _dump, _write_metadata_file, bag_information, mcap_file_name, qos_yaml)
from .definitions import MessageDefinition

__all__ = ["CopyUnsupported", "NewTopic", "RawMessages", "copy_with", "read_raw"]

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 1, 2, 3, 4, 5, 6, 7
OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX, OP_STATISTICS, OP_METADATA = 8, 9, 10, 11, 12
OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 13, 14, 15
_MSG_HEADER = 1 + 8 + 2 + 4 + 8 + 8          # opcode, length, channel, sequence, log time, publish time
_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])


class CopyUnsupported(BagError):
    """The source cannot be copied chunk by chunk; the message says why."""


# ------------------------------------------------------------------------------------------ read


@dataclass
class RawMessages:
    """The messages of one topic in file order: message i is ``rows[i, :length[i]]``."""

    topic: str
    log_time_ns: np.ndarray      # (N,) int64
    rows: np.ndarray             # (N, longest) uint8, zero padded
    length: np.ndarray           # (N,) int64

    def __len__(self) -> int:
        return int(self.length.shape[0])

    def message(self, i: int) -> bytes:
        return self.rows[i, :int(self.length[i])].tobytes()


@dataclass
class _Parts:
    log: list[np.ndarray] = field(default_factory=list)
    rows: list[np.ndarray] = field(default_factory=list)
    length: list[np.ndarray] = field(default_factory=list)

    def add(self, log: np.ndarray, rows: np.ndarray, length: np.ndarray) -> None:
        self.log.append(log)
        self.rows.append(rows)
        self.length.append(length)

    def finish(self, topic: str) -> RawMessages:
        if not self.log:
            z = np.zeros(0, np.int64)
            return RawMessages(topic, z, np.zeros((0, 0), np.uint8), z)
        width = max(r.shape[1] for r in self.rows)
        rows = [r if r.shape[1] == width else np.pad(r, ((0, 0), (0, width - r.shape[1]))) for r in self.rows]
        return RawMessages(topic, np.concatenate(self.log), np.concatenate(rows), np.concatenate(self.length))


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame
        return lz4.frame.decompress(data)
    raise ValueError(f"chunk compression {compression!r} is not supported")


@dataclass(frozen=True)
class _Chunk:
    start_time: int
    end_time: int
    uncompressed_size: int
    crc: int
    compression: str
    compressed: bytes

    def records(self, at: int) -> bytes:
        """The uncompressed records, size and CRC checked (``at``: the chunk's byte offset, for errors)."""
        records = _decompress(self.compression, self.compressed, self.uncompressed_size)
        if len(records) != self.uncompressed_size:
            raise ValueError(f"chunk at byte {at}: {len(records)} bytes uncompressed, "
                             f"{self.uncompressed_size} announced")
        if self.crc and zlib.crc32(records) != self.crc:
            raise ValueError(f"chunk at byte {at}: CRC mismatch")
        return records


def _parse_chunk(raw: bytes, at: int) -> _Chunk:
    """A whole Chunk record (opcode, length, content) read from byte ``at`` of its file."""
    if len(raw) < 9 + 40 or raw[0] != OP_CHUNK:
        raise ValueError(f"no chunk record at byte {at}")
    (length,) = struct.unpack_from("<Q", raw, 1)
    if 9 + length > len(raw):
        raise ValueError(f"chunk at byte {at} is longer than its index says")
    t0, t1, usize, crc, clen = struct.unpack_from("<QQQII", raw, 9)
    pos = 9 + 32
    compression = raw[pos:pos + clen].decode()
    pos += clen
    (rlen,) = struct.unpack_from("<Q", raw, pos)
    pos += 8
    if pos + rlen > 9 + length:
        raise ValueError(f"chunk at byte {at}: records run past the record")
    return _Chunk(t0, t1, usize, crc, compression, raw[pos:pos + rlen])


def _chunk_records(f: IO[bytes], ci: ChunkIndex) -> bytes:
    """The uncompressed records of the chunk that ``ci`` points at (CRC checked)."""
    f.seek(ci.chunk_start_offset)
    raw = f.read(ci.chunk_length)
    if len(raw) != ci.chunk_length:
        raise ValueError(f"chunk at byte {ci.chunk_start_offset} is cut off")
    return _parse_chunk(raw, ci.chunk_start_offset).records(ci.chunk_start_offset)


def _index_offsets(f: IO[bytes], ci: ChunkIndex, channels: Iterable[int]) -> dict[int, np.ndarray]:
    """Record offsets (in the uncompressed chunk) of the messages of ``channels``, from the message indexes."""
    out: dict[int, np.ndarray] = {}
    for cid in channels:
        at = ci.message_index_offsets[cid]
        f.seek(at)
        head = f.read(15)
        if len(head) != 15 or head[0] != OP_MESSAGE_INDEX:
            raise ValueError(f"no message index record at byte {at}")
        length, channel, rlen = struct.unpack_from("<QHI", head, 1)
        if channel != cid or rlen % 16 or rlen + 6 > length:
            raise ValueError(f"message index at byte {at} is malformed")
        entries = np.frombuffer(f.read(rlen), dtype=_INDEX_ENTRY)
        if entries.shape[0] * 16 != rlen:
            raise ValueError(f"message index at byte {at} is cut off")
        out[cid] = np.sort(entries["offset"].astype(np.int64))
    return out


def _scan_offsets(records: bytes, channels: set[int]) -> dict[int, np.ndarray]:
    """Record offsets of the messages of ``channels``, walking the chunk's records."""
    found: dict[int, list[int]] = {c: [] for c in channels}
    pos, n, unpack = 0, len(records), struct.unpack_from
    while pos < n:
        op, length = unpack("<BQ", records, pos)
        if op == OP_MESSAGE:
            (cid,) = unpack("<H", records, pos + 9)
            if cid in found:
                found[cid].append(pos)
        pos += 9 + length
    if pos != n:
        raise ValueError("the last record of a chunk runs past its end")
    return {c: np.asarray(v, dtype=np.int64) for c, v in found.items()}


def _gather(buf: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """(n, longest) uint8: row i = buf[starts[i]:starts[i]+lengths[i]], zero padded."""
    n = starts.shape[0]
    width = int(lengths.max()) if n else 0
    if n == 0 or width == 0:
        return np.zeros((n, width), np.uint8)
    if int(starts.max()) + width > buf.shape[0]:
        buf = np.concatenate([buf, np.zeros(width, np.uint8)])
    rows = np.lib.stride_tricks.sliding_window_view(buf, width)[starts]
    if not (lengths == width).all():
        rows[np.arange(width)[None, :] >= lengths[:, None]] = 0
    return rows


def _u64(buf: np.ndarray, at: np.ndarray) -> np.ndarray:
    return buf[at[:, None] + np.arange(8)].view("<u8").ravel()


def _messages_at(buf: np.ndarray, offsets: np.ndarray, cid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(log times, data starts, data lengths) of the Message records at ``offsets``; checked."""
    if offsets.size == 0:
        z = np.zeros(0, np.int64)
        return z, z, z
    if offsets.min() < 0 or offsets.max() + _MSG_HEADER > buf.shape[0]:
        raise ValueError("a message index points outside its chunk")
    if not (buf[offsets] == OP_MESSAGE).all():
        raise ValueError("a message index points at a record that is not a message")
    length = _u64(buf, offsets + 1).astype(np.int64)
    channel = buf[offsets[:, None] + np.array([9, 10])].view("<u2").ravel()
    if not (channel == cid).all():
        raise ValueError("a message index points at a message of another channel")
    if (length < _MSG_HEADER - 9).any() or (offsets + 9 + length > buf.shape[0]).any():
        raise ValueError("a message record runs past the end of its chunk")
    log = _u64(buf, offsets + 15).astype(np.int64)
    return log, offsets + _MSG_HEADER, length - (_MSG_HEADER - 9)


def read_raw(reader: BagReader, topics: Iterable[str]) -> dict[str, RawMessages]:
    """The CDR bytes of ``topics`` (each in file order), chunk by chunk. BagError naming the file
    for anything unreadable."""
    wanted = list(dict.fromkeys(topics))
    if unknown := [t for t in wanted if t not in reader.topics]:
        raise BagError(f"topics {sorted(unknown)} are not in bag {reader.directory}")
    parts = {t: _Parts() for t in wanted}
    summaries = []
    for path in reader.paths:
        with reader._open(path) as (_, summary):
            summaries.append(summary)
    if not all(s.chunk_indexes for s in summaries):     # not chunked: the mcap library's linear reader
        for topic, log, raw in reader.messages(wanted):
            parts[topic].add(np.array([log], np.int64), np.frombuffer(raw, np.uint8)[None, :],
                             np.array([len(raw)], np.int64))
    else:
        for path, summary in zip(reader.paths, summaries):
            _read_chunks(reader, path, summary, parts)
    return {t: p.finish(t) for t, p in parts.items()}


def _read_chunks(reader: BagReader, path: Path, summary, parts: Mapping[str, _Parts]) -> None:
    by_channel = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in parts}
    try:
        with open(path, "rb") as f:
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                indexed = set(ci.message_index_offsets)
                cids = indexed & set(by_channel) if indexed else set(by_channel)
                if not cids:
                    continue
                records = _chunk_records(f, ci)
                offsets = _index_offsets(f, ci, cids) if indexed else _scan_offsets(records, cids)
                buf = np.frombuffer(records, np.uint8)
                for cid, offs in offsets.items():
                    log, start, length = _messages_at(buf, offs, cid)
                    parts[by_channel[cid]].add(log, _gather(buf, start, length), length)
    except (ValueError, OSError, struct.error, KeyError, UnicodeDecodeError, IndexError) as exc:
        raise BagError(f"{path} is corrupt: {exc}; try ./quadmanip bag repair {reader.directory}") from None
    except Exception as exc:  # zstandard / lz4 raise their own kinds on damaged data
        raise BagError(f"{path} is corrupt: {type(exc).__name__}: {exc}; try ./quadmanip bag repair "
                       f"{reader.directory}") from None


# ------------------------------------------------------------------------------------------ copy


@dataclass
class NewTopic:
    """A topic to add: fixed-size CDR messages (one row each) and their log times (non-decreasing)."""

    name: str
    definition: MessageDefinition
    log_time_ns: np.ndarray      # (N,) int64
    data: np.ndarray             # (N, L) uint8
    qos: str = ""                # offered_qos_profiles YAML (default: the suite's profile)

    def __post_init__(self) -> None:
        self.log_time_ns = np.asarray(self.log_time_ns, dtype=np.int64)
        self.data = np.ascontiguousarray(self.data, dtype=np.uint8)
        if self.data.ndim != 2 or self.data.shape[0] != self.log_time_ns.shape[0]:
            raise ValueError(f"topic {self.name}: data must be (N, L) with N log times")
        if self.log_time_ns.size and (np.diff(self.log_time_ns) < 0).any():
            raise ValueError(f"topic {self.name}: log times must not decrease")
        self.qos = self.qos or qos_yaml()


@dataclass
class _Source:
    header: Header
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    layout: list[tuple[int, int, int]]     # top-level records of the data section: (opcode, start, end)
    indexed_channels: set[int]             # channel ids of the message index records


def _walk(path: Path) -> _Source:
    """Check that ``path`` can be copied chunk by chunk; its header, schemas, channels, record layout."""
    try:
        with open(path, "rb") as f:
            size = f.seek(0, 2)
            f.seek(0)
            if f.read(8) != MCAP_MAGIC:
                raise BagError(f"{path} is not an MCAP file (bad magic)")
            layout: list[tuple[int, int, int]] = []
            pos = 8
            header: Header | None = None
            indexed: set[int] = set()
            last_chunk_indexed = True
            while True:
                f.seek(pos)
                head = f.read(9)
                if len(head) != 9:
                    raise BagError(f"{path}: the data section ends without a DataEnd record")
                op, length = struct.unpack("<BQ", head)
                end = pos + 9 + length
                if end > size:
                    raise BagError(f"{path}: a record at byte {pos} runs past the end of the file")
                if op == OP_HEADER:
                    header = Header.read(ReadDataStream(f))
                elif op in (OP_MESSAGE, OP_ATTACHMENT):
                    raise CopyUnsupported(f"{path}: {'messages' if op == OP_MESSAGE else 'attachments'} "
                                          "outside chunks")
                elif op == OP_CHUNK:
                    if not last_chunk_indexed:
                        raise CopyUnsupported(f"{path}: a chunk without message indexes")
                    last_chunk_indexed = False
                elif op == OP_MESSAGE_INDEX:
                    last_chunk_indexed = True
                    indexed.add(struct.unpack("<H", f.read(2))[0])
                elif op == OP_DATA_END:
                    break
                layout.append((op, pos, end))
                pos = end
            if not last_chunk_indexed:
                raise CopyUnsupported(f"{path}: a chunk without message indexes")
    except OSError as exc:
        raise BagError(f"cannot read {path}: {exc}") from None
    if header is None:
        raise BagError(f"{path} has no MCAP header")
    return _Source(header, {}, {}, layout, indexed)


def _topic_info(channel: Channel, schemas: Mapping[int, Schema], count: int) -> TopicInfo:
    schema = schemas.get(channel.schema_id)
    return TopicInfo(channel.topic, schema.name if schema else "", channel.metadata.get("offered_qos_profiles", ""),
                     channel.metadata.get("topic_type_hash", ""), count, channel.message_encoding)


class _Out:
    """The output stream with the record builder, offsets and the indexes for the summary."""

    def __init__(self, f: IO[bytes]):
        self.f = f
        self.b = RecordBuilder()
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.counts: dict[int, int] = {}
        self.start = 2**63 - 1
        self.end = 0

    def flush(self) -> None:
        self.f.write(self.b.end())

    def tell(self) -> int:
        return self.f.tell() + self.b.count

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        self.flush()
        at = self.f.tell()
        Metadata(name=name, metadata=dict(data)).write(self.b)
        self.metadata_indexes.append(MetadataIndex(offset=at, length=self.b.count, name=name))
        self.flush()

    def time_span(self, start: int, end: int) -> None:
        self.start, self.end = min(self.start, start), max(self.end, end)


def _copy_chunk(out: _Out, src: IO[bytes], start: int, end: int, indexes: list[tuple[int, int]]) -> None:
    """One source chunk and its message index records, byte for byte (the chunk CRC checked); its
    ChunkIndex from their headers."""
    out.flush()
    src.seek(start)
    raw = src.read(end - start)
    chunk = _parse_chunk(raw, start)
    chunk.records(start)
    chunk_at = out.f.tell()
    out.f.write(raw)
    offsets: dict[int, int] = {}
    index_at = out.f.tell()
    count = 0
    for s, e in indexes:
        src.seek(s)
        rec = src.read(e - s)
        if len(rec) < 15 or rec[0] != OP_MESSAGE_INDEX:
            raise ValueError(f"no message index record at byte {s}")
        _, channel, rlen = struct.unpack_from("<QHI", rec, 1)
        offsets[channel] = out.f.tell()
        out.counts[channel] = out.counts.get(channel, 0) + rlen // 16
        count += rlen // 16
        out.f.write(rec)
    out.chunk_indexes.append(ChunkIndex(
        message_start_time=chunk.start_time, message_end_time=chunk.end_time, chunk_start_offset=chunk_at,
        chunk_length=len(raw), message_index_offsets=offsets, message_index_length=out.f.tell() - index_at,
        compression=chunk.compression, compressed_size=len(chunk.compressed),
        uncompressed_size=chunk.uncompressed_size))
    if count:
        out.time_span(chunk.start_time, chunk.end_time)


def _write_new_chunk(out: _Out, items: Sequence[tuple[int, NewTopic, int, int]]) -> None:
    """A chunk with messages [a, b) of every added topic, ordered by log time (then topic)."""
    import zstandard
    recs, logs, keys = [], [], []
    for order, (cid, t, a, b) in enumerate(items):
        n, width = b - a, t.data.shape[1]
        if n <= 0:
            continue
        rec = np.zeros(n, dtype=np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"),
                                          ("log", "<u8"), ("pub", "<u8"), ("data", "u1", (width,))]))
        rec["op"] = OP_MESSAGE
        rec["len"] = _MSG_HEADER - 9 + width
        rec["ch"] = cid
        rec["log"] = rec["pub"] = t.log_time_ns[a:b]
        rec["data"] = t.data[a:b]
        recs.append((cid, rec))
        logs.append(t.log_time_ns[a:b])
        keys.append(np.full(n, order))
    if not recs:
        return
    log = np.concatenate(logs)
    order = np.lexsort((np.concatenate(keys), log))           # by log time, then topic
    sizes = np.concatenate([np.full(len(r), r.dtype.itemsize, np.int64) for _, r in recs])
    at = np.empty_like(sizes)
    at[order] = np.cumsum(sizes[order]) - sizes[order]
    records = np.zeros(int(sizes.sum()), np.uint8)
    first = 0
    index: list[tuple[int, np.ndarray, np.ndarray]] = []
    for cid, rec in recs:
        n = len(rec)
        pos = at[first:first + n]
        records[pos[:, None] + np.arange(rec.dtype.itemsize)] = rec.view(np.uint8).reshape(n, -1)
        index.append((cid, rec["log"], pos))
        first += n
    data = records.tobytes()
    compressed = zstandard.ZstdCompressor().compress(data)
    t0, t1 = int(log.min()), int(log.max())
    out.flush()
    chunk_at = out.f.tell()
    head = struct.pack("<QQQI", t0, t1, len(data), zlib.crc32(data)) + struct.pack("<I", 4) + b"zstd"
    body = head + struct.pack("<Q", len(compressed))
    out.f.write(struct.pack("<BQ", OP_CHUNK, len(body) + len(compressed)) + body)
    out.f.write(compressed)
    chunk_len = out.f.tell() - chunk_at
    index_at = out.f.tell()
    offsets: dict[int, int] = {}
    for cid, lg, pos in index:
        entries = np.empty(len(lg), _INDEX_ENTRY)
        entries["log_time"], entries["offset"] = lg, pos
        payload = entries.tobytes()
        offsets[cid] = out.f.tell()
        out.f.write(struct.pack("<BQHI", OP_MESSAGE_INDEX, 2 + 4 + len(payload), cid, len(payload)) + payload)
        out.counts[cid] = out.counts.get(cid, 0) + len(lg)
    out.chunk_indexes.append(ChunkIndex(
        message_start_time=t0, message_end_time=t1, chunk_start_offset=chunk_at, chunk_length=chunk_len,
        message_index_offsets=offsets, message_index_length=out.f.tell() - index_at, compression="zstd",
        compressed_size=len(compressed), uncompressed_size=len(data)))
    out.time_span(t0, t1)


def copy_with(reader: BagReader, directory: str | Path, added: Sequence[NewTopic],
              custom_data: Mapping[str, str] | None = None) -> dict:
    """Write bag ``directory``: the source's chunks verbatim, each followed by a chunk of the added
    topics' messages up to its last log time. Returns the metadata.yaml content. CopyUnsupported
    (nothing written) for a source that cannot be copied so."""
    directory = Path(directory)
    if len(reader.paths) != 1:
        raise CopyUnsupported(f"bag {reader.directory} has {len(reader.paths)} files")
    path = reader.paths[0]
    names = [t.name for t in added]
    if len(set(names)) != len(names):
        raise ValueError(f"added topics {names} are not distinct")
    if clash := [n for n in names if n in reader.topics]:
        raise CopyUnsupported(f"bag {reader.directory} already has topic(s) {clash}")
    src = _walk(path)
    with reader._open(path) as (_, summary):
        src.schemas = dict(summary.schemas)
        src.channels = dict(summary.channels)
        metadata_at = [mi.offset for mi in summary.metadata_indexes if mi.name != "rosbag2"]
    if missing := src.indexed_channels - set(src.channels):
        raise CopyUnsupported(f"{path}: messages on channel(s) {sorted(missing)} the summary does not list")
    other_metadata = []
    try:
        with open(path, "rb") as f:
            for at in metadata_at:
                f.seek(at + 9)
                other_metadata.append(Metadata.read(ReadDataStream(f)))
    except Exception as exc:  # the mcap library raises several kinds on damaged records
        raise BagError(f"{path}: unreadable metadata record ({type(exc).__name__}: {exc})") from None
    if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
        raise BagError(f"bag directory {directory} already exists and is not empty; a bag is never overwritten")
    for ch in src.channels.values():
        if ch.schema_id and ch.schema_id not in src.schemas:
            raise CopyUnsupported(f"{path}: channel {ch.topic} refers to a schema the summary does not list")
    # schemas and channels: the source's with their ids, then those of the added topics
    schemas = dict(src.schemas)
    channels = dict(src.channels)
    by_text = {(s.name, bytes(s.data)): sid for sid, s in schemas.items()}
    new_ids: list[int] = []
    for t in added:
        d = t.definition
        key = (d.type_name, d.text.encode())
        sid = by_text.get(key)
        if sid is None:
            sid = max(schemas, default=0) + 1
            schemas[sid] = Schema(id=sid, name=d.type_name, encoding=d.encoding, data=d.text.encode())
            by_text[key] = sid
        cid = max(channels, default=0) + 1
        channels[cid] = Channel(id=cid, topic=t.name, message_encoding=SERIALIZATION_FORMAT, schema_id=sid,
                                metadata={"offered_qos_profiles": t.qos, "topic_type_hash": d.type_hash})
        new_ids.append(cid)
    custom = {str(k): str(v) for k, v in (custom_data or {}).items()}
    rel = mcap_file_name(directory)
    file_info = FileInfo(rel)

    def information(topics: Iterable[TopicInfo]) -> dict:
        return bag_information(list(topics), [file_info], custom)

    created = not directory.exists()
    try:
        directory.mkdir(parents=True, exist_ok=True)
        stream = open(directory / rel, "xb")
    except OSError as exc:
        raise BagError(f"cannot create {directory / rel}: {exc}") from None
    try:
        with stream, open(path, "rb") as fsrc:
            info = _copy(stream, fsrc, src, schemas, channels, other_metadata, added, new_ids, information,
                         file_info)
        _write_metadata_file(directory, info)
    except BaseException as exc:
        (directory / rel).unlink(missing_ok=True)
        (directory / METADATA_FILE).unlink(missing_ok=True)
        if created:
            try:
                directory.rmdir()
            except OSError:
                pass
        if isinstance(exc, Exception) and not isinstance(exc, BagError):
            raise _bag_error(exc, path, reader.directory, directory / rel) from None
        raise
    return info


def _bag_error(exc: Exception, path: Path, bag: Path, target: Path) -> BagError:
    if isinstance(exc, OSError):
        return BagError(f"writing {target} failed: {exc}")
    what = str(exc) if isinstance(exc, (ValueError, struct.error)) else f"{type(exc).__name__}: {exc}"
    return BagError(f"{path} is corrupt: {what}; try ./quadmanip bag repair {bag}")


def _copy(stream: IO[bytes], fsrc: IO[bytes], src: _Source, schemas: Mapping[int, Schema],
          channels: Mapping[int, Channel], other_metadata: Sequence[Metadata], added: Sequence[NewTopic],
          new_ids: Sequence[int], information, file_info: FileInfo) -> dict:
    out = _Out(stream)
    stream.write(MCAP_MAGIC)
    Header(profile=src.header.profile or PROFILE, library=LIBRARY).write(out.b)
    out.flush()
    out.metadata("rosbag2", {"serialized_metadata": _dump(information([]))})
    for s in schemas.values():
        s.write(out.b)
    for c in channels.values():
        c.write(out.b)
    out.flush()
    for m in other_metadata:
        out.metadata(m.name, m.metadata)
    done = [0] * len(added)
    layout = src.layout
    i = 0
    while i < len(layout):
        op, start, end = layout[i]
        i += 1
        if op != OP_CHUNK:
            continue                    # header, schemas, channels, metadata: written above
        indexes = []
        while i < len(layout) and layout[i][0] == OP_MESSAGE_INDEX:
            indexes.append(layout[i][1:])
            i += 1
        _copy_chunk(out, fsrc, start, end, indexes)
        t1 = out.chunk_indexes[-1].message_end_time
        items = []
        for k, t in enumerate(added):
            b = int(np.searchsorted(t.log_time_ns, t1, side="right"))
            items.append((new_ids[k], t, done[k], b))
            done[k] = b
        _write_new_chunk(out, items)
    _write_new_chunk(out, [(new_ids[k], t, done[k], len(t.log_time_ns)) for k, t in enumerate(added)])
    # counts and times for metadata.yaml and the statistics
    total = sum(out.counts.values())
    file_info.message_count = total
    if total:
        file_info.start_ns, file_info.end_ns = out.start, out.end
    topics = [_topic_info(c, schemas, out.counts.get(cid, 0)) for cid, c in channels.items()]
    info = information(topics)
    out.metadata("rosbag2", {"serialized_metadata": _dump(info)})
    DataEnd(data_section_crc=0).write(out.b)
    out.flush()
    _write_summary(out, schemas, channels, total)
    return info


def _write_summary(out: _Out, schemas: Mapping[int, Schema], channels: Mapping[int, Channel], total: int) -> None:
    f = out.f
    summary_start = f.tell()
    b = RecordBuilder()
    offsets: list[SummaryOffset] = []

    def group(opcode: int, records: Iterable) -> None:
        s = b.count
        for r in records:
            r.write(b)
        offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + s, group_length=b.count - s))

    group(OP_SCHEMA, schemas.values())
    group(OP_CHANNEL, channels.values())
    group(OP_STATISTICS, [Statistics(
        message_count=total, schema_count=len(schemas), channel_count=len(channels), attachment_count=0,
        metadata_count=len(out.metadata_indexes), chunk_count=len(out.chunk_indexes),
        message_start_time=out.start if total else 0, message_end_time=out.end if total else 0,
        channel_message_counts={cid: out.counts.get(cid, 0) for cid in channels})])
    group(OP_CHUNK_INDEX, out.chunk_indexes)
    group(OP_ATTACHMENT_INDEX, [])
    group(OP_METADATA_INDEX, out.metadata_indexes)
    summary_offset_start = summary_start + b.count
    for o in offsets:
        o.write(b)
    data = b.end()
    crc = zlib.crc32(data)
    crc = zlib.crc32(struct.pack("<BQQQ", OP_FOOTER, 20, summary_start, summary_offset_start), crc)
    f.write(data)
    fb = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(fb)
    f.write(fb.end())
    f.write(MCAP_MAGIC)
