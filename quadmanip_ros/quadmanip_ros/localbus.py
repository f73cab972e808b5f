"""Process-local delivery for the lean loop: what ROS 2 composition's intra-process communication does
in rclcpp, for the nodes that one rclpy process hosts (a container of the `aircraft` deployment, the
`single` deployment).

Without it every message between two nodes of one process goes through DDS: the publisher's
delivery to the reader, a receive or listener thread, a wake-up of the wait set, and a `take` that
converts the C message into a new Python object (~30 µs, measured in docs/performance.md). And a
topic read by four nodes of one process (the measurement, in the flight-computer container) is
delivered, taken and deserialised four times.

``LocalBus.build(nodes)`` looks at the publishers and subscriptions of the process's nodes and
decides, per topic (volatile durability, message-only callbacks, not raw):

- the topic has a publisher in this process: the publisher's ``publish`` is wrapped so that it still
  publishes to DDS (the recorder, other processes, consoles) and, in addition, queues a copy of the
  message (``clone``: the nodes fill preallocated messages in place) for every local subscription;
  those subscriptions are left out of the lean loop's wait set;
- the topic is published elsewhere and read by several nodes here: one subscription is taken (the
  first, in node order) and its message handed to every local callback, in node order; the others
  are left out of the wait set.

Until the run starts, the DDS subscriptions stay, so the graph (matching, the start-up barriers,
`count_subscribers`) is the same in every deployment; the readers left out of the wait set keep
their last `depth` samples (keep-last history: nothing blocks) and are never taken. Once a message
has gone through a route (the plant has passed its barrier), the lean loop destroys those readers
(``detach``, default; ``QUADMANIP_LOCAL_DETACH=0`` keeps them) and keeps their routes: a matched
reader costs the publisher CPU for every sample even if it is never taken. From then on the graph
shows one reader per process for a fanned-out topic and none for a topic read only where it is
published. Limitation, documented in
docs/performance.md: a subscriber of a topic that is published inside its own process does not hear
publishers of that topic in other processes (every loop topic of quadmanip has one publisher).

DDS after the local work (``defer_dds``, default; ``QUADMANIP_LOCAL_DEFER=0`` switches it off): a
wrapped publisher's DDS publish waits until the drain in which it was published ends. Within one tick
of the flight computer, the impedance stage's ``joint_accel_cmd`` then reaches the DOb before it goes
to DDS (~50-100 µs a publish here), so the actuator command, which no node of the process reads and
is published at once, leaves one publish earlier. What DDS sees of each topic is unchanged: the same
messages in the same order (copies: a node refills its message in place); only the order between
topics of one drain changes.

Background priority (``spin.background(sub)``, honoured with ``QUADMANIP_LOCAL_BACKGROUND=1``; off by
default, because it trades estimates for commands, docs/performance.md "Session 7"): a
local delivery to such a subscription is set aside instead of run in the drain, newest message only
(an older one still waiting is dropped and counted as ``skipped`` of its node), and runs when a wait
of the lean loop finds nothing ready, or once it has waited ``background_max_wait_ns`` (10 ms). For
work that must not delay the control path and tolerates a tick of staleness: the contact-force
estimator in realtime (its DOb input), whose estimate the impedance stage uses one tick later
anyway. Only local routes have it; a fanned-out or DDS delivery runs as usual.

The lean loop calls ``drain()`` after each callback (and waits with a zero timeout while the queue
is not empty): the queue is FIFO, each message goes to its
callbacks in node order, and messages published while draining are appended and drained too (no
re-entrant callbacks). Subscribers get the same message object (they must not modify it; the nodes
only read their inputs).
"""
from __future__ import annotations

import array
import time
from collections import deque

import numpy as np
from rclpy.qos import DurabilityPolicy

#: how long one drain may run [ns] before the loop looks at rcl again (timers, services, DDS readers).
#: Only the `single` deployment in lockstep reaches it (its whole loop is local; elsewhere a drain ends
#: with the tick). 2 ms until session 16: the rcl wait that follows each budget cost ~4 % of that
#: loop (py-spy); at 20 ms it is under 1 %, and a timer or service of the process waits <= 20 ms.
DRAIN_BUDGET_NS = 20_000_000

_PLANS: dict = {}
_ARRAY, _MESSAGE, _LIST, _PYARRAY, _PLAIN = range(5)


def _kind(v) -> int:
    t = type(v)
    if t is np.ndarray:
        return _ARRAY
    if hasattr(t, "_fields_and_field_types"):
        return _MESSAGE
    if t is list:
        return _LIST
    if t is array.array:
        return _PYARRAY
    return _PLAIN


def _plan(msg) -> tuple:
    """(slot, kind of its value) for the class of ``msg``, found once per class (a generated class
    stores each field as one type: numpy arrays for fixed arrays, array.array or list for sequences)."""
    cls = type(msg)
    plan = _PLANS.get(cls)
    if plan is None:
        plan = _PLANS[cls] = tuple((slot, _kind(getattr(msg, slot)), type(getattr(msg, slot)))
                                   for slot in cls.__slots__)
    return plan


_CLONERS: dict = {}


def clone(msg):
    """A copy of a generated rosidl message that shares no mutable state with ``msg`` (numpy arrays,
    array.array and list fields copied, nested messages cloned), without the generated constructors
    and setters (the slots are copied as they are: ``msg`` already passed its setters).

    Per class, a function generated from the first message of the class (:func:`_cloner`) copies
    each slot by the kind of value it held then; a slot holding another type of value goes through
    :func:`clone_generic` (what this function did for every slot before, ~3x slower)."""
    fn = _CLONERS.get(type(msg))
    if fn is None:
        fn = _cloner(msg)
    return fn(msg)


def _cloner(msg):
    """Generate (and cache) the clone function of ``type(msg)`` from the kinds of ``msg``'s slots."""
    cls = type(msg)
    ns: dict = {"_new": cls.__new__, "_generic": _copy_value, "_clone": clone}
    lines = ["def clone(m):", f"    n = _new(_C)"]
    ns["_C"] = cls
    for i, (slot, kind, planned) in enumerate(_plan(msg)):
        ns[f"_T{i}"] = planned
        lines.append(f"    v = m.{slot}")
        if kind == _ARRAY:
            copy = "v.copy()"
        elif kind == _MESSAGE:          # the nested class's own generated function
            sub = getattr(msg, slot)
            ns[f"_c{i}"] = _CLONERS.get(type(sub)) or _cloner(sub)
            copy = f"_c{i}(v)"
        elif kind == _PYARRAY:
            copy = "_pyarray(v.typecode, v)"
            ns["_pyarray"] = array.array
        elif kind == _LIST:
            copy = "_generic(v)"
        else:
            copy = "v"
        lines.append(f"    n.{slot} = {copy} if type(v) is _T{i} else _generic(v)")
    lines.append("    return n")
    exec(compile("\n".join(lines) + "\n", f"<clone {cls.__name__}>", "exec"), ns)
    fn = _CLONERS[cls] = ns["clone"]
    return fn


def _copy_value(v):
    """The copy of one slot value, by what it is (numpy array, message, list, array.array, or shared)."""
    kind = _kind(v)
    if kind == _ARRAY:
        return v.copy()
    if kind == _MESSAGE:
        return clone(v)
    if kind == _LIST:
        return [clone(x) if hasattr(type(x), "_fields_and_field_types") else x for x in v]
    if kind == _PYARRAY:
        return array.array(v.typecode, v)
    return v


def clone_generic(msg):
    """:func:`clone` without the generated function (slot by slot, the kind decided per value)."""
    cls = type(msg)
    new = cls.__new__(cls)
    for slot, kind, planned in _plan(msg):
        v = getattr(msg, slot)
        if type(v) is not planned:                  # not the planned type: decide for this value
            kind = _kind(v)
        if kind == _ARRAY:
            v = v.copy()
        elif kind == _MESSAGE:
            v = clone(v)
        elif kind == _LIST:
            v = [clone(x) if hasattr(type(x), "_fields_and_field_types") else x for x in v]
        elif kind == _PYARRAY:
            v = array.array(v.typecode, v)
        setattr(new, slot, v)
    return new


#: a subscription attribute: its local deliveries run at background priority (``quadmanip_ros.spin.background``)
BACKGROUND_ATTR = "quadmanip_background"


#: a subscription attribute: the loop delivers the newest message of a backlog only (``quadmanip_ros.spin.latest_only``)
LATEST_ONLY_ATTR = "quadmanip_latest_only"


class _Detached:
    """What the routes need of a subscription whose DDS reader was destroyed (:meth:`LocalBus.detach`)."""

    __slots__ = ("topic_name", "msg_type", "callback", BACKGROUND_ATTR, LATEST_ONLY_ATTR)

    def __init__(self, sub):
        self.topic_name, self.msg_type, self.callback = sub.topic_name, sub.msg_type, sub.callback
        setattr(self, BACKGROUND_ATTR, bool(getattr(sub, BACKGROUND_ATTR, False)))
        setattr(self, LATEST_ONLY_ATTR, bool(getattr(sub, LATEST_ONLY_ATTR, False)))


