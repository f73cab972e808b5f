"""Runners: the ROS graph (nodes in processes per a deployment) and the in-process engine.

ROS graph, lockstep: the runner leases a private DDS domain (localhost discovery), writes the run's
`params.yaml` and `scenario.yaml` into the bag directory, starts the recorder, then the node
processes of the deployment, shows progress (sim time from the bag, real-time factor), waits for the
plant to end the scenario, stops the others with SIGINT (the recorder finalises the bag), and
reports any failure with the node's log and a non-zero exit.
"""
from __future__ import annotations

import json
import os
import pathlib
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

from quadmanip_ros import gcstats
from quadmanip_ros import topics as T
from quadmanip_ros.rtsched import ENV_LOOP_FIFO, parse_priority

from .ddsprofile import PROFILES_ENV, reader_reservation_xml, user_profiles_file
from .isolation import acquire_domain
from .scenario import Scenario

DEPLOYMENTS = {
    "aircraft": [["plant"], ["impedance", "dob", "ftrls", "reference"]],
    "processes": [["plant"], ["impedance"], ["dob"], ["ftrls"], ["reference"]],
    "single": [["plant", "impedance", "dob", "ftrls", "reference"]],
}
RECORDED = (T.CLOCK, T.MEASUREMENT, T.GROUND_TRUTH, T.CONTACT_WRENCH_TRUE, T.REFERENCE, T.JOINT_ACCEL_CMD,
            T.ACTUATOR_CMD, T.DOB_OUTPUT, T.CONTACT_WRENCH_ESTIMATE, T.ENVIRONMENT_ESTIMATE, T.DIAGNOSTICS)
#: what the plant publishes once per tick in lockstep (in realtime all but /clock: :func:`plant_published`)
PLANT_PUBLISHED = (T.CLOCK, T.MEASUREMENT, T.GROUND_TRUTH, T.CONTACT_WRENCH_TRUE)


def recorded(clock: str) -> tuple:
    """The topics a run records: :data:`RECORDED`, without /clock in realtime, where the plant does not
    publish sim time (quadmanip_sim.plant_node)."""
    return RECORDED if clock == "lockstep" else tuple(t for t in RECORDED if t is not T.CLOCK)


def plant_published(clock: str) -> tuple:
    """The topics the plant publishes once per tick with ``clock``."""
    return PLANT_PUBLISHED if clock == "lockstep" else tuple(t for t in PLANT_PUBLISHED if t is not T.CLOCK)
#: the recorder's keep-last depth per topic in realtime: 10 s at 1 kHz
REALTIME_RECORDER_DEPTH = 10_000
# subscribers of sim/measurement: impedance, dob, ftrls, reference, recorder
MEASUREMENT_SUBSCRIBERS = 5


class RunError(RuntimeError):
    pass


class PlantFault(RunError):
    """The scenario ran to its end and the bag is complete, but the plant reported a fault (its command
    failsafe tripped): a failed flight. ``result`` is what :func:`run_ros` would have returned."""

    def __init__(self, message: str, result: dict):
        super().__init__(message)
        self.result = result


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log: pathlib.Path


def recorder_env(env: dict[str, str], logdir: pathlib.Path, depth: int,
                 topics: tuple = RECORDED) -> tuple[dict[str, str], int]:
    """The recorder's environment: ``env`` plus a Fast DDS profiles file (written to ``logdir``, which
    ends up in the bag's ``logs/``) that reserves ``depth`` samples of the reader queue of every 1 kHz
    recorded topic when it is created (:mod:`.ddsprofile`): then a lag does not grow its memory.
    Returns (environment, samples reserved per topic); 0 and ``env`` unchanged if the user named a
    profiles file of their own, which wins."""
    if user_profiles_file(env) is not None:
        return env, 0
    path = logdir / "recorder_fastdds_profiles.xml"
    path.write_text(reader_reservation_xml({t.full(): depth for t in topics if t.rate_hz >= 1000.0}),
                    encoding="utf-8")
    return {**env, PROFILES_ENV[0]: str(path)}, depth


RECORDER_NODE = "quadmanip_recorder"      # recorder_node.NODE_NAME (not imported: it needs rclpy)


