"""Tick <-> time stamps. In lockstep, t_k = k * dt exactly (integer nanoseconds, no float drift)."""
from __future__ import annotations

from builtin_interfaces.msg import Time


def tick_to_ns(tick: int, dt_ns: int) -> int:
    return tick * dt_ns


def set_stamp(stamp: Time, ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(ns, 1_000_000_000)


def stamp_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec
