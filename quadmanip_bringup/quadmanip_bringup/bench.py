"""`quadmanip bench [--quick]`: the benchmark of issue 9, measured side by side in one run.

Writes ``bench/results/latest.json`` and ``bench/results/latest.md`` (keys: docs/performance.md,
"Benchmark"). Parts, in this order, all on the paper scenario:

1. in-process engine real-time factor (sim s per wall s), without and with recording (a BagWriter in
   a temporary directory, every topic the engine records);
2. per-core compute per tick [µs]: one more recording engine run whose cores are wrapped by timers
   (instance attributes, so the cores compute exactly what they compute in the other runs); median,
   p90 and mean over the ticks after the estimator's warm-up (``estimation.warmup_time``, when the
   FTRLS update runs every tick), plus one bare Pinocchio ABA call as a load-independent yardstick;
3. the ROS graph in lockstep with the recorder on, for each deployment (``runner.run_ros``), with
   the default executor (rclpy's SingleThreadedExecutor, the baseline) and with
   ``QUADMANIP_EXECUTOR=events``; the real-time factor of the tick loop comes from the plant's log
   stamps ("graph ready" .. "scenario complete"), the one including start-up from the runner. A run
   that fails is reported as not available with its error, and the bench goes on.

The machine is shared and noisy: compare figures of one run as ratios.
"""
from __future__ import annotations

import datetime
import json
import math
import os
import pathlib
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any, Callable

from .scenario import ScenarioError, load

SCHEMA = 1
DEPLOY_ORDER = ("aircraft", "processes", "single")
# targets of issue 9 (real-time factors)
TARGETS = {"engine": 20.0, "aircraft": 2.0, "processes": 1.0, "single": 5.0}
# per-tick timers of core_timings (µs)
CORE_KEYS = ("plant_step", "plant_measure", "plant_truth", "impedance", "dob", "estimator",
             "msg_fill", "msg_serialise", "bag_write")
RESULTS_DIR = pathlib.Path(os.environ.get("QUADMANIP_ROOT", ".")) / "bench" / "results"


# ---------------------------------------------------------------------------------------- machine
def machine_info() -> dict[str, Any]:
    model = platform.processor() or ""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        nproc = int(subprocess.run(["nproc"], capture_output=True, text=True, check=True).stdout.strip())
    except Exception:
        nproc = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    versions = {}
    for mod in ("numpy", "scipy", "pinocchio"):
        try:
            versions[mod] = __import__(mod).__version__
        except Exception:
            versions[mod] = None
    return {"nproc": nproc, "cpu_count": os.cpu_count(), "cpu_model": model,
            "loadavg": list(os.getloadavg()), "python": platform.python_version(),
            "platform": platform.platform(), "rmw": os.environ.get("RMW_IMPLEMENTATION"), **versions}


def _git_commit() -> str | None:
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5)
        if r.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=5).stdout.strip()
        return r.stdout.strip() + ("+dirty" if dirty else "")
    except Exception:
        return None


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median": float("nan"), "p90": float("nan"), "mean": float("nan"), "n": 0}
    s = sorted(values)
    return {"median": statistics.median(s), "p90": s[min(len(s) - 1, int(math.ceil(0.9 * len(s))) - 1)],
            "mean": statistics.fmean(s), "n": len(s)}


# ---------------------------------------------------------------------------------------- engine
def engine_rtf(scenario, record: bool, workdir: pathlib.Path) -> dict[str, Any]:
    """Real-time factor of one in-process engine run (construction not timed)."""
    from .bagfile import BagWriter
    from .engine import Engine

    writer = BagWriter(workdir / "engine-rec") if record else None
    try:
        eng = Engine(scenario, writer)
        res = eng.run()
    finally:
        if writer is not None:
            writer.close()
    out = {"sim_s": res.sim_s, "wall_s": res.wall_s, "real_time_factor": res.real_time_factor,
           "us_per_tick": 1e6 * res.wall_s / max(res.ticks, 1)}
    if record:
        out["messages"] = int(sum(res.counts.values()))
    return out