def recorder_host(deploy: str, value: str | None = None) -> int | None:
    """Where the recorder runs (``QUADMANIP_RECORDER_HOST``): ``process`` (default; its own process) or
    ``controllers``: inside the deployment's first process without the plant (``single``: the only
    one), as a thread with its own loop (``recorder_node.HostedRecorder``), so that the topics of that
    process reach it without a process boundary. Returns the index of the hosting process group, or
    None for its own process."""
    value = (os.environ.get("QUADMANIP_RECORDER_HOST", "process") if value is None else value) or "process"
    if value == "process":
        return None
    if value != "controllers":
        raise RunError(f"QUADMANIP_RECORDER_HOST={value!r}: must be 'process' or 'controllers'")
    groups = DEPLOYMENTS[deploy]
    return next((i for i, g in enumerate(groups) if "plant" not in g), 0)


def recorder_tap(value: str | None = None) -> bool:
    """Whether the recorder reads the node processes' topics through the record tap
    (``quadmanip_ros.tap``; ``QUADMANIP_RECORDER_TAP``, default ``1``) or subscribes to them over DDS
    (``0``). A DDS reader in another process costs every publish of the loop ~100 µs here; the tap,
    a pipe per node process, costs the serialisation and a write (docs/performance.md, "Session 12")."""
    value = (os.environ.get("QUADMANIP_RECORDER_TAP", "1") if value is None else value) or "1"
    if value not in ("0", "1"):
        raise RunError(f"QUADMANIP_RECORDER_TAP={value!r}: must be 0 or 1")
    return value == "1"


def _ros_arg(value) -> str:
    """A parameter value as ``-p name:=VALUE`` takes it (YAML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(str(v) if isinstance(v, int) and not isinstance(v, bool) else f"'{v}'"
                              for v in value) + "]"
    return str(value)


def recorder_wake_period() -> str | None:
    """``QUADMANIP_RECORDER_WAKE_PERIOD`` (s) for the recorder's ``wake_period``, else None (its default:
    5 ms; the bench's ``*_wake0`` variants measure 0 beside it)."""
    env = os.environ.get("QUADMANIP_RECORDER_WAKE_PERIOD")
    return env if env not in (None, "") else None


def default_recorder_nice(clock: str) -> int:
    """The recorder's nice value: ``QUADMANIP_RECORDER_NICE``, else 10 in realtime (off the control
    path) and 0 in lockstep."""
    env = os.environ.get("QUADMANIP_RECORDER_NICE")
    return int(env) if env not in (None, "") else (10 if clock == "realtime" else 0)


def cpu_plan(mode: str | None = None) -> dict[str, set] | None:
    """CPU affinity of the run's processes (``QUADMANIP_CPU_AFFINITY``): ``none`` (default) leaves it
    to the scheduler; ``split`` puts the plant and the recorder on the first CPU this process may use
    and every controller process on the others, so that a message that wakes the other side of the
    loop does not preempt the sender on its own CPU (docs/performance.md, "Wake-ups"); ``together``
    puts the plant and every controller process on the first CPU and the recorder on the others: the
    loop is a chain (each side waits for the other), so one CPU can carry it, and a message then
    wakes its reader without waking another vCPU (docs/performance.md, "Session 22"). Needs 2 CPUs."""
    mode = (os.environ.get("QUADMANIP_CPU_AFFINITY", "none") if mode is None else mode) or "none"
    if mode == "none":
        return None
    modes = ("split", "split-recorder-free", "split-recorder-controllers", "together")
    if mode not in modes:
        raise RunError(f"QUADMANIP_CPU_AFFINITY={mode!r}: must be 'none' or one of {', '.join(modes)}")
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return None
    if mode == "together":
        return {"plant": {cpus[0]}, "recorder": set(cpus[1:]), "controllers": {cpus[0]}}
    rec = {"split": {cpus[0]}, "split-recorder-free": None, "split-recorder-controllers": set(cpus[1:])}[mode]
    return {"plant": {cpus[0]}, "recorder": rec, "controllers": set(cpus[1:])}


