"""``./quadmanip rtstudy``: how much of a realtime graph's trouble the loop tolerates, in the engine.

The realtime ROS graph on this 2-core machine leaves ~45 % of the ticks uncomputed, answers a
measurement ~4 ms later (p50) and stalls now and then for 50-160 ms; some 600 s soaks diverged after
minutes (issue 10, docs/performance.md). The engine reproduces each of those effects alone and
combined, deterministically (``engine.RealtimeEffects``), with the same cores, so that a divergence
can be traced to its cause and a fix checked without waiting for a soak to fail.

Each case flies the paper scenario (default 30 s); a case has diverged when the plant's state is no
longer finite or the base tilts past ``TILT_LOST_DEG``. Figures after ``SETTLE_S`` (the start-up):
max tilt |theta|, |phi| [deg] and the RMS end-effector position error to the reference [mm] (the
contact pushes it off the reference on purpose, so compare cases, not with zero).
Writes ``bench/results/rtstudy-latest.{json,md}``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import sys
import time
from datetime import datetime, timezone
from typing import Any

import numpy as np

from .bench import RESULTS_DIR, git_commit
from .engine import Engine, RealtimeEffects
from .scenario import ScenarioError, load

TILT_LOST_DEG = 80.0
SETTLE_S = 5.0
#: the computed share of ticks and the latency p50 and p99 [ms] measured in the realtime soaks of session 5
MEASURED_FRACTION, MEASURED_DELAY, MEASURED_DELAY_P99 = 0.55, 4, 26
STALL_TIMES = (8.0, 16.0, 24.0)


def cases(duration: float) -> list[tuple[str, RealtimeEffects]]:
    """The grid: each effect alone, then combined as measured, then with stalls of growing length."""
    st = lambda ms: tuple((t, ms / 1000.0) for t in STALL_TIMES if t < duration)   # noqa: E731
    f, d, p99 = MEASURED_FRACTION, MEASURED_DELAY, MEASURED_DELAY_P99
    return [
        ("none (lockstep)", RealtimeEffects()),
        ("delay 4 ms", RealtimeEffects(delay=4)),
        ("delay 8 ms", RealtimeEffects(delay=8)),
        ("delay 12 ms", RealtimeEffects(delay=12)),
        ("delay 24 ms", RealtimeEffects(delay=24)),
        (f"{f:.0%} computed", RealtimeEffects(compute_fraction=f)),
        ("stalls 150 ms", RealtimeEffects(stalls=st(150))),
        (f"{f:.0%} computed, delay {d} ms", RealtimeEffects(delay=d, compute_fraction=f)),
        (f"{f:.0%} computed, stalls 150 ms", RealtimeEffects(compute_fraction=f, stalls=st(150))),
        (f"delay {d} ms, stalls 150 ms", RealtimeEffects(delay=d, stalls=st(150))),
        (f"{f:.0%} computed, delay {d} ms, stalls 50 ms", RealtimeEffects(delay=d, compute_fraction=f, stalls=st(50))),
        (f"{f:.0%} computed, delay {d} ms, stalls 100 ms", RealtimeEffects(delay=d, compute_fraction=f, stalls=st(100))),
        (f"{f:.0%} computed, delay {d} ms, stalls 150 ms", RealtimeEffects(delay=d, compute_fraction=f, stalls=st(150))),
        (f"delay {d} ms, p99 {p99} ms", RealtimeEffects(delay=d, delay_p99=p99)),
        (f"{f:.0%} computed, delay {d} ms, p99 {p99} ms", RealtimeEffects(delay=d, delay_p99=p99, compute_fraction=f)),
        (f"{f:.0%} computed, delay {d} ms, p99 {p99} ms, stalls 150 ms",
         RealtimeEffects(delay=d, delay_p99=p99, compute_fraction=f, stalls=st(150))),
    ]


#: ``--long``: the exposure grid, 150 ms stalls every LONG_STALL_EVERY_S s with the measured effects
LONG_STALL_EVERY_S, LONG_SEEDS = 5.0, (0, 1, 2)


def long_cases(duration: float) -> list[tuple[str, RealtimeEffects, bool]]:
    """(name, effects, uncapped): each seed with the DObs' and estimator's catch-up capped at the
    plant's command timeout (the code as it is) and without the cap (as before session 5)."""
    f, d, p99 = MEASURED_FRACTION, MEASURED_DELAY, MEASURED_DELAY_P99
    stalls = tuple((t, 0.15) for t in np.arange(8.0, duration - 1.0, LONG_STALL_EVERY_S))
    out = []
    for seed in LONG_SEEDS:
        eff = RealtimeEffects(delay=d, delay_p99=p99, compute_fraction=f, stalls=stalls, seed=seed)
        out.append((f"seed {seed}, catch-up capped", eff, False))
        out.append((f"seed {seed}, catch-up not capped", eff, True))
    return out


class _Lost(Exception):
    pass


