"""Run rclpy nodes until SIGINT/SIGTERM, with a clean shutdown.

The default executor is rclpy's `SingleThreadedExecutor`, driven by a `spin_once` loop that checks a
stop flag set by our SIGINT/SIGTERM handlers (rclpy's own handlers are disabled so that ours run). A
node may also request the stop itself (e.g. the plant when its scenario ends) through `Stopper.stop()`.

`rclpy.experimental.EventsExecutor` (Jazzy wheels, rclpy 7.1.6) is available as `executor="events"`
(or `QUADMANIP_EXECUTOR=events` for every node process of a run), driven by the same `spin_once`
loop: `spin_until_future_complete` and `spin` never hand control back to the interpreter, so Python
signal handlers and a stop requested from a timer are not seen (the process had to be SIGKILLed);
`spin_once` does return (SIGINT/SIGTERM end the nodes cleanly), but raises SystemError for raw
subscriptions whose callback takes the message info (the recorder keeps its own loop).
Measured (docs/performance.md): an idle `SingleThreadedExecutor.spin_once` over the four nodes of the
flight-computer container costs ~0.5 ms of Python (the wait set is rebuilt from every entity on each
call, several times per tick); `EventsExecutor` makes the lockstep graph ~3x faster. It is not the
default yet: at that speed the lockstep start-up race (a reader not yet matched when the first
messages flow) shows up more often in the bit-for-bit test (docs/performance.md, "ROS graph").
"""
from __future__ import annotations

import os
import signal
import sys
import time
from typing import Callable, Sequence

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future


class Stopper:
    def __init__(self):
        self.future: Future | None = None
        self.reason = ""
        self.exit_code = 0

    def stop(self, reason: str = "", exit_code: int = 0) -> None:
        if self.future is not None and not self.future.done():
            self.reason, self.exit_code = reason, exit_code
            self.future.set_result(reason)


def default_executor() -> str:
    """The executor kind of ``run_nodes`` (and the recorder): ``QUADMANIP_EXECUTOR`` or the default."""
    return os.environ.get("QUADMANIP_EXECUTOR", "single")


def make_executor(kind: str = "events"):
    if kind in ("events", "events-future"):
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    if kind == "single":
        return SingleThreadedExecutor()
    raise ValueError(f"unknown executor {kind!r} (events | single)")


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
    try:
        for f in factories:
            nodes.append(f(stopper))
        for n in nodes:
            ex.add_node(n)
        if executor == "events-future":
            ex.spin_until_future_complete(stopper.future)
        else:
            while not stopper.future.done():
                ex.spin_once(timeout_sec=0.1)
        # Let the other nodes of this process finish the work in flight before they are destroyed:
        # in lockstep the plant ends the run on the last command, while the estimator of the same
        # process still has that tick's DOb output queued (its estimate was lost otherwise).
        # Not after a fault stop (non-zero exit code): the faulting node would keep reporting it.
        t_end = time.monotonic() + (drain_s if stopper.exit_code == 0 else 0.0)
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.02)
    finally:
        for n in nodes:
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