def loop_fifo(fifo: int, role: str, plan: dict[str, set]) -> int:
    """The SCHED_FIFO priority of a node process of ``role`` when the loop runs at ``fifo``: one above
    it for the controllers where they share the plant's CPU (``cpu_plan`` ``together``), so that a
    measurement wakes them at once instead of after the rest of the plant's tick (truth, tap); else
    ``fifo``."""
    shared = role == "controllers" and bool(plan.get("plant")) and plan.get("plant") == plan.get("controllers")
    return fifo + 1 if shared else fifo


ENV_SPIN_US = "QUADMANIP_SPIN_US"
SPIN_ROLES = ("plant", "controllers")
#: the poll budget [µs] ``auto`` gives every node process in lockstep when each has a CPU of its own
#: (docs/performance.md, "Session 19": `aircraft` 2.39x -> 2.76x with recording, 2.85x -> 4.51x without)
LOCKSTEP_SPIN_US = "300"


def spin_plan(clock: str = "lockstep", processes: int = 2, cpus: int | None = None,
              value: str | None = None) -> dict[str, str]:
    """``QUADMANIP_SPIN_US`` -> {role: the poll budget [µs] its node processes get}
    (``quadmanip_ros.spin.LeanLoop.spin_ns``: poll the loop's inputs for up to that long before a
    blocking wait). ``auto`` (default, also unset or empty): :data:`LOCKSTEP_SPIN_US` everywhere in
    lockstep when the deployment's ``processes`` node processes are no more than the ``cpus`` this
    process may use (default: its affinity), else 0; 0 in realtime, where polling took the CPU the
    other loop process and the recorder need (docs/performance.md, "Session 18"). A number: that
    budget in every node process (0 = off). ``plant:N``, ``controllers:N`` or both, comma-separated:
    that role's processes only (``plant``: the one with the plant; ``controllers``: every other node
    process), 0 in the other. Why: docs/performance.md, "Session 19"."""
    v = (os.environ.get(ENV_SPIN_US, "") if value is None else value).strip() or "auto"
    if v == "auto":
        if cpus is None:
            cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        us = LOCKSTEP_SPIN_US if clock == "lockstep" and processes <= cpus else "0"
        return {r: us for r in SPIN_ROLES}
    if ":" not in v:
        _spin_us(v, v)
        return {r: v for r in SPIN_ROLES}
    plan = {r: "0" for r in SPIN_ROLES}
    seen: set[str] = set()
    for part in v.split(","):
        role, sep, us = part.partition(":")
        role = role.strip()
        if not sep or role not in SPIN_ROLES or role in seen:
            raise RunError(f"{ENV_SPIN_US}={v!r}: each part must be plant:N or controllers:N (µs), once each, "
                           "or the whole value 'auto' or one number for every node process")
        seen.add(role)
        plan[role] = _spin_us(us.strip(), v)
    return plan


def _spin_us(us: str, whole: str) -> str:
    from quadmanip_ros.link import spin_us
    try:
        if not us.strip():          # a role without its number ("controllers:"), not 0
            raise ValueError("a role has no number of microseconds")
        spin_us(us)
    except ValueError as exc:
        raise RunError(f"{ENV_SPIN_US}={whole!r}: {exc}") from None
    return us


ENV_RT_PRIORITY = "QUADMANIP_RT_PRIORITY"
#: the SCHED_FIFO priority ``auto`` takes (ros2_control's controller manager asks for 50 too)
AUTO_RT_PRIORITY = 50


