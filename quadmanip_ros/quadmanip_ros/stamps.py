"""Tick <-> time stamps. In lockstep, t_k = k * dt exactly (integer nanoseconds, no float drift)."""
from __future__ import annotations

from builtin_interfaces.msg import Time


def tick_to_ns(tick: int, dt_ns: int) -> int:
    return tick * dt_ns


def set_stamp(stamp: Time, ns: int) -> None:
    """``stamp`` = ``ns`` [int ns] as (sec, nanosec), written to its slots (the setters' range checks,
    when ROS_PYTHON_CHECK_FIELDS=1, cannot fail for an int ns of a run: 0.14 µs instead of 0.29, timeit)."""
    stamp._sec, stamp._nanosec = divmod(ns, 1_000_000_000)


def stamp_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec
