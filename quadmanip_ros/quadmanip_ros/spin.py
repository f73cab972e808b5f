"""Run rclpy nodes until SIGINT/SIGTERM, with a clean shutdown.

The default executor is the lean loop below (`lean`), driven by a Python loop that checks a
stop flag set by our SIGINT/SIGTERM handlers (rclpy's own handlers are disabled so that ours run). A
node may also request the stop itself (e.g. the plant when its scenario ends) through `Stopper.stop()`.

`QUADMANIP_EXECUTOR` (or `executor=`) selects, for every node process of a run:
- `single`: rclpy's plain `SingleThreadedExecutor.spin_once` (the benchmark's baseline). Costs ~0.5 ms of Python per call over the
  four nodes of the flight-computer container: it rebuilds its wait set from every entity (and
  generators, tasks) on each call, several times per tick.
- `lean`: `LeanLoop` below: the same nodes registered with a `SingleThreadedExecutor` subclass, but the
  loop keeps one rcl wait set over the subscriptions and timers (rebuilt only when an entity is
  created or destroyed), takes one message from each ready subscription per turn and calls the
  callbacks directly, in the order the nodes were added; messages between nodes of the process are
  delivered locally (`quadmanip_ros.localbus`, ``QUADMANIP_LOCAL_DELIVERY``); services, clients, guard conditions and QoS event handlers are polled
  every 0.1 s. The default: 2-3.5x the baseline in every deployment, measured side by side
  (docs/performance.md, "Executors and transport").
- `events`: `rclpy.experimental.EventsExecutor` (Jazzy wheels, rclpy 7.1.6), driven by the same
  `spin_once` loop: its `spin_until_future_complete` and `spin` never hand control back to the
  interpreter, so Python signal handlers and a stop requested from a timer are not seen; `spin_once`
  returns (SIGINT/SIGTERM end the nodes cleanly), but raises SystemError for raw subscriptions whose
  callback takes the message info (the recorder keeps its own loop).

Each loop returns to Python at least every 0.1 s, so signals are seen. At shutdown every process
prints `PUBLISHED {topic: n}` (each publisher's `publish` is counted) and, with `lean`,
`EXECUTOR_STATS {node: {take_us, callback_us, takes, calls}}`, which `./quadmanip bench` reads;
`QUADMANIP_PROFILE=DIR` writes a cProfile of the spin loop to DIR.
"""
from __future__ import annotations

import json
import os
import signal
import sys
import time
from typing import Callable, Sequence

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from . import gcstats
from .ddsgate import DdsGate
from .ddsgate import enabled as gate_enabled
from .link import ArrivalClock, Links, spin_us, spin_when_from_env, wait_readable
from .localbus import BACKGROUND_ATTR, LATEST_ONLY_ATTR, LocalBus, eligible_sub, type_name
from .rtsched import enter_fifo, loop_fifo_from_env
from .tap import RecordTap


class Stopper:
    def __init__(self):
        self.future: Future | None = None
        self.reason = ""
        self.exit_code = 0

    def stop(self, reason: str = "", exit_code: int = 0) -> None:
        if self.future is not None and not self.future.done():
            self.reason, self.exit_code = reason, exit_code
            self.future.set_result(reason)


#: a node attribute: an object with ``start()`` and ``finish() -> dict | None`` that runs the node in its
#: own thread and loop (the hosted recorder, ``quadmanip_bringup.recorder_node.HostedRecorder``);
#: :func:`run_nodes` does not add such a node to its executor
OWN_LOOP_ATTR = "quadmanip_own_loop"


def latest_only(sub, on: bool = True):
    """Mark a subscription *latest only*: the lean loop takes its queue empty and calls the callback
    with the newest message alone; the older ones are skipped (counted per node as ``skipped`` in
    ``EXECUTOR_STATS``). For realtime inputs where working off a backlog only adds latency (the
    controllers' measurement). The other executors deliver every message. Returns ``sub``."""
    setattr(sub, LATEST_ONLY_ATTR, bool(on))
    return sub