def core_timings(scenario, workdir: pathlib.Path, from_tick: int | None = None) -> dict[str, Any]:
    """Per-tick µs of each core in one recording engine run (timers around the cores' methods)."""
    from quadmanip_ros import convert

    from .bagfile import BagWriter
    from .engine import Engine

    pc = time.perf_counter_ns
    writer = BagWriter(workdir / "engine-cores")
    eng = Engine(scenario, writer)
    acc = dict.fromkeys(CORE_KEYS, 0)
    per: dict[str, list[float]] = {k: [] for k in CORE_KEYS + ("tick_total",)}

    def timed(key: str, fn: Callable) -> Callable:
        def wrapper(*a, **kw):
            t0 = pc()
            r = fn(*a, **kw)
            acc[key] += pc() - t0
            return r
        return wrapper

    plant, ctrl, est = eng.plant, eng.ctrl, eng.estimator
    plant.measure = timed("plant_measure", plant.measure)
    plant.truth = timed("plant_truth", plant.truth)
    ctrl.impedance.step = timed("impedance", ctrl.impedance.step)
    ctrl.dob.step = timed("dob", ctrl.dob.step)
    est.step = timed("estimator", est.step)
    eng._ser = timed("msg_serialise", eng._ser)
    writer.write = timed("bag_write", writer.write)
    fill_names = ("clock", "measurement", "ground_truth", "wrench", "reference", "joint_accel", "actuator",
                  "dob_output", "environment")
    saved = {n: getattr(convert, n) for n in fill_names}
    for n in fill_names:
        setattr(convert, n, timed("msg_fill", saved[n]))
    step = plant.step
    last = [0]

    def step_and_close_tick(u):
        t0 = pc()
        step(u)
        t1 = pc()
        acc["plant_step"] += t1 - t0
        for k in CORE_KEYS:
            per[k].append(acc[k] / 1000.0)
            acc[k] = 0
        if last[0]:
            per["tick_total"].append((t1 - last[0]) / 1000.0)
        last[0] = t1

    plant.step = step_and_close_tick
    try:
        res = eng.run()
    finally:
        for n, f in saved.items():
            setattr(convert, n, f)
        writer.close()
    if from_tick is None:
        from_tick = int(round(est.cfg.warmup_time / eng.dt))
    k0 = min(from_tick, max(res.ticks - 1, 0))
    cores = {k: _stats(v[k0:]) for k, v in per.items() if k != "tick_total"}
    cores["tick_total"] = _stats(per["tick_total"][max(k0 - 1, 0):])
    cores["msg_fill_serialise"] = _stats([a + b for a, b in zip(per["msg_fill"][k0:], per["msg_serialise"][k0:])])
    return {"from_tick": k0, "ticks": res.ticks, "cores": cores, "aba_us": aba_yardstick(eng)}