def fly(duration: float, effects: RealtimeEffects, scenario: str = "paper",
        uncapped: bool = False) -> dict[str, Any]:
    """One case: the engine over ``duration`` s with ``effects``; the figures of the module docstring.
    ``uncapped``: the DObs and the estimator catch up over gaps of any length (as before session 5)."""
    eng = Engine(load(scenario, [f"duration={duration}"]), record_truth=False)
    if uncapped:
        eng.ctrl.dob.catch_up_max_gap = eng.estimator.catch_up_max_gap = 10 ** 9
    tilt, err = [], []

    def on_tick(k: int, d: dict) -> None:
        tr = eng.plant.truth()
        a = math.degrees(max(abs(tr.q[4]), abs(tr.q[5])))
        tilt.append(a)
        err.append(float(np.linalg.norm(np.asarray(d["chi_r"][:3]) - tr.chi_e[:3])))
        if not a < TILT_LOST_DEG:
            raise _Lost(f"tilt {a:.0f} deg")
    t0 = time.perf_counter()
    out: dict[str, Any] = {"uncapped": uncapped, "seed": effects.seed,
                           "delay_ticks": effects.delay, "delay_p99_ticks": effects.delay_p99,
                           "compute_fraction": effects.compute_fraction,
                           "stalls": [list(s) for s in effects.stalls]}
    try:
        res = eng.run(on_tick=on_tick, realtime=effects)
        out.update(flew=True, diverged_at_s=None, why=None, failsafe_trips=res.faults["failsafe_trips"],
                   failsafe_hover_ticks=res.faults["failsafe_hover_ticks"],
                   uncomputed_ticks=res.faults["uncomputed_ticks"])
    except (_Lost, FloatingPointError, ValueError) as exc:
        out.update(flew=False, diverged_at_s=len(tilt) / 1000.0, why=str(exc).splitlines()[0][:80])
    k0 = int(SETTLE_S * 1000)
    a, e = np.array(tilt[k0:]), np.array(err[k0:])
    out["max_tilt_deg"] = round(float(a.max()), 2) if a.size else None
    out["rms_ee_error_mm"] = round(1e3 * float(np.sqrt(np.mean(e ** 2))), 1) if e.size else None
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def markdown(r: dict[str, Any]) -> str:
    lines = [f"# quadmanip rtstudy -- {r['date']}", "",
             f"Engine, scenario '{r['scenario']}', {r['duration_s']:g} s per case; commit {r['commit']}. "
             + (f"Stalls of 150 ms every {LONG_STALL_EVERY_S:g} s from 8 s. " if r.get("long") else
              f"Stalls at {', '.join(f'{t:g}' for t in STALL_TIMES)} s. ") + f"Figures after {SETTLE_S:g} s.", "",
             "| case | stalls | flew | max tilt (deg) | RMS EE error (mm) | uncomputed | failsafe trips / hover ticks |",
             "|---|---|---|---|---|---|---|"]
    for name, c in r["cases"].items():
        flew = "yes" if c["flew"] else f"**diverged at {c['diverged_at_s']:.2f} s** ({c['why']})"
        unc = f"{c['uncomputed_ticks']}" if c.get("uncomputed_ticks") is not None else "-"
        fs = f"{c['failsafe_trips']} / {c['failsafe_hover_ticks']}" if c.get("failsafe_trips") is not None else "-"
        lines.append(f"| {name} | {len(c.get('stalls', ()))} | {flew} | {c['max_tilt_deg']} | {c['rms_ee_error_mm']} | {unc} | {fs} |")
    return "\n".join(lines) + "\n"


def add_parser(sub) -> None:
    p = sub.add_parser("rtstudy", help="realtime effects (delay, uncomputed ticks, stalls) on the engine: "
                                       "what the loop tolerates", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, help="sim seconds per case (default 30; --long 300)")
    p.add_argument("--long", action="store_true",
                   help=f"the exposure grid instead: 150 ms stalls every {LONG_STALL_EVERY_S:g} s with the "
                        "measured effects, seeds 0-2, the DOb catch-up capped and not")
    p.add_argument("--scenario", default="paper")
    p.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR, help="results directory")
    p.set_defaults(func=main)


def main(args) -> int:
    if args.duration is None:
        args.duration = 300.0 if args.long else 30.0
    if not (args.duration > SETTLE_S):
        print(f"quadmanip rtstudy: --duration {args.duration}: must be > {SETTLE_S:g} s", file=sys.stderr)
        return 2
    grid = long_cases(args.duration) if args.long else [(n, e, False) for n, e in cases(args.duration)]
    if not args.long and args.duration <= STALL_TIMES[0]:
        print(f"quadmanip rtstudy: note: the stalls start at {STALL_TIMES[0]:g} s; a {args.duration:g} s run "
              "has none (column 'stalls')", file=sys.stderr)
    r: dict[str, Any] = {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "commit": git_commit() or "unknown",
                         "scenario": args.scenario, "duration_s": args.duration, "long": bool(args.long),
                         "machine": {"nproc": os.cpu_count(), "platform": platform.platform()},
                         "cases": {}}
    try:
        for i, (name, eff, uncapped) in enumerate(grid, 1):
            print(f"rtstudy: [{i}/{len(grid)}] {name} ...", file=sys.stderr, flush=True)
            r["cases"][name] = c = fly(args.duration, eff, args.scenario, uncapped)
            print(f"rtstudy:   {'flew' if c['flew'] else 'diverged at %.2f s' % c['diverged_at_s']}, "
                  f"max tilt {c['max_tilt_deg']} deg ({c['wall_s']} s)", file=sys.stderr, flush=True)
    except ScenarioError as exc:
        print(f"quadmanip rtstudy: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "rtstudy-long-latest" if args.long else "rtstudy-latest"
    (args.out / f"{stem}.json").write_text(json.dumps(r, indent=1) + "\n", encoding="utf-8")
    md = markdown(r)
    (args.out / f"{stem}.md").write_text(md, encoding="utf-8")
    print(md)
    return 0