def _env_flag(name: str, default: str) -> bool:
    """An on/off switch from the environment: anything but 0, false, no or empty is on."""
    return os.environ.get(name, default) not in ("0", "false", "no", "")


def local_delivery_enabled() -> bool:
    """``QUADMANIP_LOCAL_DELIVERY`` (default 1): the lean loop delivers messages between the nodes of
    one process locally (``quadmanip_ros.localbus``); 0 sends every message through DDS."""
    return _env_flag("QUADMANIP_LOCAL_DELIVERY", "1")


def background(sub, on: bool = True):
    """Mark a subscription *background*: with local delivery, the lean loop runs its callback only when
    nothing else is ready (or it has waited 10 ms), on the newest message alone
    (``quadmanip_ros.localbus``). For work off the control path that tolerates a tick of staleness.
    Other executors and DDS deliveries ignore the mark. Returns ``sub``."""
    setattr(sub, BACKGROUND_ATTR, bool(on))
    return sub


def local_background_enabled() -> bool:
    """``QUADMANIP_LOCAL_BACKGROUND`` (default 0): honour :func:`background` marks. Off by default: in
    realtime it raised the commands answered from 85-91 % to 97 % of the ticks, but the estimator
    then published for only 54-57 % of them, against 85-91 % (docs/performance.md, "Session 7")."""
    return _env_flag("QUADMANIP_LOCAL_BACKGROUND", "0")


def local_detach_enabled() -> bool:
    """``QUADMANIP_LOCAL_DETACH`` (default 1): once the run has started, the lean loop destroys the DDS
    readers of the subscriptions that local delivery serves (``LocalBus.detach``)."""
    return _env_flag("QUADMANIP_LOCAL_DETACH", "1")


def local_defer_enabled() -> bool:
    """``QUADMANIP_LOCAL_DEFER`` (default 1): with local delivery, a locally read topic goes to DDS when
    the drain that delivered it ends (``quadmanip_ros.localbus``)."""
    return _env_flag("QUADMANIP_LOCAL_DEFER", "1")


def default_executor() -> str:
    """The executor kind of ``run_nodes`` (and the recorder): ``QUADMANIP_EXECUTOR`` or the default."""
    return os.environ.get("QUADMANIP_EXECUTOR", "lean")


EXECUTORS = ("single", "events", "lean")


def make_executor(kind: str = "events"):
    if kind in ("events", "events-future"):
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    if kind == "single":
        return SingleThreadedExecutor()
    if kind == "lean":
        return LeanExecutor()
    raise ValueError(f"unknown executor {kind!r} ({' | '.join(EXECUTORS)})")


def loop_topics(nodes, subscribe: bool = True) -> tuple[dict[str, str], dict[str, str]]:
    """({topic: type} published, {topic: type} subscribed) by ``nodes``, as a loop link's hello says
    it: volatile publishers; subscriptions local delivery may serve (none without ``subscribe``: a
    process whose loop cannot read links asks for none)."""
    from rclpy.qos import DurabilityPolicy
    pubs: dict[str, str] = {}
    subs: dict[str, str] = {}
    for n in nodes:
        for p in n.publishers:
            if p.qos_profile.durability == DurabilityPolicy.VOLATILE:
                pubs[p.topic_name] = type_name(p.msg_type)
        if subscribe:
            for sb in n.subscriptions:
                if eligible_sub(sb):
                    subs[sb.topic_name] = type_name(sb.msg_type)
    return pubs, subs


def count_publishes(nodes, cost: bool = False) -> dict[str, list]:
    """Wrap every publisher's ``publish`` of ``nodes`` with a counter (one list per topic, shared by
    the publishers of a topic in this process); what ``run_nodes`` prints as ``PUBLISHED``. With
    ``cost`` (``QUADMANIP_PUBLISH_COST=1``) the list also sums the wall and thread-CPU ns spent in
    ``publish`` (printed as ``PUBLISH_COST``, µs per call)."""
    counts: dict[str, list] = {}
    for node in nodes:
        for pub in node.publishers:
            c = counts.setdefault(pub.topic_name, [0, 0, 0])
            publish = pub.publish
            if cost:
                def counted(msg, _publish=publish, _c=c, _pc=time.perf_counter_ns, _tt=time.thread_time_ns):
                    t0, c0 = _pc(), _tt()
                    _publish(msg)
                    _c[1] += _pc() - t0
                    _c[2] += _tt() - c0
                    _c[0] += 1
            else:
                def counted(msg, _publish=publish, _c=c):
                    _c[0] += 1
                    _publish(msg)
            pub.publish = counted
    return counts


