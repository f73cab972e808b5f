"""The record tap: a node process hands the recorder what it publishes on the recorded topics through
a pipe, instead of the recorder subscribing to them over DDS.

Why (docs/performance.md, "Session 12"): on this machine one DDS ``publish`` that has a matched
reader in another process costs the publisher ~110-170 µs of CPU (the shared-memory transport, the
reader's wake-up); without one it costs 7-12 µs. The recorder read every per-tick topic, so ten of
those publishes a tick went to it alone. Through the tap, each of them costs the serialisation
(``quadmanip_ros.cdr.fast_serialize``, the CDR bytes DDS would carry, 1-3 µs; rclpy's
``serialize_message`` took 5-11) and one
``write`` to a pipe (1-3 µs); the recorder reads the pipe every few ms, so nobody is woken per
message. The DDS publish still happens, of those same bytes (so rmw does not serialise a second
time): other subscribers (consoles, a user's own recorder) see the topics as before.

Nothing is lost between the publisher and the bag, and the publisher does not wait for the recorder:

- The pipe's write end is non-blocking. A frame that does not fit goes to the process's own spill
  queue, and so do the frames after it (the order stays), until the recorder has read enough: each
  later ``put`` first moves what it can of the spill into the pipe. A recorder stopped for seconds
  (SIGSTOP, a stall of the machine) costs memory in the publishers, not samples, and does not hold
  the loop (a blocked controller would trip the plant's command watchdog).
- The spill is bounded (``spill_limit``, default 256 MiB, minutes of every recorded topic). Beyond
  it, ``full="block"`` (lockstep: the bag must be complete) waits until the recorder has read the
  spill down to half; ``full="drop"`` (realtime: the control loop must not wait) drops the frame and
  counts it per topic.
- Frames are written in batches (``batch_bytes``, default :data:`BATCH_BYTES`; ``QUADMANIP_TAP_BATCH``
  sets it, 0 = one write per frame): ``put`` appends the frame to the batch, and the batch is written
  when it reaches ``batch_bytes`` or when :meth:`RecordTap.release` is called; what the pipe does
  not take of it goes to the spill frame by frame, as above. ``run_nodes`` releases after every
  turn of the loop, so no frame waits for a wait of the loop; a tick's ~11 frames cost one
  ``write`` (~1.3 µs here) instead of eleven.
- When the process ends, :meth:`RecordTap.close` writes out the batch, the spill (waiting for the
  recorder, at most ``timeout_s``) and an end frame with the count of frames published and dropped per
  topic; the recorder's summary carries them, so the runner can compare.

Frame (little endian): ``u32 payload length, u16 topic index, i64 publish time [ns, system clock]``,
then the payload (the message's CDR bytes). The topic index is the topic's position in the list
both sides are given (the runner passes the same list to the taps, ``QUADMANIP_TAP_TOPICS``, and to
the recorder, its ``topics``). Index :data:`END` is the end frame (payload: JSON counts).

This module imports no rclpy at import time (the parser is used by the recorder and by tests).
"""
from __future__ import annotations

import fcntl
import json
import os
import select
import struct
import time
from collections import deque
from typing import Any, Callable, Iterator

FRAME = struct.Struct("<IHq")
END = 0xFFFF
#: the pipe size the taps ask for (Linux ``F_SETPIPE_SZ``; the default maximum, fs.pipe-max-size, is 1 MiB)
PIPE_BYTES = 1 << 20
F_SETPIPE_SZ = 1031
F_GETPIPE_SZ = 1032
SPILL_LIMIT = 256 << 20
#: frames a tap holds before one write [bytes] (:meth:`RecordTap.release`); 0: one write per frame
BATCH_BYTES = 64 << 10
ENV_FD = "QUADMANIP_TAP_FD"
ENV_BATCH = "QUADMANIP_TAP_BATCH"
ENV_TOPICS = "QUADMANIP_TAP_TOPICS"
ENV_FULL = "QUADMANIP_TAP_FULL"
ENV_PUBLISH = "QUADMANIP_TAP_PUBLISH"
FULL_POLICIES = ("block", "drop")