def rt_priority(clock: str = "lockstep", value: str | None = None) -> tuple[int | None, bool]:
    """``QUADMANIP_RT_PRIORITY`` -> (SCHED_FIFO priority for the loop's node processes or None,
    whether it is required). ``auto`` (default): :data:`AUTO_RT_PRIORITY` in realtime where the
    machine allows it (else the normal class, with a notice), none in lockstep; ``off``: none; a
    number 1-98: that priority, and a run fails at once with a clear error where it is not allowed
    (``check_rt_priority``). The plant and the controllers take it as their loops start (every
    thread they have then, Fast DDS's too: ``quadmanip_ros.rtsched``, which says why not at exec);
    the recorder stays in the normal class, below them. Needs root, CAP_SYS_NICE or an
    RLIMIT_RTPRIO that allows it. The kernel's RT throttling (``sched_rt_runtime_us``) keeps a share
    of each CPU for the rest of the machine. Why: docs/performance.md, "Session 14"."""
    v = (os.environ.get(ENV_RT_PRIORITY, "auto") if value is None else value).strip() or "auto"
    if v == "off":
        return None, False
    if v == "auto":
        return (AUTO_RT_PRIORITY if clock == "realtime" else None), False
    prio = parse_priority(v)
    if prio is None:
        raise RunError(f"{ENV_RT_PRIORITY}={v!r}: must be 'auto', 'off' or a SCHED_FIFO priority 1-98")
    return prio, True


def rt_refusal(prio: int) -> str | None:
    """Why this machine does not let a child of this process take SCHED_FIFO ``prio`` (tried in a
    short-lived child), or None if it does."""
    code = ("import os, sys\ntry:\n    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[1])))\n"
            "except OSError as e:\n    print(e)\n    sys.exit(3)\n")
    r = subprocess.run([sys.executable, "-c", code, str(prio)], capture_output=True, text=True, timeout=30)
    return None if r.returncode == 0 else ((r.stdout or r.stderr).strip() or f"exit code {r.returncode}")


def check_rt_priority(prio: int) -> None:
    """RunError if SCHED_FIFO ``prio`` is not allowed here, saying why and what to do."""
    why = rt_refusal(prio)
    if why is not None:
        raise RunError(f"{ENV_RT_PRIORITY}={prio}: SCHED_FIFO is not permitted here ({why}); "
                       "it needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least that priority; "
                       f"unset {ENV_RT_PRIORITY} or set it to 'off'")


_POLICIES = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
             if hasattr(os, n)}


def scheduling_of(pid: int) -> dict | None:
    """The scheduling of every thread of process ``pid``: {"policy": {name: threads}, "priority":
    {priority: threads}, "threads": n}; None if the process is gone."""
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return None
    policy: dict[str, int] = {}
    prio: dict[int, int] = {}
    for tid in tids:
        try:
            pol = os.sched_getscheduler(tid)
            pr = os.sched_getparam(tid).sched_priority
        except OSError:         # the thread ended meanwhile
            continue
        name = _POLICIES.get(pol, str(pol))
        policy[name] = policy.get(name, 0) + 1
        prio[pr] = prio.get(pr, 0) + 1
    return {"policy": policy, "priority": prio, "threads": sum(policy.values())}


def _start(name: str, cmd: list[str], env: dict, logdir: pathlib.Path, nice: int = 0,
           cpus: set | None = None, pass_fds: tuple = ()) -> Proc:
    log = logdir / f"{name}.log"
    f = open(log, "w")
    wrap = os.environ.get(f"QUADMANIP_WRAP_{name.upper()}", "") if name.isidentifier() else ""
    if wrap:   # diagnosis only (docs/performance.md): e.g. QUADMANIP_WRAP_RECORDER="heaptrack -o /tmp/ht"
        import shlex
        cmd = [*shlex.split(wrap), *cmd]

    def pre():
        if nice:
            os.nice(nice)
        if cpus:
            os.sched_setaffinity(0, cpus)
    p = subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True,
                         preexec_fn=pre if (nice or cpus) else None, pass_fds=pass_fds)
    return Proc(name, p, log)


def _stop(proc: Proc, sig=signal.SIGINT, timeout: float = 20.0) -> int:
    if proc.popen.poll() is None:
        try:
            os.killpg(proc.popen.pid, sig)
        except ProcessLookupError:
            pass
        try:
            proc.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.popen.pid, signal.SIGKILL)
            proc.popen.wait(timeout=10)
    return proc.popen.returncode


def _tail(path: pathlib.Path, n: int = 25) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def _sim_progress(log: pathlib.Path, scenario: Scenario) -> float:
    """Sim seconds reached, from the plant's PROGRESS lines (0 before the first)."""
    try:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.startswith("PROGRESS ")]
    except OSError:
        return 0.0
    return int(lines[-1].split()[1]) / float(scenario.params.sensors.rate) if lines else 0.0