def aba_yardstick(eng, calls: int = 2000) -> float:
    """Median µs of one Dynamics.forward (Pinocchio ABA) call, in batches of 100 (load yardstick)."""
    import numpy as np

    dyn = eng.plant.dynamics
    q, dq, tau = np.zeros(8), np.zeros(8), np.zeros(8)
    q[2] = 1.0
    batches = []
    for _ in range(max(calls // 100, 1)):
        t0 = time.perf_counter_ns()
        for _ in range(100):
            dyn.forward(q, dq, tau)
        batches.append((time.perf_counter_ns() - t0) / 100e3)
    return statistics.median(batches)


# ---------------------------------------------------------------------------------------- ROS graph
_LOG_T = re.compile(r"\[(\d+\.\d+)\]")


def _plant_loop_wall(logdir: pathlib.Path) -> float | None:
    """Wall seconds from 'graph ready' to 'scenario complete' in the plant's log (rclpy log stamps)."""
    for log in sorted(logdir.glob("*.log")):
        if not log.name.startswith("plant"):
            continue
        t_start = t_end = None
        for line in log.read_text(errors="replace").splitlines():
            m = _LOG_T.search(line)
            if not m:
                continue
            if "graph ready" in line:
                t_start = float(m.group(1))
            elif "scenario complete" in line:
                t_end = float(m.group(1))
        if t_start is not None and t_end is not None:
            return t_end - t_start
    return None


def ros_rtf(scenario, deploy: str, workdir: pathlib.Path, record: bool = True,
            executor: str | None = None) -> dict[str, Any]:
    """One lockstep ROS-graph run; ``executor`` (QUADMANIP_EXECUTOR of the node processes) or the default."""
    from .runner import RunError, run_ros

    out = workdir / f"ros-{deploy}-{executor or 'default'}"
    t0 = time.monotonic()
    saved = os.environ.get("QUADMANIP_EXECUTOR")
    if executor:
        os.environ["QUADMANIP_EXECUTOR"] = executor
    try:
        res = run_ros(scenario, out, deploy=deploy, record=record)
    except (RunError, OSError, ValueError) as exc:
        msg = str(exc).strip().splitlines()
        return {"available": False, "record": record, "executor": executor or "default",
                "error": (msg[0] if msg else type(exc).__name__)[:300],
                "error_tail": "\n".join(msg[-8:])[-2000:], "wall_s": time.monotonic() - t0}
    finally:
        if saved is None:
            os.environ.pop("QUADMANIP_EXECUTOR", None)
        else:
            os.environ["QUADMANIP_EXECUTOR"] = saved
    loop = _plant_loop_wall(out / "logs")
    shutil.rmtree(out, ignore_errors=True)
    d = {"available": True, "record": record, "executor": executor or "default",
         "sim_s": scenario.duration, "wall_s": res["wall_s"],
         "real_time_factor": scenario.duration / res["wall_s"], "loop_wall_s": loop,
         "loop_real_time_factor": (scenario.duration / loop) if loop else None}
    rec = res.get("recorder") or {}
    if rec:
        ticks = int(round(scenario.duration * scenario.params.sensors.rate))
        received = rec.get("received") or {}
        d["recorder_received"] = received
        d["recorder_missing"] = {t: ticks - n for t, n in received.items()
                                 if t != "/diagnostics" and n < ticks}
    return d


# ---------------------------------------------------------------------------------------- the bench
def run_bench(quick: bool = False, deploys=DEPLOY_ORDER, engine_duration: float | None = None,
              ros_duration: float | None = None, scenario_name: str = "paper", log=print) -> dict[str, Any]:
    engine_duration = engine_duration or (3.0 if quick else 30.0)
    ros_duration = ros_duration or (2.0 if quick else 10.0)
    sc_engine = load(scenario_name, [f"duration={engine_duration}"])
    sc_ros = load(scenario_name, [f"duration={ros_duration}"])
    result: dict[str, Any] = {
        "schema": SCHEMA, "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "quick": quick, "git": _git_commit(), "machine": machine_info(),
        "scenario": {"name": sc_engine.name, "seed": sc_engine.seed, "engine_duration_s": engine_duration,
                     "ros_duration_s": ros_duration}}
    work = pathlib.Path(tempfile.mkdtemp(prefix="quadmanip-bench-"))
    try:
        log(f"bench: engine, no recording ({engine_duration:g} s sim)")
        result["engine"] = {"no_record": engine_rtf(sc_engine, False, work)}
        log(f"bench: engine, recording ({engine_duration:g} s sim)")
        result["engine"]["record"] = engine_rtf(sc_engine, True, work)
        log("bench: per-core timings (recording engine run with timers)")
        result["cores_us"] = core_timings(sc_engine, work)
        result["ros"] = {}
        result["ros_events"] = {}
        for d in deploys:
            log(f"bench: ROS graph lockstep, deploy {d}, recorder on ({ros_duration:g} s sim), default executor")
            result["ros"][d] = ros_rtf(sc_ros, d, work)
            log(f"bench: ROS graph lockstep, deploy {d}, recorder on, QUADMANIP_EXECUTOR=events")
            result["ros_events"][d] = ros_rtf(sc_ros, d, work, executor="events")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result["machine"]["loadavg_end"] = list(os.getloadavg())
    result["targets"] = targets(result)
    return result


def targets(r: dict[str, Any]) -> dict[str, Any]:
    t = {"engine": {"target": TARGETS["engine"], "measured": r["engine"]["no_record"]["real_time_factor"]}}
    for d, v in r.get("ros", {}).items():
        meas = v.get("loop_real_time_factor") or v.get("real_time_factor") if v.get("available") else None
        ev = r.get("ros_events", {}).get(d, {})
        t[d] = {"target": TARGETS.get(d), "measured": meas,
                "measured_events": (ev.get("loop_real_time_factor") or ev.get("real_time_factor"))
                if ev.get("available") else None}
    for v in t.values():
        v["reached"] = bool(v["measured"] is not None and v["target"] is not None and v["measured"] >= v["target"])
    return t


def _f(x, fmt="{:.2f}") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def markdown(r: dict[str, Any]) -> str:
    m = r["machine"]
    s = r["scenario"]
    lines = [f"# quadmanip bench{' (quick)' if r['quick'] else ''} -- {r['created_utc']}", "",
             f"Machine: {m['nproc']} cores ({m['cpu_model']}), load average {m['loadavg'][0]:.2f} at start, "
             f"{m['loadavg_end'][0]:.2f} at end; Python {m['python']}, numpy {m['numpy']}, pinocchio "
             f"{m['pinocchio']}, {m['rmw']}; commit {r.get('git')}. Scenario {s['name']!r} (seed {s['seed']}).",
             "", "## Real-time factor (sim s / wall s)", "",
             "| what | sim s | wall s | real-time factor | target |", "|---|---|---|---|---|"]
    e = r["engine"]
    lines.append(f"| in-process engine, no recording | {e['no_record']['sim_s']:g} | {e['no_record']['wall_s']:.2f} | "
                 f"{e['no_record']['real_time_factor']:.2f}x | >= {TARGETS['engine']:g}x |")
    lines.append(f"| in-process engine, recording | {e['record']['sim_s']:g} | {e['record']['wall_s']:.2f} | "
                 f"{e['record']['real_time_factor']:.2f}x | |")
    for key, label in (("ros", "SingleThreadedExecutor (default)"), ("ros_events", "EventsExecutor")):
        for d, v in r.get(key, {}).items():
            what = f"ROS graph lockstep `{d}`, recorder on, {label}"
            if not v.get("available"):
                lines.append(f"| {what} | - | - | not available: {v.get('error', '')[:120]} | "
                             f">= {TARGETS.get(d, 0):g}x |")
                continue
            lines.append(f"| {what} (tick loop; incl. start-up) | {v['sim_s']:g} | "
                         f"{_f(v['loop_wall_s'])} ({v['wall_s']:.2f}) | {_f(v['loop_real_time_factor'])}x "
                         f"({v['real_time_factor']:.2f}x) | >= {TARGETS.get(d, 0):g}x |")
    c = r["cores_us"]
    lines += ["", f"## Per-core compute per tick (µs; ticks {c['from_tick']}..{c['ticks'] - 1}, FTRLS updating)", "",
              "| core | median | p90 | mean |", "|---|---|---|---|"]
    for k in ("plant_step", "impedance", "dob", "estimator", "msg_fill_serialise", "msg_fill", "msg_serialise",
              "plant_measure", "plant_truth", "bag_write", "tick_total"):
        v = c["cores"][k]
        lines.append(f"| {k} | {v['median']:.1f} | {v['p90']:.1f} | {v['mean']:.1f} |")
    lines += ["", f"Yardstick: one bare Pinocchio ABA call {c['aba_us']:.2f} µs (same run).", ""]
    missing = {f"{d} ({v.get('executor')})": v.get("recorder_missing") for key in ("ros", "ros_events")
               for d, v in r.get(key, {}).items() if v.get("recorder_missing")}
    if missing:
        lines += ["Recorder: messages missing from the bag (one per tick expected):", ""]
        for d, mm in missing.items():
            lines.append(f"- `{d}`: " + ", ".join(f"{t} -{n}" for t, n in mm.items()))
        lines.append("")
    return "\n".join(lines)


def write_results(r: dict[str, Any], directory: pathlib.Path = RESULTS_DIR) -> tuple[pathlib.Path, pathlib.Path]:
    directory.mkdir(parents=True, exist_ok=True)
    j, md = directory / "latest.json", directory / "latest.md"
    j.write_text(json.dumps(r, indent=2, allow_nan=True) + "\n")
    md.write_text(markdown(r))
    return j, md


# ---------------------------------------------------------------------------------------- CLI
def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmark: engine and ROS-graph real-time factors, per-core µs per tick",
                       description="Measure, side by side in one run, the in-process engine and the ROS graph "
                                   "(lockstep, every deployment) on the paper scenario; write "
                                   "bench/results/latest.json and latest.md.")
    p.add_argument("--quick", action="store_true", help="short durations (3 s engine, 2 s ROS graph; ~2 min)")
    p.add_argument("--deploy", action="append", choices=DEPLOY_ORDER,
                   help="ROS deployments to measure (repeatable; default all)")
    p.add_argument("--no-ros", action="store_true", help="skip the ROS graph")
    p.add_argument("--engine-duration", type=float, help="sim seconds of the engine runs (default 30, quick 3)")
    p.add_argument("--ros-duration", type=float, help="sim seconds of the ROS runs (default 10, quick 2)")
    p.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR, help="results directory")
    p.set_defaults(func=main)


def main(args) -> int:
    deploys = () if args.no_ros else tuple(args.deploy or DEPLOY_ORDER)
    try:
        r = run_bench(args.quick, deploys, args.engine_duration, args.ros_duration,
                      log=lambda s: print(s, file=sys.stderr, flush=True))
    except ScenarioError as exc:
        print(f"quadmanip bench: {exc}", file=sys.stderr)
        return 2
    j, md = write_results(r, args.out)
    print(markdown(r))
    print(f"quadmanip bench: wrote {j} and {md}", file=sys.stderr)
    return 0