class TapError(ValueError):
    """A tap that cannot be set up (bad environment) or a stream that is not a tap's."""


def make_pipe(size: int = PIPE_BYTES) -> tuple[int, int]:
    """A pipe (read fd, write fd), both inheritable, of ``size`` bytes if the system allows it."""
    r, w = os.pipe()
    try:
        fcntl.fcntl(w, F_SETPIPE_SZ, size)
    except OSError:
        pass            # keep the default (64 KiB): the tap still works, with less slack
    os.set_inheritable(r, True)
    os.set_inheritable(w, True)
    return r, w


class RecordTap:
    """The writing end, in a node process. ``topics``: the full topic names, in the shared order."""

    def __init__(self, fd: int, topics: list[str], full: str = "block", spill_limit: int = SPILL_LIMIT,
                 batch_bytes: int = BATCH_BYTES):
        if full not in FULL_POLICIES:
            raise TapError(f"{ENV_FULL}={full!r}: must be one of {', '.join(FULL_POLICIES)}")
        if len(topics) >= END:
            raise TapError(f"{len(topics)} topics: a tap carries at most {END - 1}")
        try:
            fcntl.fcntl(fd, F_GETPIPE_SZ)
        except OSError as exc:
            raise TapError(f"{ENV_FD}={fd}: not a pipe ({exc})") from None
        os.set_blocking(fd, False)
        self.fd = fd
        self.topics = list(topics)
        self.index = {t: i for i, t in enumerate(self.topics)}
        self.drop = full == "drop"
        self.spill_limit = int(spill_limit)
        self.published = [0] * len(self.topics)    # frames sent (in the pipe or the spill)
        self.dropped = [0] * len(self.topics)
        self.broken = False         # the recorder closed its end: frames are dropped from then on
        self.spill: deque = deque()
        self.spill_bytes = 0
        self.spill_max = 0          # the largest the spill has been [bytes]
        self.spilled = 0            # frames that went through the spill
        self.waits = 0              # times a full spill made ``put`` wait (full="block")
        if int(batch_bytes) < 0:
            raise TapError(f"{ENV_BATCH}={batch_bytes}: must be >= 0 (0: one write per frame)")
        self.batch_bytes = int(batch_bytes)
        self._batch = bytearray()   # frames not yet written (batch_bytes > 0)
        self._batch_n = [0] * len(self.topics)     # frames of each topic in the batch
        self.writes = 0             # writes that took bytes (batches, frames, spill)
        self._closed = False

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None) -> "RecordTap | None":
        """The tap the runner set up for this process, or None if it set up none."""
        env = os.environ if env is None else env
        fd_text = env.get(ENV_FD, "")
        if not fd_text:
            return None
        try:
            fd = int(fd_text)
        except ValueError:
            raise TapError(f"{ENV_FD}={fd_text!r}: not a file descriptor") from None
        topics = [t for t in env.get(ENV_TOPICS, "").split(",") if t]
        if not topics:
            raise TapError(f"{ENV_FD} is set but {ENV_TOPICS} names no topic")
        batch_text = env.get(ENV_BATCH, "")
        try:
            batch = int(batch_text) if batch_text else BATCH_BYTES
        except ValueError:
            raise TapError(f"{ENV_BATCH}={batch_text!r}: not a number of bytes") from None
        return cls(fd, topics, env.get(ENV_FULL, "block") or "block", batch_bytes=batch)

    # -- writing

    def _write(self, data) -> int:
        """Write what the pipe takes now; bytes written (0 if full). A closed reader breaks the tap."""
        try:
            n = os.write(self.fd, data)
            self.writes += 1
            return n
        except BlockingIOError:
            return 0
        except BrokenPipeError:
            self.broken = True
            return 0

    def flush(self) -> bool:
        """Move what the pipe takes of the spill into it; True if the spill is empty."""
        spill = self.spill
        while spill and not self.broken:
            head = spill[0]                 # [topic index, bytes not yet written]
            n = self._write(head[1])
            if n == 0:
                return False
            self.spill_bytes -= n
            if n < len(head[1]):
                head[1] = head[1][n:]
                return False
            spill.popleft()
        return not spill

    def put(self, i: int, data: bytes, pub_ns: int) -> None:
        """Send one frame of topic index ``i``: into the batch (written when it is full or at
        :meth:`release`), or with ``batch_bytes=0`` into the pipe, or behind the spill."""
        if self.broken:
            self.dropped[i] += 1
            return
        if self.batch_bytes:
            b = self._batch
            b += FRAME.pack(len(data), i, pub_ns)
            b += data
            self._batch_n[i] += 1
            if len(b) >= self.batch_bytes:
                self.release()
            return
        frame = FRAME.pack(len(data), i, pub_ns) + data
        if not self.spill or self.flush():
            n = self._write(frame)
            if n == len(frame):
                self.published[i] += 1
                return
            if self.broken:
                self.dropped[i] += 1
                return
            if n:
                self._spill(i, frame[n:], cut=True)
                return
        self._spill(i, frame)

    def _spill(self, i: int, data, cut: bool = False) -> None:
        """Queue a frame of topic ``i`` behind the spill; past ``spill_limit`` wait (``block``) or drop
        (``drop``) and count. ``cut``: the rest of a frame the pipe took in part, which must follow
        it whatever the limit."""
        if not cut and self.spill_bytes + len(data) > self.spill_limit:
            if self.drop:
                self.dropped[i] += 1
                return
            self.waits += 1
            if not self._wait_until(self.spill_limit // 2):
                self.dropped[i] += 1
                return
        self.spill.append([i, data])
        self.spill_bytes += len(data)
        self.spill_max = max(self.spill_max, self.spill_bytes)
        self.spilled += 1
        self.published[i] += 1

    def release(self) -> None:
        """Write the batch (the frames ``put`` since the last release) in one ``write``. What the pipe
        does not take goes behind the spill frame by frame, as ``put`` does with ``batch_bytes=0``:
        the counts, the spill's limit and the policies are per frame whichever way a frame went."""
        chunk = self._batch
        if not chunk:
            return
        counts = self._batch_n
        self._batch, self._batch_n = bytearray(), [0] * len(self.topics)
        if self.broken:
            self._count(self.dropped, counts)
            return
        n = self._write(chunk) if not self.spill or self.flush() else 0
        if n == len(chunk):
            self._count(self.published, counts)
            return
        pos, size, header = 0, len(chunk), FRAME.size
        rest = []                               # (topic index, bytes not in the pipe, cut by the write)
        while pos < size:
            length, i, _ = FRAME.unpack_from(chunk, pos)
            stop = pos + header + length
            if stop <= n:
                self.published[i] += 1          # wholly in the pipe
            else:
                rest.append((i, bytes(chunk[max(pos, n):stop]), pos < n))
            pos = stop
        for i, data, cut in rest:
            if self.broken:
                self.dropped[i] += 1
            else:
                self._spill(i, data, cut)

    @staticmethod
    def _count(total: list, counts: list) -> None:
        for i, n in enumerate(counts):
            if n:
                total[i] += n

    def _wait_until(self, limit: int, timeout_s: float | None = None) -> bool:
        """Wait until the spill holds at most ``limit`` bytes; False on timeout or a broken tap."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self.flush() and self.spill_bytes > limit:
            if self.broken:
                return False
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return False
            select.select([], [self.fd], [], left)
        return not self.broken

    def wrap(self, pub: Any, serialize: Callable[[Any], bytes] | None = None, publish_bytes: bool = True) -> bool:
        """Make ``pub.publish`` also send each message through the tap, after the DDS publish (the
        control path is not delayed by the pipe), stamped with the time the publish started (the DDS
        source timestamp's meaning, what the bag's publish time held before). With ``publish_bytes``
        (default) the message is serialised once and DDS gets those bytes (rclpy's ``publish`` of
        ``bytes``: the same CDR, without a second serialisation in rmw). False if the topic is not
        tapped."""
        i = self.index.get(pub.topic_name)
        if i is None:
            return False
        if serialize is None:
            from quadmanip_ros.cdr import default_serializer
            serialize = default_serializer()
        publish = pub.publish

        if publish_bytes:
            def tapped(msg, _publish=publish, _i=i, _put=self.put, _ser=serialize, _now=time.time_ns):
                t = _now()          # as DDS takes its source timestamp: when the publish starts
                data = msg if isinstance(msg, (bytes, bytearray)) else _ser(msg)
                _publish(data)
                _put(_i, data, t)
        else:
            def tapped(msg, _publish=publish, _i=i, _put=self.put, _ser=serialize, _now=time.time_ns):
                t = _now()
                _publish(msg)
                _put(_i, msg if isinstance(msg, (bytes, bytearray)) else _ser(msg), t)
        pub.publish = tapped
        return True

    def wrap_nodes(self, nodes, publish_bytes: bool | None = None) -> int:
        """Wrap every publisher of ``nodes`` on a tapped topic; returns how many. ``publish_bytes``:
        None = ``QUADMANIP_TAP_PUBLISH`` (``bytes``, the default, or ``message``)."""
        if publish_bytes is None:
            mode = os.environ.get(ENV_PUBLISH, "bytes") or "bytes"
            if mode not in ("bytes", "message"):
                raise TapError(f"{ENV_PUBLISH}={mode!r}: must be 'bytes' or 'message'")
            publish_bytes = mode == "bytes"
        return sum(self.wrap(p, publish_bytes=publish_bytes) for n in nodes for p in n.publishers)

    def counts(self) -> dict[str, Any]:
        return {"published": {t: n for t, n in zip(self.topics, self.published) if n},
                "dropped": {t: n for t, n in zip(self.topics, self.dropped) if n},
                "spilled": self.spilled, "spill_max_bytes": self.spill_max, "waits": self.waits,
                "writes": self.writes, "batch_bytes": self.batch_bytes}

    def close(self, timeout_s: float = 30.0) -> bool:
        """Write out the spill and the end frame (the counts), waiting for the recorder at most
        ``timeout_s``, and close the pipe. False if that did not happen (the recorder is gone or did
        not read in time; the frames left in the spill count as dropped). Idempotent."""
        if self._closed:
            return True
        self._closed = True
        self.release()
        done = self._wait_until(0, timeout_s)
        if done:
            body = json.dumps(self.counts()).encode()
            end = FRAME.pack(len(body), END, time.time_ns()) + body
            self.spill.append([END, end])
            self.spill_bytes += len(end)
            done = self._wait_until(0, timeout_s)
        if not done:
            for i, _ in self.spill:         # a partly written head is lost too: the reader cannot parse it
                if i != END:
                    self.published[i] -= 1
                    self.dropped[i] += 1
            self.spill.clear()
            self.spill_bytes = 0
        try:
            os.close(self.fd)
        except OSError:
            pass
        return done


class FrameParser:
    """The reading end's framing: feed bytes as they come, get whole frames back."""

    def __init__(self, n_topics: int):
        self.n_topics = n_topics
        self._buf = bytearray()
        self.end: dict[str, Any] | None = None     # the end frame's counts, once it came

    def feed(self, chunk: bytes) -> Iterator[tuple[int, bytes, int]]:
        """Yield (topic index, CDR bytes, publish ns) for every frame completed by ``chunk``."""
        buf = self._buf
        buf += chunk
        pos, size, header = 0, len(buf), FRAME.size
        unpack = FRAME.unpack_from
        try:
            while size - pos >= header:
                length, i, pub_ns = unpack(buf, pos)
                stop = pos + header + length
                if stop > size:
                    break
                data = bytes(buf[pos + header:stop])
                pos = stop
                if i == END:
                    self.end = json.loads(data)
                    continue
                if i >= self.n_topics:
                    raise TapError(f"frame for topic index {i}: the tap has {self.n_topics} topics "
                                   "(the taps and the recorder were given different topic lists)")
                yield i, data, pub_ns
        finally:
            del buf[:pos]

    @property
    def pending_bytes(self) -> int:
        """Bytes of an incomplete frame (non-zero at the end of a stream: the writer died mid-frame)."""
        return len(self._buf)
