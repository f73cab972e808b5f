"""Missed ticks against the machine's steal, window by window, in a realtime run (issue 9).

The bench's realtime table gives each run's missed fraction and the steal of its whole loop window;
across runs the two follow each other (docs/performance.md, "Session 19" to "Session 22"). This module
asks the finer question inside one run: in the sampler's windows (0.5 s) in which the hypervisor took
nothing, how many ticks were missed? If few, the code keeps the rate whenever the host lets it; if
many, something in the guest limits it too.

A tick k is missed when the plant steps k -> k+1 before command k has arrived: the plant's own count
(``quadmanip_sim.plant_node.RealtimeStats``), which also counts its steps and misses per 100 ms of the
loop (``bins``: from ``origin_unix_s``, the wall clock at the loop's start). Each of those windows goes
to the machine sample window (``bench.machine_sample``, every 0.5 s, ``time.time()``) that holds its
middle.

Units: times in s (wall, ``time.time()``) or ns where named; steal and missed in % of the window's
CPU time and ticks.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

#: a machine sample of ``bench.machine_sample``: (time.time() [s], total, idle, steal [jiffies], CPU pressure)
Sample = Sequence[Any]


#: windows by the jiffies of steal in them (the last class: that many or more)
STEAL_CLASSES = (0, 1, 2, 3)


def _pearson(xs: list[float], ys: list[float]) -> float | None:
    n = len(xs)
    if n < 3:
        return None
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    syy = sum((y - my) ** 2 for y in ys)
    if sxx == 0.0 or syy == 0.0:
        return None
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / math.sqrt(sxx * syy)


def _share(windows: list[dict]) -> dict[str, Any]:
    ticks = sum(w["ticks"] for w in windows)
    missed = sum(w["missed"] for w in windows)
    return {"windows": len(windows), "ticks": ticks, "missed": missed,
            "missed_fraction": missed / ticks if ticks else None}


def timeline(bins: dict[str, Any], samples: Sequence[Sample], t0: float | None = None,
             t1: float | None = None, min_ticks: int = 100) -> dict[str, Any] | None:
    """Per window between two consecutive machine ``samples`` inside [t0, t1] (the tick loop, s):
    ``t_s`` (its start after the first sample's), ``wall_s``, ``steal_jiffies`` and ``steal_pct`` (share
    of the machine's CPU time the hypervisor took), ``ticks`` and ``missed`` (the plant's ``bins``
    whose middle falls in it). Summary: ``calm`` (the windows without steal, not one jiffy) and
    ``stolen`` (the others), ``quiet`` (the calm windows between two calm ones) and
    ``by_steal_jiffies`` ("0", "1", "2", "3+": the windows by the steal in them), each ``windows``,
    ``ticks``, ``missed``, ``missed_fraction``;
    ``pearson_r`` of steal_pct and the missed share over the windows of at least ``min_ticks`` ticks
    (None where either is constant); ``ticks`` and ``missed`` in all the windows. None with fewer
    than two samples in [t0, t1]."""
    win = [s for s in samples if (t0 is None or s[0] >= t0) and (t1 is None or s[0] <= t1)]
    if len(win) < 2:
        return None
    origin, width = float(bins["origin_unix_s"]), float(bins["bin_s"])
    mids = [origin + (i + 0.5) * width for i in range(len(bins["checked"]))]
    windows: list[dict] = []
    i = 0
    while i < len(mids) and mids[i] < win[0][0]:
        i += 1
    for a, b in zip(win, win[1:]):
        d_total, d_steal = b[1] - a[1], b[3] - a[3]
        n = m = 0
        while i < len(mids) and mids[i] < b[0]:
            n += bins["checked"][i]
            m += bins["missed"][i]
            i += 1
        windows.append({"t_s": a[0] - win[0][0], "wall_s": b[0] - a[0], "steal_jiffies": d_steal,
                        "steal_pct": 100.0 * d_steal / d_total if d_total > 0 else None,
                        "ticks": n, "missed": m})
    full = [w for w in windows if w["ticks"] >= min_ticks and w["steal_pct"] is not None]
    calm = [w["steal_jiffies"] == 0 for w in windows]
    return {
        "window_s": (win[-1][0] - win[0][0]) / (len(win) - 1),
        "windows": windows,
        "calm": _share([w for w, c in zip(windows, calm) if c]),
        # calm with calm neighbours: a stall at a window's edge can miss ticks on either side of it
        "quiet": _share([w for i, w in enumerate(windows)
                         if calm[i] and 0 < i < len(windows) - 1 and calm[i - 1] and calm[i + 1]]),
        "stolen": _share([w for w, c in zip(windows, calm) if not c]),
        "by_steal_jiffies": {f"{j}{'+' if j == STEAL_CLASSES[-1] else ''}":
                             _share([w for w in windows if min(w["steal_jiffies"], STEAL_CLASSES[-1]) == j])
                             for j in STEAL_CLASSES},
        "pearson_r": _pearson([w["steal_pct"] for w in full], [100.0 * w["missed"] / w["ticks"] for w in full]),
        "ticks": sum(w["ticks"] for w in windows), "missed": sum(w["missed"] for w in windows),
    }


def describe(tl: dict[str, Any]) -> str:
    """One sentence of a run's timeline for the bench's Markdown."""
    def part(s: dict) -> str:
        if not s["ticks"]:
            return "none"
        return f"{s['windows']} windows, {s['ticks']} ticks, {100.0 * s['missed_fraction']:.2f} % missed"
    def pct(v: dict) -> str:
        return f"{100.0 * v['missed_fraction']:.2f} %" if v["ticks"] else "-"
    by = ", ".join(f"{k}: {pct(v)}" for k, v in tl["by_steal_jiffies"].items())
    r = tl.get("pearson_r")
    return (f"windows of {tl['window_s']:.2f} s without steal: {part(tl['calm'])} (between two such: "
            f"{part(tl['quiet'])}); with steal: {part(tl['stolen'])}; missed by jiffies of steal in the "
            f"window: {by}; r(steal, missed) = {'n/a' if r is None else f'{r:.2f}'}")


def plot(runs: dict[str, dict[str, Any]], path) -> bool:
    """A PNG of each run's timeline (missed % per window as bars, steal % as a line), one row per run
    (``runs``: label -> timeline). False (nothing written) without a timeline."""
    rows = [(label, tl) for label, tl in runs.items() if tl and tl.get("windows")]
    if not rows:
        return False
    from matplotlib.figure import Figure
    fig = Figure(figsize=(9.0, 1.9 * len(rows) + 0.6))
    axes = fig.subplots(len(rows), 1, squeeze=False, sharex=True)[:, 0]
    for ax, (label, tl) in zip(axes, rows):
        ws = tl["windows"]
        t = [w["t_s"] for w in ws]
        missed = [100.0 * w["missed"] / w["ticks"] if w["ticks"] else 0.0 for w in ws]
        steal = [w["steal_pct"] if w["steal_pct"] is not None else float("nan") for w in ws]
        width = tl["window_s"] * 0.9
        ax.bar(t, missed, width=width, align="edge", color="tab:red", alpha=0.7, label="missed ticks [%]")
        ax.plot([x + tl["window_s"] / 2 for x in t], steal, color="tab:blue", lw=1.2, label="steal [% CPU]")
        ax.axhline(0.1, color="k", lw=0.6, ls="--", label="0.1 % target")
        r = tl.get("pearson_r")
        ax.set_title(f"{label}: {100.0 * tl['missed'] / max(tl['ticks'], 1):.2f} % of the ticks in these windows missed, "
                     f"r = {'n/a' if r is None else f'{r:.2f}'}", fontsize=9, loc="left")
        ax.set_ylabel("%")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time into the tick loop [s]")
    fig.tight_layout()
    fig.savefig(str(path), dpi=90)
    return True