def run_nodes(factories: Sequence[Callable], args: list[str] | None = None, executor: str | None = None,
              drain_s: float = 0.2) -> int:
    """Create the nodes (each factory gets the Stopper), spin them until a signal or a stop request,
    spin ``drain_s`` more for the work in flight, destroy them, shut rclpy down. Returns the exit code.

    ``executor``: "single" (default; ``QUADMANIP_EXECUTOR`` overrides it) or "events", both driven by
    ``spin_once(timeout_sec=0.1)`` in this Python loop (so signal handlers and stop requests are seen)."""
    executor = executor or default_executor()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stopper = Stopper()
    ex = make_executor(executor)
    stopper.future = Future(executor=ex)

    def on_signal(signum, _frame):
        stopper.stop(f"signal {signal.Signals(signum).name}", 0)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    nodes = []
    own: list = []          # the nodes with a loop of their own (OWN_LOOP_ATTR), not yet finished
    loop = None
    published = None
    tap = None
    links = None
    gate = None
    try:
        for f in factories:
            nodes.append(f(stopper))
        own = [getattr(n, OWN_LOOP_ATTR) for n in nodes if getattr(n, OWN_LOOP_ATTR, None) is not None]
        for n in nodes:
            if getattr(n, OWN_LOOP_ATTR, None) is None:
                ex.add_node(n)
        for o in own:
            o.start()
        # the DDS gate (quadmanip_ros.ddsgate) on rclpy's own publish, inside every other wrapper: a
        # topic no DDS reader matched is not handed to DDS, and is still counted, tapped and delivered
        gate = DdsGate() if gate_enabled() else None
        if gate is not None:
            gate.wrap_nodes(nodes)
        publish_cost = os.environ.get("QUADMANIP_PUBLISH_COST", "0") == "1"
        published = count_publishes(nodes, cost=publish_cost)
        # the record tap (quadmanip_ros.tap) after the counters: what it sends was counted as published
        tap = RecordTap.from_env()
        if tap is not None:
            tap.wrap_nodes(nodes)
        # the loop links to the other node processes of the run (quadmanip_ros.link), outside the tap:
        # a linked message goes to its peer first, then to DDS and the tap
        links = Links.from_env()
        lean_local = executor == "lean" and local_delivery_enabled()
        if links is not None:
            links.handshake(*loop_topics(nodes, subscribe=lean_local))
            links.wrap_nodes(nodes)
        # the cyclic GC (quadmanip_ros.gcstats): what start-up left frozen, then the loop's collections counted
        print("GC_POLICY " + json.dumps(gcstats.apply(gcstats.policy_from_env())), flush=True)
        gc_stats = gcstats.GcStats().start()
        fifo = loop_fifo_from_env()     # the runner's QUADMANIP_RT_PRIORITY, taken as the loop starts
        if fifo is not None:
            if own:             # a hosted recorder's thread would go with it: it stays below the loop
                print("SCHED " + json.dumps({"priority": None, "skipped": "a node with its own loop (hosted "
                                             "recorder) is in this process"}), flush=True)
            else:
                print("SCHED " + json.dumps(enter_fifo(fifo)), flush=True)
        if executor == "lean":
            loop = LeanLoop(ex, links=links if lean_local else None)
            spin_once = loop.spin_once
        else:
            spin_once = lambda timeout_s: ex.spin_once(timeout_sec=timeout_s)  # noqa: E731
        if tap is not None and tap.batch_bytes:
            if executor == "events-future":     # no turn of ours to release a batch after
                tap.batch_bytes = 0
            else:                               # the tap's batch is written after every turn
                def spin_once(timeout_s, _turn=spin_once, _release=tap.release):
                    _turn(timeout_s)
                    _release()
        profile_dir = os.environ.get("QUADMANIP_PROFILE")  # cProfile of the spin loop, one file a process
        if profile_dir:
            import cProfile
            os.makedirs(profile_dir, exist_ok=True)
            prof = cProfile.Profile()
            prof.enable()
        if executor == "events-future":
            ex.spin_until_future_complete(stopper.future)
        else:
            while not stopper.future.done():
                spin_once(0.1)
        gc_stats.stop()
        print("GC " + json.dumps(gc_stats.describe()), flush=True)
        if profile_dir:
            prof.disable()
            names = "+".join(n.get_name() for n in nodes)
            prof.dump_stats(os.path.join(profile_dir, f"{names}-{os.getpid()}.prof"))
        # Let the other nodes of this process finish the work in flight before they are destroyed:
        # in lockstep the plant ends the run on the last command, while the estimator of the same
        # process still has that tick's DOb output queued (its estimate was lost otherwise).
        # Not after a fault stop (non-zero exit code): the faulting node would keep reporting it.
        t_end = time.monotonic() + (drain_s if stopper.exit_code == 0 else 0.0)
        while time.monotonic() < t_end:
            spin_once(0.02)
        while own:          # the hosted nodes (recorder) finish while every node of the process lives
            summary = own.pop(0).finish()
            if (summary is None or summary.get("failed")) and stopper.exit_code == 0:
                stopper.exit_code = 1
        if publish_cost:
            print("PUBLISH_COST " + json.dumps({t: {"wall_us": round(c[1] / c[0] / 1e3, 1), "cpu_us": round(c[2] / c[0] / 1e3, 1)}
                                                 for t, c in published.items() if c[0]}), flush=True)
        if loop is not None:
            print("EXECUTOR_STATS " + json.dumps(loop.stats_us()), flush=True)
            # the poll budget this process had (QUADMANIP_SPIN_US), how often a poll ran out, when it
            # polled (QUADMANIP_SPIN_WHEN) and, polling when due, the input period it found [µs]
            arr = loop.arrivals
            print("SPIN " + json.dumps({"us": loop.spin_ns / 1e3, "ran_out": loop.spin_misses,
                                        "when": "due" if arr is not None else "now",
                                        "period_us": round(arr.period / 1e3, 1) if arr is not None and arr.period else None}),
                  flush=True)
            if loop.bus is not None:
                print("LOCAL_DELIVERY " + json.dumps(loop.bus.describe()), flush=True)
    finally:
        if published is not None:   # also when a node's fault ended the loop (e.g. the plant's state diverged)
            print("PUBLISHED " + json.dumps({t: c[0] for t, c in published.items()}), flush=True)
        while own:          # a fault ended the loop: still close what they wrote (no waiting for counts)
            try:
                own.pop(0).finish(second=True)
            except Exception as exc:
                print(f"error while finishing a node with its own loop: {exc}", file=sys.stderr, flush=True)
        if gate is not None:
            print("DDS_GATE " + json.dumps({"skipped": gate.counts()}), flush=True)
        if tap is not None:     # the end frame: what this process sent the recorder and dropped
            closed = tap.close()    # counted after: a spill the recorder never took counts as dropped
            print("TAP " + json.dumps({**tap.counts(), "closed": closed}), flush=True)
        if links is not None:
            print("LINKS " + json.dumps({**links.counts(), "unrouted": loop.link_unrouted if loop is not None else 0}), flush=True)
            links.close()
        if loop is not None:
            loop.close()
        for n in nodes:
            if getattr(n, OWN_LOOP_ATTR, None) is not None:
                continue        # closed by its own loop (finish)
            close = getattr(n, "close", None)
            if close is not None:
                try:
                    close()
                except Exception as exc:  # finalisation errors must be visible, not fatal to others
                    print(f"[{n.get_name()}] error while closing: {exc}", file=sys.stderr, flush=True)
        for n in nodes:
            n.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown()
    return stopper.exit_code


# ---------------------------------------------------------------------------------------- lean loop
class LeanExecutor(SingleThreadedExecutor):
    """A SingleThreadedExecutor (nodes register with it as usual) that the lean loop drives. Its
    ``wake()`` -- called by rclpy whenever a node creates or destroys an entity -- marks the lean
    loop's wait set stale."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.stale = True
        self.order: list = []        # nodes in the order they were added: the lean loop's priority

    def wake(self) -> None:
        self.stale = True
        super().wake()

    def add_node(self, node) -> bool:
        self.stale = True
        if node not in self.order:
            self.order.append(node)
        return super().add_node(node)

    def remove_node(self, node) -> None:
        self.stale = True
        if node in self.order:
            self.order.remove(node)
        super().remove_node(node)


def spin_ns_from_env() -> int:
    """The lean loop's poll budget [ns] from ``QUADMANIP_SPIN_US`` (µs; unset or empty: 0, off). A
    per-role value (``controllers:600``) is for the runner, which gives each node process its
    number (``quadmanip_bringup.runner.spin_plan``); a process started by hand needs the number."""
    v = os.environ.get("QUADMANIP_SPIN_US", "")
    try:
        return int(spin_us(v) * 1e3)
    except ValueError:
        raise ValueError(f"QUADMANIP_SPIN_US={v!r}: a node process needs one number of microseconds >= 0 "
                         "(per-role values such as controllers:600 are for the runner)") from None


class LeanLoop:
    """The per-tick path of ``QUADMANIP_EXECUTOR=lean``: one rcl wait set over every subscription and
    timer of the executor's nodes, kept (handles entered once) until an entity is created or
    destroyed; after a wait, each ready timer is called and one message is taken from each ready
    subscription (take + callback; fair between topics), without Python-side tasks, generators or per-call
    wait-set construction. Services (parameter services), clients, guard conditions and waitables
    (QoS event handlers) are polled every ``slow_period_s`` through a second, zero-timeout wait set.

    Callbacks must be plain functions (no coroutines); callback groups are not consulted (one
    thread). ``stats``: per node, µs spent in takes and in callbacks and their counts (printed by
    ``run_nodes`` as ``EXECUTOR_STATS``)."""

    #: with loop links, how often the loop looks at DDS (the subscriptions no link serves, e.g. a
    #: console's references): the longest such a message waits
    RCL_POLL_NS = 10_000_000

    def __init__(self, executor: LeanExecutor, slow_period_s: float = 0.1, local: bool | None = None,
                 links: "Links | None" = None):
        from rclpy.impl.implementation_singleton import rclpy_implementation
        from .cdr import default_deserializer
        self._rclpy = rclpy_implementation
        self._deserialize = default_deserializer()
        self.ex = executor
        if local is None:
            local = local_delivery_enabled()
        self.links = links if local else None       # the links need the bus's routes
        self.link_unrouted = 0                      # link frames of a topic without a subscription here
        self.bus = LocalBus(defer_dds=local_defer_enabled(), detach=local_detach_enabled(),
                            background=local_background_enabled(),
                            linked=self.links.served if self.links is not None else None) if local else None
        # Busy-poll for up to spin_ns before a blocking wait (QUADMANIP_SPIN_US; unset here = 0, off; the
        # runner's auto sets 300 µs in lockstep where each node process has a CPU, runner.spin_plan): the
        # rcl wait, or the link pipes' select (link.wait_readable). On a VM whose idle vCPUs halt, the
        # first DDS call after a blocking wait costs several times a warm one (docs/performance.md,
        # "Wake-ups"), and a woken thread can wait ~1 ms for its vCPU ("Session 18"); polling keeps
        # the thread warm while the next message is due soon, at the price of the CPU spent polling.
        self.spin_ns = spin_ns_from_env()
        self.spin_misses = 0
        # QUADMANIP_SPIN_WHEN=due: poll around the time the next input is due (with links only), so
        # that a loop fed at a steady rate (realtime) polls a fraction of each period, not all of it
        self.arrivals = ArrivalClock() if self.spin_ns and spin_when_from_env() == "due" else None
        self.slow_period_ns = int(slow_period_s * 1e9)
        self.stats: dict[str, list] = {}
        self._stack = None
        self._next_slow = 0
        self._next_rcl_poll = 0
        self._timers_due = 0            # with links: perf_counter ns when the earliest timer is due

    # -- the entity sets
    def _close(self) -> None:
        if self._stack is not None:
            self._stack.close()
            self._stack = None

    def _build(self) -> None:
        from contextlib import ExitStack

        from rclpy.exceptions import InvalidHandle
        self._close()
        self.ex.stale = False
        stack = ExitStack()
        self._timers_due = 0            # a timer may have been created: look at them all next turn
        subs, timers, services, clients, guards, waitables = [], [], [], [], [], []
        for node in self.ex.order:
            # take ns, callback ns, takes, calls, messages skipped by latest-only subscriptions
            st = self.stats.setdefault(node.get_name(), [0, 0, 0, 0, 0])
            for kind, out, items in (("sub", subs, node.subscriptions), ("timer", timers, node.timers),
                                     ("srv", services, node.services), ("cli", clients, node.clients),
                                     ("gc", guards, node.guards)):
                for e in items:
                    try:
                        stack.enter_context(e.handle)
                    except InvalidHandle:
                        continue
                    out.append((e, st))
            for w in node.waitables:
                try:
                    stack.enter_context(w)
                except InvalidHandle:
                    continue
                waitables.append(w)
        stack.enter_context(self.ex.context.handle)
        self._stack = stack
        ctx = self.ex.context.handle
        skip, fanout = set(), {}
        if self.bus is not None:
            skip, fanout = self.bus.build(self.ex.order, lambda n: self.stats[n.get_name()])
        subs = [(s, st) for s, st in subs if id(s) not in skip]
        self._subs = {s.handle.pointer: (s, st, s.handle, s.msg_type, s.raw,
                                         s._callback_type is not s.CallbackType.MessageOnly,
                                         fanout.get(id(s)), bool(getattr(s, LATEST_ONLY_ATTR, False)))
                      for s, st in subs}
        self._timers = {t.handle.pointer: (t, st) for t, st in timers}
        self._sub_handles = [v[2] for v in self._subs.values()]
        self._timer_handles = [t.handle for t, _ in timers]
        self._ws = self._rclpy.WaitSet(len(subs), 0, len(timers), 0, 0, 0, ctx)
        self._services = {s.handle.pointer: s for s, _ in services}
        self._clients = {c.handle.pointer: c for c, _ in clients}
        self._guards = [g for g, _ in guards]
        self._waitables = waitables
        n_events = 0
        for w in waitables:
            n_events += w.get_num_entities().num_events
        self._slow_ws = self._rclpy.WaitSet(0, len(guards), 0, len(clients), len(services), n_events, ctx)

    # -- one turn
    def spin_once(self, timeout_s: float) -> None:
        bus = self.bus
        if bus is not None and bus.detach_due():
            bus.detach()                    # the run has started: the served readers go (stale -> rebuild)
        if self.ex.stale or self._stack is None:
            self._build()
        if self.bus is not None and self.bus.queue:     # left by a turn cut short by a rebuild
            self.bus.drain()
        pc = time.perf_counter_ns
        ws = self._ws
        bus = self.bus
        if bus is not None and bus.background and bus.background_due(pc()):
            bus.run_background()            # waited too long behind a busy loop
            if self.ex.stale:
                return
        timeout_ns = 0 if bus is not None and (bus.queue or bus.background) else int(timeout_s * 1e9)
        links = self.links
        if links is not None and (links.pending or links.readable):
            # Wait on the link pipes (the loop's messages from the other processes) instead of rcl: a
            # zero-timeout rcl wait costs ~80 µs here, ~200 µs of wall time right after a pipe wake-up
            # (docs/performance.md, "Session 13"). The timers are called when due; DDS (subscriptions
            # no link serves: a console's references, the run state) is looked at every RCL_POLL_NS.
            fds = links.readable
            if links.pending:
                ready = fds
            else:
                poll_in = 0
                if timeout_ns:
                    wait = self._timer_wait_ns()
                    now = pc()
                    self._timers_due = now + wait
                    timeout_ns = max(0, min(timeout_ns, wait, self._next_rcl_poll - now))
                    arrivals = self.arrivals
                    if arrivals is not None:        # poll around the earliest of the timer and the frames
                        due = arrivals.due(now)
                        if due is None or due > self._timers_due:
                            due = self._timers_due
                        poll_in = max(0, due - now - self.spin_ns // 2)
                ready, spun_out = wait_readable(fds, timeout_ns, self.spin_ns, poll_in)
                self.spin_misses += spun_out
                if ready and self.arrivals is not None:
                    self.arrivals.arrived(pc())
            if ready or links.pending:
                self._deliver_links(ready)
                if self.ex.stale:
                    return
            if pc() >= self._timers_due:    # not before the earliest timer is due (or not known)
                self._timers_due = 0
                self._run_due_timers()
                if self.ex.stale:
                    return
            now = pc()
            if now < self._next_rcl_poll and not (bus.queue or bus.background):
                if now >= self._next_slow:
                    self._next_slow = now + self.slow_period_ns
                    self._slow()
                return
            self._next_rcl_poll = now + self.RCL_POLL_NS
            timeout_ns = 0
        spin_until = pc() + self.spin_ns if self.spin_ns and timeout_ns else 0
        while True:
            ws.clear_entities()
            for h in self._sub_handles:
                ws.add_subscription(h)
            for h in self._timer_handles:
                ws.add_timer(h)
            if spin_until:                  # poll (zero-timeout waits) before blocking, see spin_ns
                ws.wait(0)
                ready_t = ws.get_ready_entities("timer")
                ready_s = ws.get_ready_entities("subscription")
                if ready_t or ready_s:
                    break
                if pc() < spin_until:
                    continue
                spin_until = 0
                self.spin_misses += 1
                continue
            ws.wait(timeout_ns)
            ready_t = ws.get_ready_entities("timer")
            ready_s = ws.get_ready_entities("subscription")
            break
        if not ready_t and not ready_s and bus is not None and bus.background and not bus.queue:
            bus.run_background()            # the loop is idle: the background work's turn
            if self.ex.stale:
                return
        for ptr in ready_t:
            if self._call_timer(*self._timers[ptr]):
                return
        # one take per ready subscription per turn (as rclpy's executors do): taking one subscription
        # empty let a topic that is refilled while it is served (the lockstep measurement: the next
        # one comes as soon as this one is answered) starve the others until their keep-last queues
        # overflowed (tests/test_fuzz_nodes.py lost console references that way)
        for ptr in ready_s:
            sub, st, h, cls, raw, with_info, fan, latest = self._subs[ptr]
            t0 = pc()
            taken = h.take_message(cls, raw)
            if latest and taken is not None:    # skip the backlog: only the newest message is delivered
                while True:
                    newer = h.take_message(cls, raw)
                    if newer is None:
                        break
                    taken = newer
                    st[4] += 1
            t1 = pc()
            st[0] += t1 - t0
            if taken is None:
                continue
            st[2] += 1
            if fan is not None:             # one take, every local subscriber of the topic
                bus.seen = True
                msg = taken[0]
                for fcb, fst in fan:
                    t2 = pc()
                    fcb(msg)
                    fst[1] += pc() - t2
                    fst[3] += 1
            else:
                if with_info:
                    sub.callback(taken[0], taken[1])
                else:
                    sub.callback(taken[0])
                st[1] += pc() - t1
                st[3] += 1
            if bus is not None and bus.queue:
                bus.drain()
            if self.ex.stale:
                return
        now = pc()
        if now >= self._next_slow:
            self._next_slow = now + self.slow_period_ns
            self._slow()

    def _call_timer(self, tmr, st) -> bool:
        """Call ``tmr`` if it is due (rcl reports cancelled timers ready: they are not), then drain the
        local queue. True if the loop must rebuild (an entity was created or destroyed)."""
        h = tmr.handle
        try:
            if not h.is_timer_ready():
                return False
        except Exception:           # destroyed meanwhile: the rebuild drops it
            return self.ex.stale
        pc = time.perf_counter_ns
        t0 = pc()
        h.call_timer()
        tmr.callback()
        st[1] += pc() - t0
        st[3] += 1
        if self.bus is not None and self.bus.queue:
            self.bus.drain()
        return self.ex.stale

    def _run_due_timers(self) -> None:
        """Call the loop's timers that are due (what a wait would have reported)."""
        for tmr, st in list(self._timers.values()):
            if self._call_timer(tmr, st):
                return

    def _timer_wait_ns(self) -> int:
        """ns until the next timer of the loop is due (0 if one is due; RCL_POLL_NS if none)."""
        best = self.RCL_POLL_NS
        for h in self._timer_handles:
            try:
                left = h.time_until_next_call()
            except Exception:       # a timer destroyed meanwhile: the rebuild will drop it
                continue
            if left is not None and left < best:
                best = max(0, left)
        return best

    def _deliver_links(self, ready_fds) -> None:
        """Read the ready link pipes and hand each message to the subscriptions its route serves (the
        deserialisation counts as the first one's take; a latest-only route gets the newest message
        of the read, the older ones count as skipped); drain the local queue after each."""
        bus = self.bus
        routes = bus.link_routes
        batch = list(self.links.read_ready(ready_fds))
        if not batch:
            return
        newest = {t: k for k, (t, _) in enumerate(batch)}
        pc = time.perf_counter_ns
        deserialize = self._deserialize
        for k, (topic, data) in enumerate(batch):
            route = routes.get(topic)
            if route is None:
                self.link_unrouted += 1
                continue
            cls, targets, latest = route
            st0 = targets[0][1]
            if latest and newest[topic] != k:
                st0[4] += 1
                continue
            t0 = pc()
            msg = deserialize(data, cls)
            st0[0] += pc() - t0
            st0[2] += 1
            bus.seen = True
            for cb, st in targets:
                t2 = pc()
                cb(msg)
                st[1] += pc() - t2
                st[3] += 1
            if bus.queue:
                bus.drain()

    def _slow(self) -> None:
        """Services, clients, guard conditions and waitables: a zero-timeout wait, then dispatch."""
        ws = self._slow_ws
        ws.clear_entities()
        for s in self._services.values():
            ws.add_service(s.handle)
        for c in self._clients.values():
            ws.add_client(c.handle)
        for g in self._guards:
            ws.add_guard_condition(g.handle)
        for w in self._waitables:
            w.add_to_wait_set(ws)
        ws.wait(0)
        for ptr in ws.get_ready_entities("service"):
            srv = self._services[ptr]
            request, header = srv.handle.service_take_request(srv.srv_type.Request)
            if header is not None:
                srv.send_response(srv.callback(request, srv.srv_type.Response()), header)
        for ptr in ws.get_ready_entities("client"):
            cli = self._clients[ptr]
            header, response = cli.handle.take_response(cli.srv_type.Response)
            if header is not None:
                try:
                    fut = cli.get_pending_request(header.request_id.sequence_number)
                except KeyError:
                    continue
                fut._set_executor(self.ex)
                fut.set_result(response)
        ready_g = ws.get_ready_entities("guard_condition")
        for g in self._guards:
            if g.handle.pointer in ready_g and g.callback is not None:
                g.callback()
        for w in self._waitables:
            if w.is_ready(ws):
                data = w.take_data()
                coro = w.execute(data)
                try:
                    while True:
                        coro.send(None)
                except StopIteration:
                    pass

    def close(self) -> None:
        self._close()

    def stats_us(self) -> dict:
        return {name: {"take_us": st[0] / 1e3, "callback_us": st[1] / 1e3, "takes": st[2], "calls": st[3],
                       "skipped": st[4]}
                for name, st in self.stats.items()}
