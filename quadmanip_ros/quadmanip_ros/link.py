"""Loop links: the topics one node process publishes and another subscribes to, carried between the
two by a pipe the runner made, instead of by DDS.

Why (docs/performance.md, "Session 13"): on this machine a DDS ``publish`` with a matched reader in
another process costs the publisher ~40-120 µs of CPU, and the reader wakes through Fast DDS's
receive thread and then its wait set: two context switches per message on the control path. The
lockstep loop has two such hops a tick in the `aircraft` deployment (measurement to the flight
computer, actuator command back). Through a link the publisher serialises once
(``quadmanip_ros.cdr``) and writes one frame to a pipe; the subscriber's lean loop waits on the pipe
itself (``select``), reads the frame and deserialises it. DDS still gets every message (the same
bytes): consoles and other subscribers see the topics as before; only the subscriptions of this
run's own node processes are served by the links.

The runner gives every node process a pipe to every other one (``QUADMANIP_LINK_OUT`` and
``QUADMANIP_LINK_IN``: ``peer=fd`` pairs, and ``QUADMANIP_LINK_NAME``). Before its loop starts, a
process writes a hello frame to each peer (JSON: the topics it publishes and the topics it subscribes
to, with their types; only volatile, message-only subscriptions, as for local delivery) and reads
every peer's hello (at most ``timeout_s``; a peer that says nothing in time gets no link). Then:

- a publisher whose topic a peer subscribes to (same type) writes each message to that peer's pipe,
  before its DDS publish;
- a subscription whose topic a peer publishes is served by the link: the lean loop leaves it out of
  its wait set (its DDS reader stays until the run has started, for the start-up barriers, then goes:
  ``quadmanip_ros.localbus``, "detach"), and hands each frame's message to every subscription of that
  topic in the process, in node order (latest-only subscriptions get the newest of a read).

Frames are ``quadmanip_ros.tap.FRAME`` (length, index, publish time) + CDR; the index is the topic's
position in the publisher's hello list; index :data:`HELLO` is the hello itself. A frame is written
whole (the loop topics' frames are far below ``PIPE_BUF``, so a write is atomic). A pipe that is full
(the peer reads nothing) waits at most ``block_s`` (lockstep: 1 s; realtime: 0) and then drops the
frame, counted. A peer that exits closes its pipes: its links end (EOF, EPIPE), the rest go on, and
the watchdogs of the nodes it fed trip as they would over DDS. Limitation, as for local delivery: a
subscription served by a link does not hear publishers of that topic outside the run's processes.

This module imports no rclpy at import time.
"""
from __future__ import annotations

import json
import os
import select
import time
from typing import Any, Callable, Iterator

from .tap import FRAME, FrameParser, TapError

HELLO = 0xFFFE
ENV_NAME = "QUADMANIP_LINK_NAME"
ENV_OUT = "QUADMANIP_LINK_OUT"
ENV_IN = "QUADMANIP_LINK_IN"
ENV_ENABLE = "QUADMANIP_LINKS"
ENV_BLOCK = "QUADMANIP_LINK_BLOCK_S"
#: the pipe size the runner asks for per link (a tick of the loop's topics is < 2 KiB)
LINK_PIPE_BYTES = 256 << 10


class LinkError(TapError):
    """Links that cannot be set up (bad environment) or a stream that is not a link's."""


def links_enabled(value: str | None = None) -> bool:
    """``QUADMANIP_LINKS`` (default 1): whether the runner links its node processes."""
    v = os.environ.get(ENV_ENABLE, "1") if value is None else value
    if v not in ("0", "1", ""):
        raise LinkError(f"{ENV_ENABLE}={v!r}: must be 0 or 1")
    return v != "0"


