"""`quadmanip run`: fly a scenario, record it, report it."""
from __future__ import annotations

import argparse
import datetime
import json
import pathlib
import sys
import time

from .scenario import ScenarioError, available, load


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="fly a scenario through the ROS graph (or the in-process engine), record and report it",
                       description="Fly a scenario (default: the paper's experiment) with every block a separate rclpy "
                                   "node, record every topic to a rosbag2 MCAP bag and write its report.")
    p.add_argument("--scenario", default="paper", help=f"scenario name ({', '.join(available())}) or YAML file")
    p.add_argument("--duration", type=float, help="override the scenario duration [s]")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--engine", choices=("ros", "inprocess"), default="ros")
    p.add_argument("--deploy", choices=("aircraft", "processes", "single"), default="aircraft",
                   help="how the nodes are grouped into processes (ros engine)")
    p.add_argument("--seed", type=int, help="override the noise seed")
    p.add_argument("--out", type=pathlib.Path, help="bag directory (default bags/<scenario>-<UTC time>/)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario or parameter key (repeatable), e.g. --set control.attitude.kp=[400,400]")
    p.add_argument("--no-report", action="store_true", help="skip the report")
    p.add_argument("--kill", action="append", default=[], metavar="NODE@S",
                   help="fault injection (ROS engine): SIGKILL node process NODE at sim time S; the run "
                        "goes on, e.g. --deploy processes --kill impedance@5 (repeatable)")
    p.set_defaults(func=run)


_last_line = [0.0]


_stop_request: list = [None]   # in-process engine: the signal seen, acted on between two ticks


def _on_signal_deferred(signum, _frame):
    _stop_request[0] = signum


def _progress_engine(k: int, n: int, wall: float) -> None:
    import signal

    if _stop_request[0] is not None:   # a safe point: the tick's messages are all written
        raise Terminated("SIGTERM") if _stop_request[0] == signal.SIGTERM else KeyboardInterrupt()
    """One updating line on a terminal; a line every 5 s of wall time in a log."""
    sim = k / 1000.0
    text = f"  sim {sim:7.2f} s / {n / 1000.0:.1f} s   real-time factor {sim / max(wall, 1e-9):5.2f}x"
    if sys.stderr.isatty():
        print("\r" + text, end="" if k < n else "\n", file=sys.stderr, flush=True)
    elif k == n or wall - _last_line[0] >= 5.0:
        _last_line[0] = wall
        print(text, file=sys.stderr, flush=True)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like SIGINT's KeyboardInterrupt so that every finally clause runs."""


def raise_on_sigterm(signum, _frame):
    raise Terminated("SIGTERM")


def run(args) -> int:
    """SIGINT or SIGTERM during the run: the nodes are stopped (the recorder first, so it finalises the
    bag: metadata.yaml written), the partial bag is kept, exit code 130 / 143, no report."""
    import signal

    # ROS engine: the runner only waits, so the signal may interrupt it anywhere; the in-process engine
    # writes the bag in the loop, so there the signal is noted and acted on between two ticks
    deferred = getattr(args, "engine", "ros") == "inprocess"
    _stop_request[0] = None
    previous = signal.signal(signal.SIGTERM, _on_signal_deferred if deferred else raise_on_sigterm)
    previous_int = signal.signal(signal.SIGINT, _on_signal_deferred) if deferred else None
    try:
        return _run(args)
    except KeyboardInterrupt as exc:
        term = isinstance(exc, Terminated)
        print(f"\nquadmanip run: interrupted by {'SIGTERM' if term else 'SIGINT'}; the nodes were stopped and "
              "the bag finalised (partial)", file=sys.stderr)
        return 143 if term else 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        if previous_int is not None:
            signal.signal(signal.SIGINT, previous_int)


def _run(args) -> int:
    sets = list(args.sets)
    if args.duration is not None:
        sets.append(f"duration={args.duration}")
    if args.seed is not None:
        sets.append(f"seed={args.seed}")
    try:
        scenario = load(args.scenario, sets)
    except ScenarioError as exc:
        print(f"quadmanip run: {exc}", file=sys.stderr)
        return 2
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    import os
    root = pathlib.Path(os.environ.get("QUADMANIP_ROOT", "."))
    out = args.out or root / "bags" / f"{scenario.name}-{stamp}"
    print(f"quadmanip run: scenario {scenario.name!r}, {scenario.duration:g} s, seed {scenario.seed}, "
          f"engine {args.engine}, clock {args.clock}" + (f", deploy {args.deploy}" if args.engine == "ros" else "")
          + f" -> {out}", file=sys.stderr)
    t0 = time.monotonic()
    plant_fault = None
    if args.engine == "inprocess":
        if args.kill:
            print("quadmanip run: --kill needs the ROS engine (node processes to kill)", file=sys.stderr)
            return 2
        if args.clock != "lockstep":
            print("quadmanip run: the in-process engine runs in lockstep only", file=sys.stderr)
            return 2
        from .bagfile import BagError, BagWriter
        from .engine import Engine
        try:
            writer = BagWriter(out, custom_data={"quadmanip.engine": "inprocess", "quadmanip.scenario": scenario.name})
        except BagError as exc:
            print(f"quadmanip run: {exc}", file=sys.stderr)
            return 2
        scenario.write(out)
        try:
            result = Engine(scenario, writer).run(progress=_progress_engine)
        finally:
            writer.close()
        info = {"engine": "inprocess", "wall_s": result.wall_s, "real_time_factor": result.real_time_factor,
                "faults": result.faults, "counts": result.counts}
    else:
        from .runner import PlantFault, RunError, parse_kill, run_ros
        def prog(wall, sim):
            text = (f"  sim {sim:7.2f} s / {scenario.duration:.1f} s   wall {wall:6.1f} s   "
                    f"real-time factor {sim / max(wall, 1e-9):5.2f}x (incl. start-up)")
            if sys.stderr.isatty():
                print("\r" + text, end="", file=sys.stderr, flush=True)
            elif wall - _last_line[0] >= 5.0:
                _last_line[0] = wall
                print(text, file=sys.stderr, flush=True)
        try:
            res = run_ros(scenario, out, deploy=args.deploy, clock=args.clock, progress=prog,
                          kill=parse_kill(args.kill))
        except PlantFault as exc:
            # a failed flight that ran to the scenario's end (the plant's command failsafe tripped): the
            # bag is complete, so it gets its run.json and report like any other; the exit code says failed
            res, plant_fault = exc.result, str(exc)
        except RunError as exc:
            print(f"\nquadmanip run: FAILED: {exc}", file=sys.stderr)
            return 1
        print("", file=sys.stderr)
        info = {"engine": "ros", "deploy": args.deploy, "clock": args.clock, "wall_s": res["wall_s"],
                "plant_fault": plant_fault,
                "real_time_factor": scenario.duration / res["wall_s"], "recorder": res["recorder"],
                "domain_id": res["domain_id"], "killed": res["killed"],
                # the loop processes' scheduling (QUADMANIP_RT_PRIORITY) and, where auto fell back, why
                "rt_priority": res.get("rt_priority"), "rt_note": res.get("rt_note"),
                # per role where they differ (QUADMANIP_CPU_AFFINITY=together), and the CPUs per role
                "rt_priorities": res.get("rt_priorities"), "cpu_affinity": res.get("cpu_affinity"),
                # the loop processes' poll budget [µs] per role (QUADMANIP_SPIN_US) and when they
                # polled (QUADMANIP_SPIN_WHEN: now, after a turn; due, around the next input)
                "spin_us": res.get("spin_us"), "spin_when": res.get("spin_when")}
        prios = res.get("rt_priorities") or {}
        if res.get("rt_priority") and len(set(prios.values())) > 1:
            print("quadmanip run: the loops ran in SCHED_FIFO: "
                  + ", ".join(f"{r} {p}" for r, p in prios.items()), file=sys.stderr)
        elif res.get("rt_priority"):
            print(f"quadmanip run: the plant and controller loops ran in SCHED_FIFO {res['rt_priority']}",
                  file=sys.stderr)
        if res.get("cpu_affinity"):
            print("quadmanip run: CPUs per role (QUADMANIP_CPU_AFFINITY): "
                  + ", ".join(f"{r} {','.join(map(str, c))}" for r, c in res["cpu_affinity"].items()),
                  file=sys.stderr)
        polls = {r: us for r, us in (res.get("spin_us") or {}).items() if float(us) > 0}
        if polls:
            when = (" around the time the next input was due (QUADMANIP_SPIN_WHEN=due)"
                    if res.get("spin_when") == "due" else " before sleeping")
            print(f"quadmanip run: the loops polled their inputs{when} (QUADMANIP_SPIN_US, µs): "
                  + ", ".join(f"{r} {us}" for r, us in polls.items()), file=sys.stderr)
        for k in res["killed"]:
            print(f"quadmanip run: fault injected: killed '{k['process']}' at sim {k['at_s']:.2f} s", file=sys.stderr)
    info.update(scenario=scenario.name, duration=scenario.duration, seed=scenario.seed, sets=sets)
    (out / "run.json").write_text(json.dumps(info, indent=2))
    print(f"quadmanip run: done in {time.monotonic() - t0:.1f} s (real-time factor {info['real_time_factor']:.2f}x); "
          f"bag: {out}", file=sys.stderr)
    if not args.no_report:
        try:
            from .report import write_report
        except ImportError:
            print("quadmanip run: report module not available", file=sys.stderr)
            return 1 if plant_fault else 0
        metrics = write_report(out)
        print(f"quadmanip run: report: {out / 'report' / 'summary.md'}", file=sys.stderr)
        verdict = metrics.get("verdict") if isinstance(metrics, dict) else None
        if verdict:
            print(f"quadmanip run: {verdict}", file=sys.stderr)
    if plant_fault:
        print(f"quadmanip run: FAILED: {plant_fault}", file=sys.stderr)
        return 1
    return 0