def type_name(cls) -> str:
    """``pkg/msg/Type`` of a generated message class."""
    return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"


def eligible_sub(sub) -> bool:
    """A subscription local delivery (and a loop link) may serve: message-only callback, not raw,
    volatile."""
    if type(sub) is _Detached:
        return True
    return (not sub.raw and sub._callback_type is sub.CallbackType.MessageOnly
            and sub.qos_profile.durability == DurabilityPolicy.VOLATILE)


def _eligible_pub(pub) -> bool:
    return pub.qos_profile.durability == DurabilityPolicy.VOLATILE


class LocalBus:
    """The routes of one process (see the module docstring). ``stats`` rows are the lean loop's
    per-node ``[take ns, callback ns, takes, calls, skipped]`` lists, so local deliveries count as
    callbacks of the receiving node."""

    def __init__(self, defer_dds: bool = True, detach: bool = True, background: bool = False,
                 background_max_wait_ns: int = 10_000_000, linked: dict | None = None):
        self.queue: deque = deque()
        # topic -> type of the topics a peer process sends through a loop link (quadmanip_ros.link)
        self.linked: dict = dict(linked or {})
        self.link_routes: dict = {}                 # topic -> (message class, [(callback, stats row)], latest only)
        self.background_enabled = background
        self.background: dict = {}                  # callback -> (stats row, newest message, queued at ns)
        self.background_max_wait_ns = background_max_wait_ns
        self.background_runs = 0
        self.background_skipped = 0                 # older background messages replaced by a newer one
        self.defer_dds = defer_dds
        self.detach_enabled = detach
        self.seen = False                           # a message went through a route (the run has started)
        self.detached = 0                           # DDS readers destroyed by detach()
        self._skipped: list = []                    # (node, subscription) left out of the wait set
        self._detached: dict[int, list] = {}        # id(node) -> its _Detached routes, in creation order
        self.deferred: deque = deque()              # (DDS publish, message) to send when a drain ends
        self._orig_publish: dict[int, object] = {}
        self.local_topics: dict[str, int] = {}      # topic -> local subscriptions fed by local publishers
        self.fanout_topics: dict[str, int] = {}     # topic -> local subscriptions fed by one DDS take
        self.delivered = 0

    def build(self, nodes, stats_of) -> tuple[set, dict]:
        """Route the topics of ``nodes``. Returns (``skip``: ids of the subscriptions the wait set must
        leave out, ``fanout``: id of the one subscription taken for a fanned-out topic -> the list of
        (callback, stats row) to call with its message)."""
        subs: dict[tuple, list] = {}
        pubs: dict[tuple, list] = {}
        node_of: dict[int, object] = {}
        for node in nodes:
            st = stats_of(node)
            for s in list(node.subscriptions) + self._detached.get(id(node), []):
                if eligible_sub(s):
                    subs.setdefault((s.topic_name, s.msg_type), []).append((s, st))
                    node_of[id(s)] = node
            for p in node.publishers:
                if _eligible_pub(p):
                    pubs.setdefault((p.topic_name, p.msg_type), []).append(p)
        # restore every publisher wrapped by an earlier build
        for node in nodes:
            for p in node.publishers:
                orig = self._orig_publish.get(id(p))
                if orig is not None:
                    p.publish = orig
        skip: set = set()
        fanout: dict = {}
        self.local_topics, self.fanout_topics = {}, {}
        self.link_routes = {}
        for key, readers in subs.items():
            targets = [(s.callback, st) for s, st in readers]
            if key[0] in self.linked and type_name(key[1]) == self.linked[key[0]]:
                # a peer process sends this topic through a link: every reader here is served by it
                self.link_routes[key[0]] = (key[1], targets, bool(getattr(readers[0][0], LATEST_ONLY_ATTR, False)))
                if key in pubs:         # published here too: local delivery as well
                    for p in pubs[key]:
                        self._wrap(p, (targets, []))
                    self.local_topics[key[0]] = len(readers)
                skip.update(id(s) for s, _ in readers)
                continue
            if key in pubs:
                is_bg = [self.background_enabled and bool(getattr(s, BACKGROUND_ATTR, False)) for s, _ in readers]
                now = [t for t, b in zip(targets, is_bg) if not b]
                later = [t for t, b in zip(targets, is_bg) if b]
                for p in pubs[key]:
                    self._wrap(p, (now, later))
                skipped = [s for s, _ in readers]
                self.local_topics[key[0]] = len(readers)
            elif len(readers) > 1 and type(readers[0][0]) is not _Detached:
                first = readers[0][0]
                fanout[id(first)] = targets
                skipped = [s for s, _ in readers[1:]]
                self.fanout_topics[key[0]] = len(readers)
            else:
                continue
            skip.update(id(s) for s in skipped)
        self._skipped = [(node_of[id(s)], s) for s in (x for readers in subs.values() for x, _ in readers)
                         if id(s) in skip and type(s) is not _Detached]
        return skip, fanout

    def detach_due(self) -> bool:
        """The run has started and some served DDS readers are still there (:meth:`detach`)."""
        return self.detach_enabled and self.seen and bool(self._skipped)

    def detach(self) -> int:
        """Destroy the DDS readers of the subscriptions the routes serve (left out of the wait set),
        keeping their routes. Call once the run has started (:attr:`seen`): until then they are part of
        the graph that the start-up barriers count (quadmanip_ros.readiness, the plant's
        ``_graph_ready``), and the barriers are one-shot. Each such reader still received every
        sample: Fast DDS delivers to a matched reader whether or not it is ever taken, ~18 µs of the
        publisher's CPU per reader and message here (docs/performance.md, "Session 7"). Returns how
        many were destroyed; the loop must rebuild (destroying sets the executor stale)."""
        n = 0
        for node, sub in self._skipped:
            if sub in node.subscriptions:
                self._detached.setdefault(id(node), []).append(_Detached(sub))
                node.destroy_subscription(sub)
                n += 1
        self._skipped = []
        self.detached += n
        return n

    def _wrap(self, pub, targets) -> None:
        orig = self._orig_publish.setdefault(id(pub), pub.publish)
        queue = self.queue

        if self.defer_dds:
            def publish(msg, _orig=orig, _targets=targets, _append=queue.append, _defer=self.deferred.append):
                if isinstance(msg, bytes):
                    _orig(msg)
                    return
                copy = clone(msg)           # the node refills ``msg`` in place; the copy is never changed
                _append((_targets, copy))
                _defer((_orig, copy))
        else:
            def publish(msg, _orig=orig, _targets=targets, _append=queue.append):
                _orig(msg)
                if not isinstance(msg, bytes):
                    _append((_targets, clone(msg)))
        pub.publish = publish

    def drain(self, budget_ns: int | None = None, pc=time.perf_counter_ns) -> None:
        """Deliver queued messages until the queue is empty or ``budget_ns`` (default
        :data:`DRAIN_BUDGET_NS`) of wall time has passed (in the `single` deployment the whole lockstep
        loop is local: without a budget the timers and services of the process would wait until the
        run ends)."""
        if budget_ns is None:
            budget_ns = DRAIN_BUDGET_NS
        q = self.queue
        t_end = pc() + budget_ns
        self.seen = True
        bg = self.background
        try:
            while q and pc() < t_end:
                (targets, later), msg = q.popleft()
                for cb, st in targets:
                    t0 = pc()
                    cb(msg)
                    st[1] += pc() - t0
                    st[3] += 1
                for cb, st in later:        # background: the newest message only, when the loop is idle
                    old = bg.get(cb)
                    if old is None:
                        bg[cb] = (st, msg, pc())
                    else:                   # replaced in place: the entry keeps its place and its age
                        bg[cb] = (st, msg, old[2])
                        self.background_skipped += 1
                        st[4] += 1
                self.delivered += 1
        finally:
            d = self.deferred
            while d:
                publish, msg = d.popleft()
                publish(msg)

    def background_due(self, now_ns: int) -> bool:
        """A background delivery has waited ``background_max_wait_ns``: it runs even if the loop is busy."""
        bg = self.background
        return bool(bg) and now_ns - next(iter(bg.values()))[2] >= self.background_max_wait_ns

    def run_background(self, pc=time.perf_counter_ns) -> None:
        """Deliver the oldest pending background message (then drain what its callback published)."""
        bg = self.background
        if not bg:
            return
        cb = next(iter(bg))
        st, msg, _ = bg.pop(cb)
        t0 = pc()
        cb(msg)
        st[1] += pc() - t0
        st[3] += 1
        self.background_runs += 1
        self.drain()

    def describe(self) -> dict:
        return {"local": dict(self.local_topics), "fanout": dict(self.fanout_topics),
                "linked": {t: len(r[1]) for t, r in self.link_routes.items()}, "delivered": self.delivered,
                "detached": self.detached, "background_runs": self.background_runs,
                "background_skipped": self.background_skipped}