def _parse_fds(text: str, var: str) -> dict[str, int]:
    out: dict[str, int] = {}
    for part in (p for p in text.split(",") if p):
        peer, sep, fd = part.rpartition("=")
        if not sep or not peer:
            raise LinkError(f"{var}: {part!r} is not peer=fd")
        try:
            out[peer] = int(fd)
        except ValueError:
            raise LinkError(f"{var}: {part!r}: {fd!r} is not a file descriptor") from None
    return out


class _Out:
    """One peer's pipe, writing end."""

    __slots__ = ("peer", "fd", "index", "sent", "dropped", "broken")

    def __init__(self, peer: str, fd: int):
        self.peer, self.fd = peer, fd
        self.index: dict[str, int] = {}        # topic -> index in our hello's publish list (what it reads)
        self.sent: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self.broken = False


class _In:
    """One peer's pipe, reading end."""

    __slots__ = ("peer", "fd", "parser", "topics", "hello", "received", "eof")

    def __init__(self, peer: str, fd: int):
        self.peer, self.fd = peer, fd
        self.parser = FrameParser(HELLO + 1)
        self.topics: list[str] = []            # the peer's publish list (frame index -> topic)
        self.hello: dict | None = None
        self.received: dict[str, int] = {}
        self.eof = False


class Links:
    """The links of one node process (see the module docstring)."""

    def __init__(self, name: str, outs: dict[str, int], ins: dict[str, int], block_s: float = 1.0):
        self.name = name
        self.block_s = float(block_s)
        for fd in (*outs.values(), *ins.values()):
            try:
                os.fstat(fd)
            except OSError as exc:
                raise LinkError(f"link fd {fd}: not open in this process ({exc})") from None
        self.outs = [_Out(p, fd) for p, fd in outs.items()]
        self.ins = [_In(p, fd) for p, fd in ins.items()]
        for o in self.outs:
            os.set_blocking(o.fd, False)
        for i in self.ins:
            os.set_blocking(i.fd, False)
        self.routes: dict[str, list[_Out]] = {}     # our topic -> the peers that read it
        self.served: dict[str, str] = {}            # topic we read -> its type, published by a peer
        self.pending: list[tuple[str, bytes]] = []  # frames read with the hellos (before the loop)

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None, block_s: float | None = None) -> "Links | None":
        """The links the runner set up for this process, or None. ``block_s``: default
        ``QUADMANIP_LINK_BLOCK_S`` (the runner: 1 in lockstep, 0 in realtime), else 1."""
        env = os.environ if env is None else env
        if block_s is None:
            text = env.get(ENV_BLOCK, "") or "1"
            try:
                block_s = float(text)
            except ValueError:
                raise LinkError(f"{ENV_BLOCK}={text!r}: not a number of seconds") from None
            if not block_s >= 0.0:
                raise LinkError(f"{ENV_BLOCK}={text!r}: must be >= 0")
        outs = _parse_fds(env.get(ENV_OUT, ""), ENV_OUT)
        ins = _parse_fds(env.get(ENV_IN, ""), ENV_IN)
        if not outs and not ins:
            return None
        name = env.get(ENV_NAME, "")
        if not name:
            raise LinkError(f"{ENV_OUT}/{ENV_IN} are set but {ENV_NAME} is not")
        return cls(name, outs, ins, block_s)

    # -- hello
    def handshake(self, publishes: dict[str, str], subscribes: dict[str, str], timeout_s: float = 30.0) -> dict:
        """Tell every peer what this process publishes and subscribes to ({topic: type}), hear theirs
        (at most ``timeout_s``), and set the routes. Returns {peer: what it said} (None: silent)."""
        pub_list = list(publishes)
        body = json.dumps({"name": self.name, "publishes": pub_list, "types": publishes,
                           "subscribes": subscribes}).encode()
        hello = FRAME.pack(len(body), HELLO, time.time_ns()) + body
        for o in self.outs:
            o.index = {t: k for k, t in enumerate(pub_list)}
            self._send(o, hello, "hello", block_s=max(self.block_s, 1.0))
        deadline = time.monotonic() + timeout_s
        while any(i.hello is None and not i.eof for i in self.ins):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            waiting = [i.fd for i in self.ins if i.hello is None and not i.eof]
            ready, _, _ = select.select(waiting, [], [], left)
            for i in self.ins:
                if i.fd in ready:
                    self.pending.extend(self._read(i))
        by_peer = {i.peer: i.hello for i in self.ins}
        for o in self.outs:
            heard = by_peer.get(o.peer)
            if not heard:
                continue
            wants = heard.get("subscribes", {})
            for t, typ in publishes.items():
                if wants.get(t) == typ:
                    self.routes.setdefault(t, []).append(o)
        for i in self.ins:
            if i.hello:
                for t in i.topics:
                    if subscribes.get(t) == i.hello.get("types", {}).get(t):
                        self.served[t] = subscribes[t]
        return by_peer

    # -- writing
    def _send(self, o: _Out, frame: bytes, topic: str, block_s: float | None = None) -> bool:
        """Write one whole frame to ``o``; a full pipe waits at most ``block_s``, then the frame is
        dropped (counted). Only a frame above PIPE_BUF can go in part; its rest then must follow
        (at most 10 s more, or the link is cut: the peer could not parse the stream)."""
        if o.broken:
            o.dropped[topic] = o.dropped.get(topic, 0) + 1
            return False
        block_s = self.block_s if block_s is None else block_s
        view = memoryview(frame)
        deadline = None
        while True:
            try:
                n = os.write(o.fd, view)
            except BlockingIOError:
                n = 0
            except BrokenPipeError:
                o.broken = True
                o.dropped[topic] = o.dropped.get(topic, 0) + 1
                return False
            if n == len(view):
                o.sent[topic] = o.sent.get(topic, 0) + 1
                return True
            view = view[n:]
            started = len(view) < len(frame)
            now = time.monotonic()
            if deadline is None:
                deadline = now + block_s
            if not started and now >= deadline:
                o.dropped[topic] = o.dropped.get(topic, 0) + 1
                return False
            if started and now >= deadline + 10.0:
                o.broken = True
                o.dropped[topic] = o.dropped.get(topic, 0) + 1
                return False
            select.select([], [o.fd], [], 0.1 if started else max(0.0, deadline - now))

    def wrap(self, pub: Any, serialize: Callable[[Any], bytes] | None = None) -> bool:
        """Make ``pub.publish`` write each message to the peers that read its topic, then publish the
        same bytes to DDS (``publish`` takes the bytes: no second serialisation). False if no peer
        reads the topic."""
        outs = self.routes.get(pub.topic_name)
        if not outs:
            return False
        if serialize is None:
            from quadmanip_ros.cdr import default_serializer
            serialize = default_serializer()
        publish = pub.publish
        topic = pub.topic_name
        packs = [(o, o.index[topic]) for o in outs]

        def linked(msg, _publish=publish, _ser=serialize, _send=self._send, _packs=packs, _topic=topic,
                   _pack=FRAME.pack, _now=time.time_ns):
            data = msg if isinstance(msg, (bytes, bytearray)) else _ser(msg)
            t = _now()
            for o, i in _packs:
                _send(o, _pack(len(data), i, t) + data, _topic)
            _publish(data)
        pub.publish = linked
        return True

    def wrap_nodes(self, nodes) -> int:
        return sum(self.wrap(p) for n in nodes for p in n.publishers)

    # -- reading
    @property
    def readable(self) -> list[int]:
        """The fds of the peers whose pipes are still open."""
        return [i.fd for i in self.ins if not i.eof]

    def _read(self, i: _In) -> list[tuple[str, bytes]]:
        out: list[tuple[str, bytes]] = []
        while True:
            try:
                chunk = os.read(i.fd, 1 << 16)
            except BlockingIOError:
                break
            if not chunk:
                i.eof = True
                break
            for k, data, _ in i.parser.feed(chunk):
                if k == HELLO:
                    i.hello = json.loads(data)
                    i.topics = list(i.hello.get("publishes", []))
                    continue
                if k >= len(i.topics):
                    raise LinkError(f"link from {i.peer}: frame for topic index {k}, its hello names "
                                    f"{len(i.topics)} topics")
                t = i.topics[k]
                i.received[t] = i.received.get(t, 0) + 1
                out.append((t, data))
            if len(chunk) < (1 << 16):
                break
        return out

    def read_ready(self, ready_fds) -> Iterator[tuple[str, bytes]]:
        """(topic, CDR bytes) of every whole frame in the pipes of ``ready_fds`` (and any read
        before the loop started), in pipe order."""
        if self.pending:
            pending, self.pending = self.pending, []
            yield from pending
        for i in self.ins:
            if i.fd in ready_fds and not i.eof:
                yield from self._read(i)

    def counts(self) -> dict:
        return {"name": self.name,
                "out": {o.peer: {"sent": o.sent, "dropped": o.dropped, "broken": o.broken} for o in self.outs},
                "in": {i.peer: {"received": i.received, "eof": i.eof, "heard": i.hello is not None}
                       for i in self.ins},
                "served": sorted(self.served), "routes": {t: [o.peer for o in os_] for t, os_ in self.routes.items()}}

    def close(self) -> None:
        for fd in [o.fd for o in self.outs] + [i.fd for i in self.ins]:
            try:
                os.close(fd)
            except OSError:
                pass
        self.outs, self.ins = [], []


def spin_us(text: str) -> float:
    """A poll budget [µs] as ``QUADMANIP_SPIN_US`` gives it to one process: a finite number >= 0
    (empty: 0). ValueError otherwise."""
    t = text.strip()
    try:
        us = float(t) if t else 0.0
    except ValueError:
        us = float("nan")
    if not 0.0 <= us < float("inf"):
        raise ValueError(f"{text!r} is not a number of microseconds >= 0")
    return us


SPIN_WHEN = ("now", "due")


def spin_when_from_env() -> str:
    """When ``quadmanip_ros.spin.LeanLoop``'s poll runs, from ``QUADMANIP_SPIN_WHEN``: ``now`` (unset or empty; right
    after a turn, as long as the poll budget lasts) or ``due`` (around the time the next input is
    due: the earliest timer, or the next tick's link frames as :class:`ArrivalClock`
    predicts them; half the budget before, half after)."""
    v = os.environ.get("QUADMANIP_SPIN_WHEN", "").strip() or "now"
    if v not in SPIN_WHEN:
        raise ValueError(f"QUADMANIP_SPIN_WHEN={v!r}: must be one of {', '.join(SPIN_WHEN)}")
    return v


def wait_readable(fds: list[int], timeout_ns: int, spin_ns: int = 0, poll_in_ns: int = 0) -> tuple[list[int], bool]:
    """The link pipes of ``fds`` that are readable within ``timeout_ns``, and whether a poll ran out
    (ended without input, so that a blocking wait followed).

    With ``spin_ns`` > 0 it polls (zero-timeout ``select``) for up to ``spin_ns`` (never past
    ``timeout_ns``) before it blocks for the rest. On a VM whose idle vCPUs halt, a thread woken from
    a blocking wait can wait ~1 ms for its vCPU (docs/performance.md, "Session 18"); a polling
    thread does not sleep. ``poll_in_ns`` > 0 defers the poll: it first blocks for up to that long
    (what comes meanwhile is returned at once), so that the poll covers the time the next input is
    due (:class:`ArrivalClock`) instead of the time right after the last one. Returns ([], False)
    at once for no fds."""
    if not fds:
        return [], False
    if spin_ns > 0 and timeout_ns > 0:
        pc = time.perf_counter_ns
        start = pc()
        if poll_in_ns > 0:
            first = min(poll_in_ns, timeout_ns)
            ready = select.select(fds, [], [], first / 1e9)[0]
            if ready or first >= timeout_ns:
                return ready, False
            now = pc()
            timeout_ns = max(0, timeout_ns - (now - start))
            start = now
        end = start + min(spin_ns, timeout_ns)
        while True:
            ready = select.select(fds, [], [], 0)[0]
            if ready:
                return ready, False
            now = pc()
            if now >= end:
                break
        timeout_ns = timeout_ns - (now - start)
        if timeout_ns <= 0:         # the poll used the whole timeout: nothing blocked
            return [], False
        return select.select(fds, [], [], timeout_ns / 1e9)[0], True
    return select.select(fds, [], [], timeout_ns / 1e9)[0], False


