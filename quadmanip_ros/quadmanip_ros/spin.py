"""Run rclpy nodes until SIGINT/SIGTERM, with a clean shutdown.

Uses `rclpy.experimental.EventsExecutor` driven by `spin_until_future_complete` on a stop future that
the signal handlers complete (a bare `EventsExecutor.spin()` was seen to ignore SIGINT/SIGTERM with
these wheels). rclpy's own signal handlers are disabled so that ours run; a node may also request the
stop itself (e.g. the plant when its scenario ends) through `Stopper.stop()`.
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


def run_nodes(factories: Sequence[Callable], args: list[str] | None = None, executor: str = "events") -> int:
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
        ex.spin_until_future_complete(stopper.future)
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