def parse_kill(specs) -> dict[str, float]:
    """``["impedance@5", ...]`` -> {process name: sim time [s]} (fault injection, ``--kill``)."""
    out: dict[str, float] = {}
    for spec in specs or ():
        name, sep, at = str(spec).partition("@")
        try:
            t = float(at) if sep else float("nan")
        except ValueError:
            t = float("nan")
        if not name or not (t >= 0.0):
            raise RunError(f"--kill {spec!r}: expected NODE@SIM_SECONDS, e.g. impedance@5")
        out[name] = t
    return out


def run_ros(scenario: Scenario, out: pathlib.Path, deploy: str = "aircraft", clock: str = "lockstep",
            record: bool = True, progress=None, command_timeout: float = 5.0,
            kill: dict[str, float] | None = None, recorder_nice: int | None = None) -> dict:
    """Run the scenario through the ROS graph. ``kill`` (fault injection): {process: sim time [s]}:
    that node process is SIGKILLed once the plant has reached the time; the others keep running to
    the scenario's end, and the result lists the kills and what each topic then lacks (no failure)."""
    if deploy not in DEPLOYMENTS:
        raise RunError(f"unknown deployment {deploy!r}; choose from {', '.join(DEPLOYMENTS)}")
    kill = dict(kill or {})
    groups = {"+".join(g) for g in DEPLOYMENTS[deploy]}
    for name in kill:
        if name not in groups or name == "plant":
            raise RunError(f"--kill {name}: no such node process in deployment {deploy!r} "
                           f"(processes: {', '.join(sorted(groups - {'plant'}))}); a single node needs "
                           "--deploy processes")
    host = recorder_host(deploy) if record else None
    tap = record and host is None and recorder_tap()
    try:
        gcstats.policy_from_env()       # a bad QUADMANIP_GC fails here, not in every node process
    except gcstats.GcPolicyError as exc:
        raise RunError(str(exc)) from None
    plan = cpu_plan() or {}                                 # so does a bad QUADMANIP_CPU_AFFINITY
    node_cpus = set().union(*(plan[r] for r in SPIN_ROLES)) if plan else None
    # so does a bad QUADMANIP_SPIN_US; auto does not poll where the node processes share a CPU
    spins = spin_plan(clock, len(DEPLOYMENTS[deploy]), cpus=len(node_cpus) if node_cpus else None)
    try:
        from quadmanip_ros.link import spin_when_from_env
        spin_when = spin_when_from_env()                    # and a bad QUADMANIP_SPIN_WHEN
    except ValueError as exc:
        raise RunError(str(exc)) from None
    if host is not None and kill:
        raise RunError("--kill with QUADMANIP_RECORDER_HOST=controllers: killing a node process would kill "
                       "the recorder it hosts and leave the bag unfinished; fault injection needs the "
                       "recorder in its own process")
    killed: list[dict] = []
    import shutil
    import tempfile
    if out.exists() and any(out.iterdir()):
        raise RunError(f"output directory {out} exists and is not empty; a run never overwrites a bag")
    logdir = pathlib.Path(tempfile.mkdtemp(prefix="quadmanip-logs-"))
    params_path = scen_path = None
    lease = acquire_domain()
    env = lease.env()
    env.pop(ENV_LOOP_FIFO, None)        # only what this run asks for (below)
    env.setdefault("PYTHONUNBUFFERED", "1")
    if clock == "lockstep":
        # lockstep waits for every hop: Fast DDS's synchronous publication sends in the caller instead of
        # waking its sender thread per message (bench: 1.2-1.8x on top of the lean executor)
        env.setdefault("RMW_FASTRTPS_PUBLICATION_MODE", "SYNCHRONOUS")
    def ros_args():
        return ["--ros-args", "--params-file", str(params_path),
                "-p", f"scenario_file:={scen_path}", "-p", f"clock:={clock}",
                "-p", f"duration:={scenario.duration}", "-p", f"seed:={scenario.seed}",
                "-p", f"command_timeout:={command_timeout}", "-p", "wait_for_graph:=true",
                # the start-up barrier counts the recorder's DDS readers; a tapped recorder has none
                "-p", f"graph_recorder:={'true' if record and not tap else 'false'}",
                "-p", "exit_on_complete:=false", "-p", "graph_settle:=1.5",
                "-p", f"wait_for_subscribers:={MEASUREMENT_SUBSCRIBERS if record and not tap else MEASUREMENT_SUBSCRIBERS - 1}"]
    procs: list[Proc] = []
    rec_proc: Proc | None = None       # the process that records: the recorder's own, or its host's
    fifo, required = rt_priority(clock)
    rt_note = None
    if fifo is not None:
        if required:
            check_rt_priority(fifo)
        else:
            why = rt_refusal(fifo)
            if why is not None:     # auto: the normal class, said once
                rt_note = (f"the node processes run in the normal scheduling class: SCHED_FIFO {fifo} is "
                           f"not permitted here ({why}); realtime misses more ticks that way "
                           "(docs/performance.md, \"Session 14\")")
                print(f"quadmanip run: note: {rt_note}", file=sys.stderr, flush=True)
                fifo = None
    t_start = time.monotonic()
    pipes: list[tuple[int, int]] = []      # the record tap: (read fd, write fd) per node process
    mine: set[int] = set()                 # those of its fds this process still has open

    def close_fd(fd: int) -> None:
        if fd in mine:
            mine.discard(fd)
            os.close(fd)
    link_env: dict = {}
    link_fds: dict = {}
    try:
        from quadmanip_ros.link import links_enabled, make_links
        names = ["+".join(g) for g in DEPLOYMENTS[deploy]]
        if len(names) > 1 and links_enabled():
            # the loop links (quadmanip_ros.link): a pipe from every node process to every other one;
            # a full pipe waits up to 1 s in lockstep (nothing lost), not at all in realtime
            link_env, link_fds, made = make_links(names, 1.0 if clock == "lockstep" else 0.0)
            mine.update(made)
        if record:
            rec_params: dict = {"use_sim_time": clock == "lockstep" and not tap, "output": str(out),
                                "topics": [f"{t.full()}:{t.type_name}" for t in recorded(clock)]}
            if tap:
                from quadmanip_ros.tap import make_pipe
                pipes = [make_pipe() for _ in DEPLOYMENTS[deploy]]
                mine.update(fd for pair in pipes for fd in pair)
                rec_params["tap_fds"] = [r for r, _ in pipes]
                rec_params["tap_sim_time"] = clock == "lockstep"
            if clock == "lockstep" and not kill:   # every 1 kHz topic carries one message per tick: drain until then
                rec_params["expect_count"] = scenario.ticks
            elif not kill:
                # realtime: the plant publishes each of its topics once per tick, the controllers skip
                # ticks; a recorder lagging at nice 10 may still be taking when told to stop, and
                # "nothing new for 0.2 s" can come from a stall of the machine, not from the end
                rec_params["expect_count"] = scenario.ticks
                rec_params["expect_topics"] = [t.full() for t in plant_published(clock)]
            # realtime: the recorder is off the control path; a lower CPU priority lets the plant and the
            # controllers run first when the cores are short, and its reader queues absorb the wait:
            # REALTIME_RECORDER_DEPTH messages per topic (1000, one second, lost ~490 per plant topic in
            # a 10-minute soak here; docs/performance.md, "Soak")
            depth = REALTIME_RECORDER_DEPTH if clock == "realtime" else T.DEPTH
            rec_params["qos_depth"], rec_params["offered_depth"] = depth, T.DEPTH
            # the nice value goes to the recorder's Python thread only (taking and writing): its DDS
            # threads, which move samples from the writers into those queues, keep priority 0. With the
            # whole process at nice 10 they too starved for over a second and the publishers' keep-last
            # 1000 histories dropped samples before the recorder had them (30 /clock messages in 600 s).
            rec_params["writer_nice"] = default_recorder_nice(clock) if recorder_nice is None else recorder_nice
            if recorder_wake_period() is not None:
                rec_params["wake_period"] = float(recorder_wake_period())
            rec_env, reserved = recorder_env(env, logdir, depth, recorded(clock))
            if host is None:
                rec_cmd = [sys.executable, "-m", "quadmanip_bringup.recorder_node", "--ros-args",
                           *[a for k, v in rec_params.items() for a in ("-p", f"{k}:={_ros_arg(v)}")]]
                rec_proc = _start("recorder", rec_cmd, rec_env, logdir, cpus=plan.get("recorder"),
                                  pass_fds=tuple(r for r, _ in pipes))
                procs.append(rec_proc)
                for r, _ in pipes:      # the recorder's now: the pipes end when the node processes exit
                    close_fd(r)
                deadline = time.monotonic() + 60
                while "RECORDER_READY" not in rec_proc.log.read_text(errors="replace"):
                    if rec_proc.popen.poll() is not None or time.monotonic() > deadline:
                        raise RunError(f"recorder failed to start:\n{_tail(rec_proc.log)}")
                    time.sleep(0.05)
            else:       # hosted by a node process: its parameters in a file of its own
                import yaml
                rec_params_path = logdir / "recorder.params.yaml"
                rec_params_path.write_text(yaml.safe_dump({RECORDER_NODE: {"ros__parameters": rec_params}}),
                                           encoding="utf-8")
        # a hosted recorder creates the bag directory only when its host starts, and refuses a directory
        # that is not empty: then the run's configuration waits in the logs and is copied at the end
        params_path, scen_path = scenario.write(out if host is None else logdir / "config")
        plant_proc = None
        for i, group in enumerate(DEPLOYMENTS[deploy]):
            name = "+".join(group)
            args, p_env = ros_args(), env
            if host == i:
                group, name = [*group, "recorder"], name + "+recorder"
                args, p_env = [*args, "--params-file", str(rec_params_path)], rec_env
            cmd = [sys.executable, "-m", "quadmanip_bringup.container", *group, "--", *args]
            fds: tuple = ()
            if tap:
                w = pipes[i][1]
                # a full pipe spills into the node process's memory; past the spill's limit (256 MiB)
                # lockstep waits for the recorder (nothing lost), realtime drops and counts
                p_env = {**p_env, "QUADMANIP_TAP_FD": str(w), "QUADMANIP_TAP_FULL": "block" if clock == "lockstep" else "drop",
                         "QUADMANIP_TAP_TOPICS": ",".join(t.full() for t in recorded(clock))}
                fds = (w,)
            base = "+".join(DEPLOYMENTS[deploy][i])
            if base in link_env:
                p_env = {**p_env, **link_env[base]}
                fds = (*fds, *link_fds[base])
            role = "plant" if "plant" in group else "controllers"
            if fifo is not None:     # taken by the process as its loop starts (quadmanip_ros.rtsched)
                p_env = {**p_env, ENV_LOOP_FIFO: str(loop_fifo(fifo, role, plan))}
            p_env = {**p_env, ENV_SPIN_US: spins[role]}
            p = _start(name, cmd, p_env, logdir, cpus=plan.get(role), pass_fds=fds)
            if tap:
                close_fd(pipes[i][1])
            for fd in link_fds.get(base, ()):
                close_fd(fd)
            procs.append(p)
            if "plant" in group:
                plant_proc = p
            if host == i:
                rec_proc = p
        # wait for the plant to finish the scenario; watch every process
        last = time.monotonic()
        while plant_proc.popen.poll() is None and "SCENARIO_COMPLETE" not in plant_proc.log.read_text(errors="replace"):
            if kill:
                sim = _sim_progress(plant_proc.log, scenario)
                for p in procs:
                    if p.name in kill and p.popen.poll() is None and sim >= kill[p.name]:
                        os.killpg(p.popen.pid, signal.SIGKILL)
                        p.popen.wait(timeout=10)
                        killed.append({"process": p.name, "requested_s": kill[p.name], "at_s": sim})
            for p in procs:
                if p is not plant_proc and p.popen.poll() is not None and not any(
                        k["process"] == p.name for k in killed):
                    raise RunError(f"node process '{p.name}' exited with code {p.popen.returncode}:\n{_tail(p.log)}")
            time.sleep(0.1)
            if progress is not None and time.monotonic() - last >= 1.0:
                last = time.monotonic()
                progress(time.monotonic() - t_start, _sim_progress(plant_proc.log, scenario))
        code = plant_proc.popen.poll()
        if code is not None and code != 0:
            raise RunError(f"plant exited with code {code}:\n{_tail(plant_proc.log)}")
        wall = time.monotonic() - t_start
        # how each process ran (QUADMANIP_RT_PRIORITY): every thread's scheduling, at the scenario's end
        watched = procs if rec_proc is None or any(rec_proc is p for p in procs) else [*procs, rec_proc]
        scheduling = {p.name: scheduling_of(p.popen.pid) for p in watched}
        summary = {}
        if record and tap:
            # the tap: the node processes first; each ends its pipe, and the recorder reads to the ends
            for p in procs:
                if p is not rec_proc:
                    _stop(p)
        if record:
            # DDS: stop the recorder first, while every writer is still alive to deliver what is in flight
            rc = _stop(rec_proc, timeout=60)
            for line in rec_proc.log.read_text(errors="replace").splitlines():
                if line.startswith("RECORDER_SUMMARY "):
                    summary = json.loads(line.split(" ", 1)[1])
            if rc != 0 or not summary:
                raise RunError(f"recorder failed (exit {rc}):\n{_tail(rec_proc.log)}")
            if clock == "lockstep":
                # nothing lost: in lockstep every 1 kHz topic carries exactly one message per tick
                received = summary.get("received", {})
                written = summary.get("written", {})
                lost = {t.full(): scenario.ticks - int(written.get(t.full(), 0))
                        for t in RECORDED if t.rate_hz >= 1000.0}
                lost = {k: v for k, v in lost.items() if v != 0}
                t_sum = summary.get("tap") or {}
                if t_sum.get("dropped") and not killed:
                    raise RunError(f"the record tap dropped messages: {t_sum['dropped']}")
                if killed:  # the killed nodes' topics end early: expected, reported, not a failure
                    summary["missing_after_kill"] = lost
                elif lost or received != written:
                    raise RunError(f"the bag is incomplete: messages missing per topic {lost} "
                                   f"(received {received}, written {written})")
        for p in procs:
            if p is not rec_proc:
                _stop(p)
        # the plant ran to the end but under its command failsafe: the bag is complete, the run failed
        result = {"wall_s": wall, "recorder": summary, "domain_id": lease.domain_id, "bag": str(out),
                  "recorder_host": "+".join(DEPLOYMENTS[deploy][host]) if host is not None else None,
                  "killed": killed, "recorder_reserved": reserved if record else None,
                  "rt_priority": fifo, "rt_note": rt_note, "scheduling": scheduling, "spin_us": spins,
                  "rt_priorities": {r: loop_fifo(fifo, r, plan) for r in SPIN_ROLES} if fifo is not None else None,
                  "cpu_affinity": {r: sorted(plan[r]) for r in (*SPIN_ROLES, "recorder") if plan.get(r)} or None,
                  "spin_when": spin_when}
        faults = [ln for ln in plant_proc.log.read_text(errors="replace").splitlines() if ln.startswith("PLANT_FAULT ")]
        if faults:
            raise PlantFault(f"the plant reported a fault: {faults[-1][len('PLANT_FAULT '):]}; bag kept in {out}",
                             result)
        return result
    finally:
        for fd in list(mine):
            close_fd(fd)
        for p in procs:
            if p is rec_proc and p.popen.poll() is None:
                # an interrupted run: a second SIGINT tells the recorder not to wait for the lockstep
                # message count (expect_count) that this run will not reach
                try:
                    os.killpg(p.popen.pid, signal.SIGINT)
                    time.sleep(0.1)
                except ProcessLookupError:
                    pass
            _stop(p, signal.SIGINT, timeout=10)
        lease.release()
        out.mkdir(parents=True, exist_ok=True)
        if host is not None and params_path is not None:
            for src in (params_path, scen_path):
                shutil.copy2(src, out / src.name)
        shutil.move(str(logdir), str(out / "logs"))