class ArrivalClock:
    """When the next tick's input is due, from when the last ones came [perf_counter ns].

    A loop fed at a steady rate (realtime: the plant's 1 kHz timer, and the controllers' answers to
    it) gets its input in bursts (one tick's topics), a period apart. :meth:`arrived` is told when
    a wait returned input; a return within ``burst_ns`` of the burst's first is the same burst. The
    period is a running mean of the bursts' spacing (1/8 of each new gap), and gaps outside half
    to twice it (a tick lost or late, a pause) are not averaged in, unless ``RESET_AFTER`` come in a
    row: then the rate has changed and the last gap is the period. :meth:`due` is the first burst's
    time plus the period, or None while no period is known or the input is a whole period overdue."""

    RESET_AFTER = 8

    def __init__(self, burst_ns: int = 200_000):
        self.burst_ns = burst_ns
        self.last: int | None = None        # the last burst's first arrival
        self.period: float | None = None    # ns
        self._odd = 0

    def arrived(self, t_ns: int) -> None:
        last = self.last
        if last is None:
            self.last = t_ns
            return
        gap = t_ns - last
        if gap < self.burst_ns:
            return
        self.last = t_ns
        p = self.period
        if p is None:
            self.period = float(gap)
        elif 0.5 * p <= gap <= 2.0 * p:
            self.period = p + (gap - p) / 8.0
            self._odd = 0
        else:
            self._odd += 1
            if self._odd >= self.RESET_AFTER:
                self.period = float(gap)
                self._odd = 0

    def due(self, now_ns: int) -> int | None:
        if self.period is None or self.last is None:
            return None
        due = self.last + int(self.period)
        return due if now_ns < due + self.period else None


