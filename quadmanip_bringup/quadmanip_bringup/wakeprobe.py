"""How late this machine lets a thread be at a 1 ms deadline: the floor under the realtime figures.

The realtime loop misses a tick when one of its hops is held up for most of a period (1 ms at the
paper's 1 kHz). On a VM that halts idle vCPUs, a thread woken from a blocking wait can wait for
its host CPU, and the hypervisor may also take a running vCPU away (docs/performance.md, "Session
19" and "Session 20"). The probe measures both in the bench's own process, with nothing else of the
project running, for three ways of waiting for a deadline every ``period_ns``:

- ``sleep``: block (``select`` on a pipe nobody writes) until the deadline: what a loop without
  polling does;
- ``lead``: block until ``lead_ns`` before the deadline, then poll: what ``QUADMANIP_SPIN_WHEN=due``
  does;
- ``spin``: poll through the whole period: a thread that never sleeps, so only the host can make it
  late. Its tail is a floor no scheduling inside the guest can go under.

Each case gives the lateness after the deadline [µs] (p50, p99, p99.9, max), the share of periods
late by more than each of :data:`THRESHOLDS_US`, and the steal of the case's window from
``/proc/stat``. The deadlines are absolute (``k * period`` from the start), as a periodic timer's
are: a late period does not shift the next ones. No rclpy here.
"""
from __future__ import annotations

import os
import select
import time
from typing import Any, Callable, Sequence

#: lateness thresholds [µs] whose exceedance shares the summary gives
THRESHOLDS_US = (200, 500, 1000)
CASES = ("sleep", "lead", "spin")


def summarize(late_ns: Sequence[int], thresholds_us: Sequence[int] = THRESHOLDS_US) -> dict[str, Any]:
    """Lateness samples [ns] -> {n, p50_us, p99_us, p999_us, max_us, over_<t>us: share in [0, 1]}.
    A quantile is the sample at rank floor(q * n) of the sorted samples (the largest for q * n >= n).
    ValueError for no samples."""
    if not late_ns:
        raise ValueError("summarize needs at least one lateness sample")
    s = sorted(late_ns)
    n = len(s)

    def q(p: float) -> float:
        return s[min(n - 1, int(p * n))] / 1e3
    out: dict[str, Any] = {"n": n, "p50_us": q(0.5), "p99_us": q(0.99), "p999_us": q(0.999), "max_us": s[-1] / 1e3}
    for t in thresholds_us:
        out[f"over_{t}us"] = sum(1 for x in s if x > t * 1000) / n
    return out


def read_cpu_times(path: str = "/proc/stat") -> tuple[int, int] | None:
    """(steal, total) jiffies of the machine's ``cpu`` line, or None where there is none."""
    try:
        with open(path) as f:
            parts = f.readline().split()
    except OSError:
        return None
    if not parts or parts[0] != "cpu" or len(parts) < 9:
        return None
    vals = [int(x) for x in parts[1:9]]      # user nice system idle iowait irq softirq steal
    return vals[7], sum(vals)


def steal_pct(a: tuple[int, int] | None, b: tuple[int, int] | None) -> float | None:
    """Steal between two :func:`read_cpu_times` samples [% of the machine's CPU time], None if unknown."""
    if a is None or b is None or b[1] <= a[1]:
        return None
    return 100.0 * (b[0] - a[0]) / (b[1] - a[1])


def lateness(n: int, period_ns: int, lead_ns: int | None,
             clock: Callable[[], int] = time.perf_counter_ns) -> list[int]:
    """``n`` periods of ``period_ns``; each waits for its deadline, blocking until ``lead_ns`` before
    it and polling from there (``lead_ns`` None: block to the deadline; 0 or more than the period: poll
    the whole period). Returns each period's lateness after its deadline [ns] (>= 0)."""
    if n < 1 or period_ns <= 0:
        raise ValueError(f"lateness needs n >= 1 and period_ns > 0, got {n}, {period_ns}")
    r, w = os.pipe()                    # nobody writes: select on it is a plain timed block
    try:
        out: list[int] = []
        due = clock() + period_ns
        for _ in range(n):
            if lead_ns != 0:            # block (to the deadline, or to lead_ns before it)
                left = (due if lead_ns is None else due - lead_ns) - clock()
                if left > 0:
                    select.select([r], [], [], left / 1e9)
            while clock() < due:        # the poll; also a select that returned a hair early
                pass
            out.append(clock() - due)
            due += period_ns
        return out
    finally:
        os.close(r)
        os.close(w)


def probe(duration_s: float = 3.0, period_ns: int = 1_000_000, lead_ns: int = 300_000,
          cpu_times: Callable[[], tuple[int, int] | None] = read_cpu_times) -> dict[str, Any]:
    """Each case of :data:`CASES` for ``duration_s`` (one after the other), summarised, with its steal:
    {"period_us", "lead_us", "duration_s", <case>: {**summarize(...), "steal_pct"}}."""
    n = max(1, int(round(duration_s * 1e9 / period_ns)))
    out: dict[str, Any] = {"period_us": period_ns / 1e3, "lead_us": lead_ns / 1e3, "duration_s": duration_s}
    for case, lead in (("sleep", None), ("lead", lead_ns), ("spin", 0)):
        a = cpu_times()
        late = lateness(n, period_ns, lead)
        b = cpu_times()
        out[case] = {**summarize(late), "steal_pct": steal_pct(a, b)}
    return out


def describe(p: dict[str, Any], when: str = "") -> str:
    """One Markdown sentence of a :func:`probe` result (``when``: e.g. "before the realtime runs")."""
    parts = []
    for case in CASES:
        c = p.get(case)
        if not c:
            continue
        st = c.get("steal_pct")
        label = f"{case} (from {p['lead_us']:g} µs before)" if case == "lead" else case
        parts.append(f"{label}: p50 {c['p50_us']:.0f}, p99 {c['p99_us']:.0f}, max {c['max_us']:.0f} µs, "
                     f"late > 500 µs {100 * c['over_500us']:.2f} %"
                     + (f", steal {st:.2f} %" if st is not None else ""))
    return (f"Wake-up probe{' ' + when if when else ''} ({p['duration_s']:g} s of {p['period_us']:g} µs periods "
            "each, the bench process alone; lateness after the deadline): " + "; ".join(parts) + ".")
