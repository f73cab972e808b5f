"""Run rclpy nodes until SIGINT/SIGTERM, with a clean shutdown.

The default executor is rclpy's `SingleThreadedExecutor`, driven by a `spin_once` loop that checks a
stop flag set by our SIGINT/SIGTERM handlers (rclpy's own handlers are disabled so that ours run). A
node may also request the stop itself (e.g. the plant when its scenario ends) through `Stopper.stop()`.

`rclpy.experimental.EventsExecutor` (Jazzy wheels, rclpy 7.1.6) is available as `executor="events"`,
but measured here it is not safe as the default: `spin_until_future_complete` and `spin` never hand
control back to the interpreter, so Python signal handlers and a stop requested from a timer are not
seen (the process had to be SIGKILLed), and with raw subscriptions `spin_once` raises SystemError.
"""
from __future__ import annotations

import signal
import sys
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


def make_executor(kind: str = "events"):
    if kind == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    if kind == "single":
        return SingleThreadedExecutor()
    raise ValueError(f"unknown executor {kind!r} (events | single)")


def run_nodes(factories: Sequence[Callable], args: list[str] | None = None, executor: str = "single") -> int:
    """Create the nodes (each factory gets the Stopper), spin them until a signal or a stop request,
    destroy them, shut rclpy down. Returns the exit code."""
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
        if executor == "events":
            ex.spin_until_future_complete(stopper.future)
        else:
            while not stopper.future.done():
                ex.spin_once(timeout_sec=0.1)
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