def make_links(names: list[str], block_s: float) -> tuple[dict[str, dict[str, str]], dict[str, tuple[int, ...]], list[int]]:
    """For the runner: a pipe from every node process to every other one. Returns ({process: its
    environment additions}, {process: the fds to pass it}, every fd made, for the caller to close once
    each process has started)."""
    from .tap import make_pipe
    env: dict[str, dict[str, str]] = {n: {} for n in names}
    fds: dict[str, list[int]] = {n: [] for n in names}
    outs: dict[str, list[str]] = {n: [] for n in names}
    ins: dict[str, list[str]] = {n: [] for n in names}
    made: list[int] = []
    for a in names:
        for b in names:
            if a == b:
                continue
            r, w = make_pipe(LINK_PIPE_BYTES)
            made += [r, w]
            outs[a].append(f"{b}={w}")
            fds[a].append(w)
            ins[b].append(f"{a}={r}")
            fds[b].append(r)
    for n in names:
        env[n] = {ENV_NAME: n, ENV_OUT: ",".join(outs[n]), ENV_IN: ",".join(ins[n]), ENV_BLOCK: f"{block_s:g}"}
    return env, {n: tuple(v) for n, v in fds.items()}, made


__all__ = ["ENV_BLOCK", "ENV_ENABLE", "ENV_IN", "ENV_NAME", "ENV_OUT", "HELLO", "LinkError", "Links",
           "links_enabled", "make_links"]
