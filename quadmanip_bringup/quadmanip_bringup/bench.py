"""`quadmanip bench [--quick]`: the benchmark of issue 9, measured side by side in one run.

Writes ``bench/results/latest.json`` and ``bench/results/latest.md`` (keys: docs/performance.md,
"Benchmark"). Parts, in this order, all on the paper scenario:

1. in-process engine real-time factor (sim s per wall s), without and with recording (a BagWriter in
   a temporary directory, every topic the engine records), and without recording on the Python
   path (``QUADMANIP_COMPILED=0``: no numba kernels; the ratio of the compiled ones);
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

from . import stealtime, wakeprobe
from .isolation import restore_environ
from .scenario import ScenarioError, load

SCHEMA = 2
DEPLOY_ORDER = ("aircraft", "processes", "single")
# targets of issue 9: real-time factors (lockstep, recording every topic) ...
TARGETS = {"engine": 20.0, "aircraft": 2.0, "processes": 1.0, "single": 5.0}
# ... realtime aircraft at 1 kHz with the recorder ...
RT_TARGETS = {"missed_fraction": 0.001, "latency_p99_us": 800.0, "lost": 0}
# ... and the soak of issue 10 (10 min realtime): memory growth of every process
SOAK_TARGET_GROWTH_PCT = 5.0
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
            "platform": platform.platform(), "rmw": os.environ.get("RMW_IMPLEMENTATION"), **versions,
            "idle": idle_config()}


def idle_config(root: pathlib.Path = pathlib.Path("/")) -> dict[str, Any]:
    """How this machine idles and shares its CPUs with real-time threads, which the realtime figures
    depend on (docs/performance.md, "Session 18" and "Session 19"): the cpuidle driver and governor,
    the haltpoll driver's guest poll limit [ns] (0: an idle vCPU halts at once), the kernel's RT
    throttling (``sched_rt_runtime_us`` of ``sched_rt_period_us``) and the kernel's preemption model
    from its command line. A value this machine does not have is None."""
    def read(rel: str) -> str | None:
        try:
            return (root / rel).read_text().strip()
        except OSError:
            return None

    def num(rel: str) -> int | None:
        v = read(rel)
        try:
            return int(v) if v is not None else None
        except ValueError:
            return None
    cmdline = (read("proc/cmdline") or "").split()
    preempt = next((a.split("=", 1)[1] for a in cmdline if a.startswith("preempt=")), None)
    return {"cpuidle_driver": read("sys/devices/system/cpu/cpuidle/current_driver"),
            "cpuidle_governor": read("sys/devices/system/cpu/cpuidle/current_governor"),
            "guest_halt_poll_ns": num("sys/module/haltpoll/parameters/guest_halt_poll_ns"),
            "sched_rt_runtime_us": num("proc/sys/kernel/sched_rt_runtime_us"),
            "sched_rt_period_us": num("proc/sys/kernel/sched_rt_period_us"),
            "preempt": preempt}


def git_commit() -> str | None:
    """The short commit of the working directory's checkout (+dirty), or None outside git."""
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
def _with_env(key: str, value: str, fn):
    """``fn()`` with ``os.environ[key] = value``, the environment restored after."""
    saved = {key: os.environ.get(key)}
    os.environ[key] = value
    try:
        return fn()
    finally:
        restore_environ(saved)


def engine_rtf(scenario, record: bool, workdir: pathlib.Path, fused: bool = True) -> dict[str, Any]:
    """Real-time factor of one in-process engine run (construction not timed); ``fused=False``: every
    tick through the stages' Python methods (no compiled_engine block)."""
    from .bagfile import BagWriter
    from .engine import Engine

    writer = None
    if record:
        rec_dir = workdir / "engine-rec"
        shutil.rmtree(rec_dir, ignore_errors=True)      # the bag of an earlier engine run of this bench
        writer = BagWriter(rec_dir)
    try:
        eng = Engine(scenario, writer)
        res = eng.run(fused=fused)
    finally:
        if writer is not None:
            writer.close()
    out = {"sim_s": res.sim_s, "wall_s": res.wall_s, "real_time_factor": res.real_time_factor,
           "us_per_tick": 1e6 * res.wall_s / max(res.ticks, 1), "fused_ticks": res.fused_ticks}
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


# ---------------------------------------------------------------------------------------- processes
def _children() -> dict[int, str]:
    """Child processes of this one (the runner's recorder and node containers): pid -> name."""
    me = os.getpid()
    out = {}
    for d in pathlib.Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            if int(stat[stat.rindex(")") + 2:].split()[1]) != me:
                continue
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        if "quadmanip_bringup.recorder_node" in args:
            out[int(d.name)] = "recorder"
        elif "quadmanip_bringup.container" in args:
            i = args.index("quadmanip_bringup.container") + 1
            names = []
            while i < len(args) and args[i] not in ("--", "--ros-args"):
                names.append(args[i])
                i += 1
            out[int(d.name)] = "+".join(names)
    return out


def parse_proc_stat(text: str) -> tuple[int, int, int]:
    """(total, idle, steal) jiffies of the machine from ``/proc/stat``'s ``cpu`` line (idle includes
    iowait; total is user..steal, guest time being part of user)."""
    for line in text.splitlines():
        f = line.split()
        if f and f[0] == "cpu":
            v = [int(x) for x in f[1:9]] + [0] * max(0, 8 - len(f[1:9]))
            return sum(v), v[3] + v[4], v[7]
    raise ValueError("/proc/stat: no 'cpu' line")


def parse_psi_some(text: str) -> int:
    """``total`` of the ``some`` line of a PSI file (``/proc/pressure/cpu``): µs during which at least
    one runnable task waited for a CPU."""
    for line in text.splitlines():
        if line.startswith("some "):
            for part in line.split()[1:]:
                k, _, v = part.partition("=")
                if k == "total":
                    return int(v)
    raise ValueError("PSI: no 'some ... total=' line")


def machine_sample() -> tuple[float, int, int, int, int | None] | None:
    """(time.time(), total, idle, steal jiffies, CPU pressure µs or None) now; None without /proc/stat."""
    try:
        total, idle, steal = parse_proc_stat(pathlib.Path("/proc/stat").read_text())
    except (OSError, ValueError):
        return None
    try:
        psi = parse_psi_some(pathlib.Path("/proc/pressure/cpu").read_text())
    except (OSError, ValueError):
        psi = None
    return time.time(), total, idle, steal, psi


def machine_window(a, b) -> dict[str, float | None]:
    """What the whole machine did between two ``machine_sample`` s: ``steal_pct`` (share of CPU time
    the hypervisor gave elsewhere), ``cpu_pressure_pct`` (share of wall time in which a runnable task
    waited for a CPU: PSI, measured in time). Not the machine's busy time: /proc/stat samples it at
    the scheduler tick, which a 1 kHz timer loop is aligned with (it read 0.3 and 2.0 cores for two
    realtime runs whose processes used 0.8)."""
    dt = max(b[0] - a[0], 1e-9)
    dtotal = max(b[1] - a[1], 1)
    out = {"wall_s": dt, "steal_pct": 100.0 * (b[3] - a[3]) / dtotal, "cpu_pressure_pct": None}
    if a[4] is not None and b[4] is not None:
        out["cpu_pressure_pct"] = 100.0 * (b[4] - a[4]) / 1e6 / dt
    return out


class ProcSampler:
    """Samples, every ``period_s`` on a thread, the CPU seconds (utime + stime) and the resident set
    (VmRSS) of every child process of the bench: (wall time.time(), cpu_s, rss_kB) per process name;
    and the whole machine (``machine_sample``), to tell a slow run of the code from a busy machine."""

    def __init__(self, period_s: float = 0.5):
        import threading
        self.period_s = period_s
        self.samples: dict[str, list[tuple[float, float, int]]] = {}
        self.machine_samples: list[tuple] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._hz = os.sysconf("SC_CLK_TCK")

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.is_set():
            ms = machine_sample()
            if ms is not None:
                self.machine_samples.append(ms)
            now = time.time()
            for pid, name in _children().items():
                try:
                    stat = pathlib.Path(f"/proc/{pid}/stat").read_text()
                    f = stat[stat.rindex(")") + 2:].split()
                    cpu = (int(f[11]) + int(f[12])) / self._hz
                    rss = 0
                    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
                        if line.startswith("VmRSS:"):
                            rss = int(line.split()[1])
                            break
                except (OSError, ValueError, IndexError):
                    continue
                self.samples.setdefault(name, []).append((now, cpu, rss))
            self._stop.wait(self.period_s)

    def machine(self, t0: float | None, t1: float | None) -> dict[str, float | None] | None:
        """``machine_window`` over [t0, t1] (the tick loop); None with fewer than two samples in it."""
        win = [x for x in self.machine_samples if (t0 is None or x[0] >= t0) and (t1 is None or x[0] <= t1)]
        if len(win) < 2:
            return None
        return machine_window(win[0], win[-1])

    def summary(self, t0: float | None, t1: float | None, warmup_s: float = 0.0) -> dict[str, Any]:
        """Per process, over the wall window [t0, t1] (the tick loop): ``cpu_cores`` (CPU seconds per
        wall second, 1.0 = one core busy), ``rss_kb_start``/``end``/``max`` and ``rss_growth_pct``
        from the first sample at least ``warmup_s`` into the window to the last one."""
        out = {}
        for name, ss in self.samples.items():
            win = [x for x in ss if (t0 is None or x[0] >= t0) and (t1 is None or x[0] <= t1)]
            if len(win) < 2:
                continue
            a, b = win[0], win[-1]
            base = next((x for x in win if x[0] >= a[0] + warmup_s), a)
            out[name] = {"cpu_cores": (b[1] - a[1]) / max(b[0] - a[0], 1e-9),
                         "rss_kb_start": base[2], "rss_kb_end": b[2], "rss_kb_max": max(x[2] for x in win),
                         "rss_growth_pct": 100.0 * (b[2] - base[2]) / max(base[2], 1), "samples": len(win)}
        return out


# ---------------------------------------------------------------------------------------- ROS graph
_LOG_T = re.compile(r"\[(\d+\.\d+)\]")
# A variant of the ROS graph: the environment of every process of the run, set explicitly for each
# run: the executor (QUADMANIP_EXECUTOR), Fast DDS's publication mode (RMW_FASTRTPS_PUBLICATION_MODE),
# process-local delivery (QUADMANIP_LOCAL_DELIVERY), and the opt-in knobs of docs/performance.md
# ("Local delivery and wake-ups"): polling before blocking, CPU affinity, the recorder's nice value.
def _variant(executor: str, mode: str, local: bool, **knobs: str) -> dict[str, str]:
    return {"QUADMANIP_EXECUTOR": executor, "RMW_FASTRTPS_PUBLICATION_MODE": mode,
            "QUADMANIP_LOCAL_DELIVERY": "1" if local else "0", **knobs}


#: the hops through a topic whose DDS publish local delivery defers (docs/performance.md, "Session 7")
DEFERRED_HOPS_NOTE = ("With local delivery (`lean_local`) the DDS publish of a topic read in its own process "
                      "(joint_accel_cmd, dob, reference, environment) waits until the drain ends, after the "
                      "actuator command: its source timestamp is then no publish time, and the hops into and out "
                      "of it are not transport + compute (one comes out negative). Sensor to actuator and the "
                      "plant hop are unaffected.")

_A, _S = "ASYNCHRONOUS", "SYNCHRONOUS"
_VARIANT_BASE_KEYS = ("QUADMANIP_EXECUTOR", "RMW_FASTRTPS_PUBLICATION_MODE", "QUADMANIP_LOCAL_DELIVERY")
VARIANTS = {
    # plain rclpy: its default executor and publication, the recorder a DDS subscriber like any other,
    # the normal scheduling class (every other variant has the runner's default, QUADMANIP_RT_PRIORITY
    # auto: SCHED_FIFO in realtime where allowed)
    "baseline": _variant("single", _A, False, QUADMANIP_RECORDER_TAP="0", QUADMANIP_RT_PRIORITY="off",
                         QUADMANIP_SPIN_US="0"),
    "events": _variant("events", _A, False),
    "lean": _variant("lean", _A, False),
    "lean_sync": _variant("lean", _S, False),
    "single_sync": _variant("single", _S, False),
    # the lean loop with process-local delivery (quadmanip_ros.localbus): the default since it was measured
    "lean_local": _variant("lean", _S, True),
    "lean_local_async": _variant("lean", _A, True),
    "lean_local_spin": _variant("lean", _S, True, QUADMANIP_SPIN_US="1000"),
    "lean_local_spin300": _variant("lean", _S, True, QUADMANIP_SPIN_US="300"),
    # no polling in either clock (the runner's auto polls in lockstep where each node process has a CPU)
    "lean_local_nospin": _variant("lean", _S, True, QUADMANIP_SPIN_US="0"),
    # polling in one role's processes only (runner.spin_plan): the plant's, or the controllers'
    "lean_local_spin_plant": _variant("lean", _S, True, QUADMANIP_SPIN_US="plant:1000"),
    "lean_local_spin_ctl": _variant("lean", _S, True, QUADMANIP_SPIN_US="controllers:1000"),
    "lean_local_spin_plant300": _variant("lean", _S, True, QUADMANIP_SPIN_US="plant:300"),
    # polling around the time the next input is due instead of right after a turn (link.ArrivalClock)
    "lean_local_due300": _variant("lean", _S, True, QUADMANIP_SPIN_US="300", QUADMANIP_SPIN_WHEN="due"),
    "lean_local_due500": _variant("lean", _S, True, QUADMANIP_SPIN_US="500", QUADMANIP_SPIN_WHEN="due"),
    "lean_local_nice": _variant("lean", _S, True, QUADMANIP_RECORDER_NICE="10"),
    "lean_local_wake0": _variant("lean", _S, True, QUADMANIP_RECORDER_WAKE_PERIOD="0"),
    "lean_local_nodefer": _variant("lean", _S, True, QUADMANIP_LOCAL_DEFER="0"),
    "lean_local_keep": _variant("lean", _S, True, QUADMANIP_LOCAL_DETACH="0"),
    "lean_local_bg": _variant("lean", _S, True, QUADMANIP_LOCAL_BACKGROUND="1"),
    # no compiled (numba) kernels: the plant's RK4 tick and Kinematics.evaluate on the Python path
    "lean_local_uncompiled": _variant("lean", _S, True, QUADMANIP_COMPILED="0"),
    # the recorder in the controllers' process, a thread with its own loop (runner.recorder_host)
    "lean_local_hosted": _variant("lean", _S, True, QUADMANIP_RECORDER_HOST="controllers"),
    "lean_local_hosted_si": _variant("lean", _S, True, QUADMANIP_RECORDER_HOST="controllers",
                                     QUADMANIP_SWITCH_INTERVAL="0.0005"),
    # the recorder subscribing over DDS instead of reading the node processes' record taps (runner.recorder_tap)
    "lean_local_dds": _variant("lean", _S, True, QUADMANIP_RECORDER_TAP="0"),
    # the tap, with DDS serialising the message again instead of publishing the tap's bytes
    "lean_local_tapmsg": _variant("lean", _S, True, QUADMANIP_TAP_PUBLISH="message"),
    # the tap serialising with rclpy's serialize_message instead of the CDR writer (quadmanip_ros.cdr)
    "lean_local_rclpycdr": _variant("lean", _S, True, QUADMANIP_CDR="rclpy"),
    # the node processes' topics to each other over DDS instead of the loop links (quadmanip_ros.link)
    "lean_local_nolink": _variant("lean", _S, True, QUADMANIP_LINKS="0"),
    "lean_local_split": _variant("lean", _S, True, QUADMANIP_CPU_AFFINITY="split"),
    "lean_local_split_spin": _variant("lean", _S, True, QUADMANIP_CPU_AFFINITY="split", QUADMANIP_SPIN_US="1000"),
    # the plant and controller processes in SCHED_FIFO (quadmanip_bringup.runner.rt_priority; needs root)
    "lean_local_fifo": _variant("lean", _S, True, QUADMANIP_RT_PRIORITY="50"),
    "lean_local_nofifo": _variant("lean", _S, True, QUADMANIP_RT_PRIORITY="off"),
    "lean_local_split_fifo": _variant("lean", _S, True, QUADMANIP_CPU_AFFINITY="split", QUADMANIP_RT_PRIORITY="50"),
    # the plant and the controllers on one CPU, the recorder on the other (runner.cpu_plan; realtime:
    # one vCPU wake-up a tick instead of three, docs/performance.md "Session 22")
    "lean_local_together": _variant("lean", _S, True, QUADMANIP_CPU_AFFINITY="together"),
    # the input guards' numpy checks instead of their compiled kernel (quadmanip_model.compiled.guard_code)
    "lean_local_guardpy": _variant("lean", _S, True, QUADMANIP_GUARD_KERNEL="0"),
    # every publish handed to DDS, with or without a matched reader (quadmanip_ros.ddsgate off)
    "lean_local_nogate": _variant("lean", _S, True, QUADMANIP_DDS_GATE="0"),
    # the record tap writing each frame as it comes instead of one batch per loop turn (quadmanip_ros.tap)
    "lean_local_tapframe": _variant("lean", _S, True, QUADMANIP_TAP_BATCH="0"),
    # Python's cyclic GC as it comes, instead of freezing what start-up left (quadmanip_ros.gcstats)
    "lean_local_gcdefault": _variant("lean", _S, True, QUADMANIP_GC="default"),
}
BASELINE = "baseline"
DEFAULT_VARIANTS = ("baseline", "events", "lean_sync", "lean_local", "lean_local_nospin", "lean_local_fifo",
                    "lean_local_nolink", "lean_local_dds")
REALTIME_VARIANTS = ("baseline", "lean_local", "lean_local_due300", "lean_local_nofifo", "lean_local_nolink", "lean_local_dds")
SOAK_VARIANT = "lean_local"
# loop hops: (name, from topic, to topic, tick offset of 'to' relative to 'from')
HOPS = (("impedance: measurement -> joint_accel_cmd", "/quadmanip/sim/measurement",
         "/quadmanip/control/joint_accel_cmd", 0),
        ("dob: joint_accel_cmd -> actuator_cmd", "/quadmanip/control/joint_accel_cmd",
         "/quadmanip/control/actuator_cmd", 0),
        ("ftrls: dob -> estimation/environment", "/quadmanip/control/dob", "/quadmanip/estimation/environment", 0),
        ("reference: measurement k -> reference k+1", "/quadmanip/sim/measurement", "/quadmanip/reference", 1),
        ("plant: actuator_cmd k -> measurement k+1", "/quadmanip/control/actuator_cmd",
         "/quadmanip/sim/measurement", 1),
        ("sensor to actuator: measurement -> actuator_cmd", "/quadmanip/sim/measurement",
         "/quadmanip/control/actuator_cmd", 0))


def _qstats(values) -> dict[str, float]:
    if not len(values):
        return {"n": 0}
    import numpy as np
    v = np.asarray(values, dtype=float)
    return {"n": int(v.size), "p50": float(np.percentile(v, 50)), "p90": float(np.percentile(v, 90)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max()), "mean": float(v.mean())}


def _log_lines(logdir: pathlib.Path, prefix: str) -> list[tuple[str, Any]]:
    """(process log name, JSON payload) of every ``PREFIX {json}`` line of the run's logs."""
    out = []
    for log in sorted(logdir.glob("*.log")):
        for line in log.read_text(errors="replace").splitlines():
            if line.startswith(prefix + " "):
                try:
                    out.append((log.stem, json.loads(line.split(" ", 1)[1])))
                except ValueError:
                    pass
    return out


def _plant_loop_window(logdir: pathlib.Path) -> tuple[float | None, float | None]:
    """Wall time (rclpy log stamps) of 'graph ready' and 'scenario complete' in the plant's log."""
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
        return t_start, t_end
    return None, None


def _plant_loop_wall(logdir: pathlib.Path) -> float | None:
    t0, t1 = _plant_loop_window(logdir)
    return t1 - t0 if t0 is not None and t1 is not None else None


def missing_ranges(present, ticks: int, limit: int = 20) -> list[list[int]]:
    """The ticks of 0 .. ticks-1 not in ``present`` as inclusive ranges [first, last], the first ``limit``."""
    out: list[list[int]] = []
    expect = 0
    for k in sorted(k for k in present if 0 <= k < ticks):
        if k > expect:
            out.append([expect, k - 1])
            if len(out) >= limit:
                return out
        expect = k + 1
    if expect < ticks:
        out.append([expect, ticks - 1])
    return out[:limit]


def bag_hops(bag: pathlib.Path, dt_ns: int, realtime: bool, ticks: int | None = None) -> dict[str, Any]:
    """Per-hop latency [µs] from the bag: each message's tick from its header stamp (k dt: every loop
    message starts with a std_msgs/Header or a builtin Time, read from the CDR bytes at offset 4), its
    DDS source timestamp (the publisher's wall clock at publish) and, in realtime (log time = the
    recorder's wall clock), the recorder's receive time. A hop = publish of 'to' tick k (+offset) -
    publish of 'from' tick k: transport + take + compute of the next stage."""
    import struct

    from mcap.reader import make_reader

    from .bagfile import BagReader

    pub: dict[str, dict[int, int]] = {}
    recv: dict[str, list[int]] = {}
    unpack = struct.Struct("<iI").unpack_from
    for path in BagReader(bag).paths:
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
                topic = channel.topic
                if topic == "/diagnostics":
                    continue
                sec, nsec = unpack(message.data, 4)
                k = (sec * 1_000_000_000 + nsec) // dt_ns
                pub.setdefault(topic, {})[k] = message.publish_time
                if realtime:
                    recv.setdefault(topic, []).append((message.log_time - message.publish_time) / 1e3)
    hops = {}
    for name, a, b, off in HOPS:
        pa, pb = pub.get(a, {}), pub.get(b, {})
        hops[name] = _qstats([(pb[k + off] - t) / 1e3 for k, t in pa.items() if k + off in pb])
    out: dict[str, Any] = {"hops_us": hops}
    if ticks is not None:   # distinct ticks of the run (0 .. ticks-1) in the bag, per topic
        out["ticks_in_bag"] = {t: sum(1 for k in v if 0 <= k < ticks) for t, v in pub.items()}
        # where the plant's topics (one message every tick, either clock) have holes: at the start, the
        # end or in the run tell apart discovery, the final drain and a lag (issue 10)
        from .runner import plant_published
        out["plant_ticks_missing"] = {t.full(): missing_ranges(pub.get(t.full(), {}), ticks)
                                      for t in plant_published("realtime" if realtime else "lockstep")}
    if realtime:
        out["recorder_receive_us"] = {t: _qstats(v) for t, v in recv.items()}
    return out


def ros_run(scenario, deploy: str, workdir: pathlib.Path, record: bool = True, variant: str = BASELINE,
            clock: str = "lockstep", sample_s: float = 0.5, hops: bool = True,
            rss_warmup_s: float = 0.0, recorder_nice: int | None = None) -> dict[str, Any]:
    """One ROS-graph run (``runner.run_ros``) with the environment of ``variant`` for every process."""
    from .runner import PlantFault, RunError, run_ros

    env = VARIANTS[variant]
    out = workdir / f"ros-{clock}-{deploy}-{variant}-{'rec' if record else 'norec'}"
    base = {"variant": variant, "executor": env["QUADMANIP_EXECUTOR"],
            "publication_mode": env["RMW_FASTRTPS_PUBLICATION_MODE"],
            "local_delivery": env.get("QUADMANIP_LOCAL_DELIVERY") == "1", "clock": clock, "record": record,
            "deploy": deploy, "recorder_nice": None if recorder_nice is None else recorder_nice}
    t0 = time.monotonic()
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    if base["recorder_nice"] is None:
        from .runner import default_recorder_nice
        base["recorder_nice"] = default_recorder_nice(clock)
    sampler = ProcSampler(sample_s)
    plant_fault = None
    try:
        with sampler:
            try:
                res = run_ros(scenario, out, deploy=deploy, record=record, clock=clock, recorder_nice=recorder_nice)
            except PlantFault as exc:   # a failed flight with a complete bag: still measured (memory, loss)
                res, plant_fault = exc.result, str(exc).split("; bag kept in")[0]
    except (RunError, OSError, ValueError) as exc:
        msg = str(exc).strip().splitlines()
        failed = {**base, "available": False, "error": (msg[0] if msg else type(exc).__name__)[:300],
                  "error_tail": "\n".join(msg[-8:])[-2000:], "wall_s": time.monotonic() - t0}
        rt = [v for _, v in _log_lines(out / "logs", "REALTIME_STATS")] if (out / "logs").is_dir() else []
        t_start, t_end = _plant_loop_window(out / "logs") if (out / "logs").is_dir() else (None, None)
        if rt:   # a realtime run that faulted: its counters up to the fault
            _add_realtime(failed, rt[-1], sampler, t_start, t_end)
        failed["processes"] = sampler.summary(t_start, t_end, rss_warmup_s)
        failed["machine_window"] = sampler.machine(t_start, t_end)
        if record and (out / "metadata.yaml").is_file() and (out / "logs").is_dir():
            # the runner finalised the bag up to the failure (e.g. the plant's state diverged):
            # what was published up to then against what the bag holds
            failed["published"] = _published(out / "logs")
            _loss_and_hops(failed, out, scenario, clock, hops=False)
            summaries = [v for _, v in _log_lines(out / "logs", "RECORDER_SUMMARY")]
            if summaries:
                failed.update(_recorder_figures(summaries[-1]))
        keep = os.environ.get("QUADMANIP_BENCH_KEEP_FAILED")
        if keep and out.is_dir():
            # a failed run's bag and logs, for the analysis of why it failed (e.g. a divergence)
            dest = pathlib.Path(keep) / f"{out.name}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(out), str(dest))
            failed["kept"] = str(dest)
        shutil.rmtree(out, ignore_errors=True)
        return failed
    finally:
        restore_environ(saved)
    logs = out / "logs"
    t_start, t_end = _plant_loop_window(logs)
    loop = t_end - t_start if t_start is not None and t_end is not None else None
    d = {**base, "available": True, "plant_fault": plant_fault, "sim_s": scenario.duration, "wall_s": res["wall_s"],
         "real_time_factor": scenario.duration / res["wall_s"], "loop_wall_s": loop,
         "loop_real_time_factor": (scenario.duration / loop) if loop else None,
         "processes": sampler.summary(t_start, t_end, rss_warmup_s),
         "machine_window": sampler.machine(t_start, t_end)}
    published = d["published"] = _published(logs)
    stats = {}
    for _, st in _log_lines(logs, "EXECUTOR_STATS"):
        stats.update(st)
    if stats:
        ticks = max(scenario.ticks, 1)
        d["executor_stats"] = {n: {"callback_us_per_tick": v["callback_us"] / ticks,
                                   "take_us_per_tick": v["take_us"] / ticks,
                                   "takes_per_tick": v["takes"] / ticks} for n, v in stats.items()}
    rt = [v for _, v in _log_lines(logs, "REALTIME_STATS")]
    if rt:
        _add_realtime(d, rt[-1], sampler, t_start, t_end)
    # each node process's GC policy and the collections of its loop (quadmanip_ros.gcstats)
    loops = dict(_log_lines(logs, "GC"))
    d["gc"] = {name: {**policy, "loop": loops.get(name)} for name, policy in _log_lines(logs, "GC_POLICY")}
    d["spin"] = dict(_log_lines(logs, "SPIN")) or None
    rec = res.get("recorder") or {}
    if rec:
        ticks = scenario.ticks
        received = rec.get("received") or {}
        written = rec.get("written") or {}
        d["recorder_received"] = received
        d.update(_recorder_figures(rec))
        d["recorder_missing"] = {t: ticks - n for t, n in received.items() if t != "/diagnostics" and n < ticks}
        d["published_minus_written"] = {t: published.get(t, 0) - int(written.get(t, 0)) for t in written
                                        if t != "/diagnostics"}
        _loss_and_hops(d, out, scenario, clock, hops)
    shutil.rmtree(out, ignore_errors=True)
    return d


def _add_realtime(d: dict[str, Any], stats: dict[str, Any], sampler: ProcSampler, t0, t1) -> None:
    """The plant's ``REALTIME_STATS`` into the run record ``d`` (``realtime``), its per-window counters
    (``bins``, not kept) set beside the machine's steal over the loop [t0, t1] (``steal_timeline``)."""
    stats = dict(stats)
    bins = stats.pop("bins", None)
    d["realtime"] = stats
    if bins:
        d["steal_timeline"] = stealtime.timeline(bins, sampler.machine_samples, t0, t1)


def _recorder_figures(summary: dict[str, Any]) -> dict[str, Any]:
    """From the recorder's summary: what DDS told it it will never have (``message_lost`` events) and
    its allocator early in the run and at the stop (issue 10: what the recorder's growth is), and how
    often its loop woke to take messages."""
    out: dict[str, Any] = {"recorder_dds_lost": summary.get("dds_lost"), "recorder_wakeups": summary.get("wakeups")}
    if summary.get("malloc"):
        out["recorder_malloc"] = summary["malloc"]
    return out


def _published(logs: pathlib.Path) -> dict[str, int]:
    """Messages published per topic, summed over the PUBLISHED lines of every node process."""
    published: dict[str, int] = {}
    for _, counts in _log_lines(logs, "PUBLISHED"):
        for t, n in counts.items():
            published[t] = published.get(t, 0) + int(n)
    return published


def _loss_and_hops(d: dict[str, Any], bag: pathlib.Path, scenario, clock: str, hops: bool) -> None:
    """``recorder_lost`` per topic (and its total) from the bag and ``d["published"]``; the per-hop
    latencies too if ``hops``. lost = messages of the run's ticks that were published but are not in
    the bag (a node may publish after the scenario's end, e.g. a watchdog's failsafe output: not a
    loss)."""
    ticks = scenario.ticks
    published = d.get("published") or {}
    try:
        h = bag_hops(bag, int(round(1e9 / scenario.params.sensors.rate)), clock == "realtime", ticks)
    except Exception as exc:  # a bench figure, never a failure of the run
        d["hops_error"] = f"{type(exc).__name__}: {exc}"
        return
    from .runner import recorded as recorded_topics
    inbag = h.pop("ticks_in_bag")
    d["recorder_missing_ticks"] = {t: r for t, r in h.pop("plant_ticks_missing").items() if r}
    recorded = {t.full() for t in recorded_topics(clock)} - {"/diagnostics"}   # a topic absent from the bag counts too
    d["recorder_lost"] = {t: min(published.get(t, 0), ticks) - inbag.get(t, 0) for t in sorted(recorded)}
    d["recorder_lost_total"] = int(sum(d["recorder_lost"].values()))
    if hops:
        d.update(h)


# ---------------------------------------------------------------------------------------- the bench
def run_bench(quick: bool = False, deploys=DEPLOY_ORDER, engine_duration: float | None = None,
              ros_duration: float | None = None, scenario_name: str = "paper", log=print,
              variants=DEFAULT_VARIANTS, realtime_variants=REALTIME_VARIANTS,
              realtime_duration: float | None = None, soak_duration: float | None = None,
              engine: bool = True, realtime_no_record: bool = True, soak_clock: str = "realtime",
              repeat: int = 1) -> dict[str, Any]:
    """``repeat``: lockstep runs per case (deployment, recorder, variant), interleaved; each case's
    record is then its median run, with every run's loop factor in ``repeats``."""
    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    engine_duration = engine_duration or (3.0 if quick else 30.0)
    ros_duration = ros_duration or (2.0 if quick else 10.0)
    realtime_duration = realtime_duration or (5.0 if quick else 60.0)
    sc_engine = load(scenario_name, [f"duration={engine_duration}"])
    sc_ros = load(scenario_name, [f"duration={ros_duration}"])
    result: dict[str, Any] = {
        "schema": SCHEMA, "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "quick": quick, "git": git_commit(), "machine": machine_info(),
        "scenario": {"name": sc_engine.name, "seed": sc_engine.seed, "engine_duration_s": engine_duration,
                     "ros_duration_s": ros_duration, "lockstep_repeat": repeat,
                     "realtime_duration_s": realtime_duration,
                     "soak_duration_s": soak_duration, "soak_clock": soak_clock if soak_duration else None},
        "variants": {v: VARIANTS[v] for v in dict.fromkeys((*variants, *realtime_variants))}}
    work = pathlib.Path(tempfile.mkdtemp(prefix="quadmanip-bench-"))
    try:
        if engine:
            log(f"bench: engine, no recording ({engine_duration:g} s sim)")
            result["engine"] = {"no_record": engine_rtf(sc_engine, False, work)}
            log(f"bench: engine, no recording, per tick (no fused block) ({engine_duration:g} s sim)")
            result["engine"]["no_record_per_tick"] = engine_rtf(sc_engine, False, work, fused=False)
            log(f"bench: engine, no recording, no compiled kernels ({engine_duration:g} s sim)")
            result["engine"]["no_record_uncompiled"] = _with_env(
                "QUADMANIP_COMPILED", "0", lambda: engine_rtf(sc_engine, False, work))
            log(f"bench: engine, recording ({engine_duration:g} s sim)")
            result["engine"]["record"] = engine_rtf(sc_engine, True, work)
            log(f"bench: engine, recording, rclpy's serialize_message ({engine_duration:g} s sim)")
            result["engine"]["record_rclpy_cdr"] = _with_env(
                "QUADMANIP_CDR", "rclpy", lambda: engine_rtf(sc_engine, True, work))
            log("bench: per-core timings (recording engine run with timers)")
            result["cores_us"] = core_timings(sc_engine, work)
        lock: dict[str, dict] = {v: {} for v in variants}
        for d in deploys:
            for record in (True, False):
                runs: dict[str, list] = {v: [] for v in variants}
                for rep in range(repeat):
                    for v in variants:   # interleaved: the variants of one case follow each other
                        log(f"bench: lockstep {d}, recorder {'on' if record else 'off'}, {v} "
                            f"({ros_duration:g} s sim)" + (f", run {rep + 1} of {repeat}" if repeat > 1 else ""))
                        runs[v].append(ros_run(sc_ros, d, work, record, v))
                for v in variants:
                    lock[v].setdefault(d, {})["record" if record else "no_record"] = median_run(runs[v])
        if deploys:
            result["lockstep"] = lock
        if realtime_variants:
            sc_rt = load(scenario_name, [f"duration={realtime_duration}"])
            probe_s = 1.0 if quick else 3.0
            log(f"bench: wake-up probe ({probe_s:g} s each: sleep, lead, spin)")
            result["machine"]["wake"] = wakeprobe.probe(probe_s)
            result["realtime"] = {}
            for v in realtime_variants:
                log(f"bench: realtime aircraft, recorder on, {v} ({realtime_duration:g} s)")
                result["realtime"][v] = ros_run(sc_rt, "aircraft", work, True, v, clock="realtime")
            if realtime_no_record:
                result["realtime_no_record"] = {}
                for v in realtime_variants:
                    log(f"bench: realtime aircraft, recorder off, {v} ({realtime_duration:g} s)")
                    result["realtime_no_record"][v] = ros_run(sc_rt, "aircraft", work, False, v, clock="realtime")
            log(f"bench: wake-up probe again, after the realtime runs ({probe_s:g} s each)")
            result["machine"]["wake_after"] = wakeprobe.probe(probe_s)     # the floor moves: bracket the runs
        if soak_duration:
            sc_soak = load(scenario_name, [f"duration={soak_duration}"])
            log(f"bench: soak, {soak_clock} aircraft, recorder on, {SOAK_VARIANT} ({soak_duration:g} s sim)")
            result["soak"] = ros_run(sc_soak, "aircraft", work, True, SOAK_VARIANT, clock=soak_clock,
                                     sample_s=5.0, hops=False, rss_warmup_s=min(60.0, soak_duration / 10))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result["machine"]["loadavg_end"] = list(os.getloadavg())
    result["targets"] = targets(result)
    return result


def median_run(runs: list[dict]) -> dict:
    """The run record of the median loop factor among ``runs`` (the lower of the two middle ones
    for an even count; failed runs rank below every other), with ``repeats``: each run's factor in
    order (None: failed). One run is returned as it is."""
    if len(runs) == 1:
        return runs[0]
    ranked = sorted(runs, key=lambda r: (_lock_rtf(r) is not None, _lock_rtf(r) or 0.0))
    out = dict(ranked[(len(ranked) - 1) // 2])
    out["repeats"] = [_lock_rtf(r) for r in runs]
    out["repeats_machine"] = [r.get("machine_window") for r in runs]
    return out


def _lock_rtf(v: dict | None) -> float | None:
    if not v or not v.get("available"):
        return None
    return v.get("loop_real_time_factor") or v.get("real_time_factor")


def targets(r: dict[str, Any]) -> dict[str, Any]:
    """Issue 9's targets against each variant measured in this run."""
    t: dict[str, Any] = {}
    if "engine" in r:
        t["engine"] = {"target": TARGETS["engine"], "measured": r["engine"]["no_record"]["real_time_factor"]}
    for variant, per in r.get("lockstep", {}).items():
        for d, cases in per.items():
            e = t.setdefault(d, {"target": TARGETS.get(d), "measured": {}})
            e["measured"][variant] = _lock_rtf(cases.get("record"))
    for v in t.values():
        m = v["measured"]
        vals = [x for x in (m.values() if isinstance(m, dict) else [m]) if x is not None]
        v["reached"] = bool(vals and v["target"] is not None and max(vals) >= v["target"])
    for variant, run in r.get("realtime", {}).items():   # recorder on: the target's case
        rt = run.get("realtime") or {}
        lat = rt.get("latency_us") or {}
        lost = run.get("recorder_lost_total")
        e = {"missed_fraction": rt.get("missed_fraction"), "latency_p99_us": lat.get("p99"), "lost": lost}
        e["reached"] = bool(run.get("available") and not run.get("plant_fault") and rt and rt["missed_fraction"] <= RT_TARGETS["missed_fraction"]
                            and lat.get("p99") is not None and lat["p99"] <= RT_TARGETS["latency_p99_us"]
                            and lost == 0)
        t.setdefault("realtime", {"target": RT_TARGETS, "measured": {}})["measured"][variant] = e
    if "soak" in r:
        s = r["soak"]
        growth = max((p["rss_growth_pct"] for p in (s.get("processes") or {}).values()), default=None)
        t["soak"] = {"target": {"rss_growth_pct": SOAK_TARGET_GROWTH_PCT, "lost": 0},
                     "measured": {"rss_growth_pct_max": growth, "lost": s.get("recorder_lost_total")}}
        t["soak"]["reached"] = bool(s.get("available") and growth is not None and growth <= SOAK_TARGET_GROWTH_PCT
                                    and s.get("recorder_lost_total") == 0)
        # memory and loss are the soak's targets; a tripped failsafe is the realtime loop's (issue 9)
        t["soak"]["plant_fault"] = s.get("plant_fault")
    return t


def _f(x, fmt="{:.2f}") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def _clip(text, n: int) -> str:
    """An error or fault for a table cell: its first line, cut at a word before ``n`` characters
    (with "..." when cut), pipes escaped so that the Markdown row stays one row."""
    lines = str(text or "").strip().splitlines()
    line = lines[0].strip() if lines else ""
    if len(line) > n:
        cut = line.rfind(" ", 0, n - 3)
        line = line[:cut if cut > 0 else n - 3].rstrip(" ,;:") + "..."
    return line.replace("|", "\\|")


def _proc_cells(run: dict) -> str:
    ps = run.get("processes") or {}
    return ", ".join(f"{n} {p['cpu_cores']:.2f}" for n, p in sorted(ps.items())) or "n/a"


def _machine_cell(m: dict | None) -> str:
    if not m:
        return "machine n/a"
    return (f"machine steal {m['steal_pct']:.1f} %, CPU pressure "
            f"{_f(m.get('cpu_pressure_pct'), '{:.0f}')} %")


def _realtime_md(r: dict[str, Any], key: str, label: str) -> list[str]:
    rts = r.get(key) or {}
    s = r["scenario"]
    lines: list[str] = []
    if rts:
        lines += [f"## ROS graph, realtime 1 kHz, `aircraft`, recorder {label} ({s['realtime_duration_s']:g} s)", "",
                  "Missed: ticks stepped before the command answering that tick's measurement had arrived. "
                  "Latency: measurement publish -> command received, at the plant (µs). Lost: published - "
                  "written to the bag, 1 kHz topics.", "",
                  "Steal: share of the machine's CPU time its hypervisor gave to others during the loop "
                  "(misses follow it: docs/performance.md, \"Session 19\").", "",
                  *([wakeprobe.describe(r["machine"]["wake"], "before the realtime runs")
                     + (" " + wakeprobe.describe(r["machine"]["wake_after"], "after them")
                        if r["machine"].get("wake_after") else "")
                     + " The spin case's tail is a floor under the misses that no scheduling inside this "
                     "guest can go under (docs/performance.md, \"Session 20\").", ""]
                    if key == "realtime" and (r.get("machine") or {}).get("wake") else []),
                  "| variant | ticks | missed | latency p50 | p99 | max | timer period p99 | plant µs/tick p50 "
                  "| lost | CPU (cores) | steal | target |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for v, run in rts.items():
            rt = run.get("realtime") or {}
            if not run.get("available") and not rt:
                lines.append(f"| `{v}` | failed: {_clip(run.get('error'), 100)} | | | | | | | | | | |")
                continue
            if not run.get("available"):   # the counters up to the fault
                rt = {**rt, "ticks": f"{rt.get('ticks')} (failed: {_clip(run.get('error'), 60)})"}
            elif run.get("plant_fault"):   # flew to the end, the bag complete, but the failsafe tripped
                rt = {**rt, "ticks": f"{rt.get('ticks')} (failed: {_clip(run['plant_fault'], 60)})"}
            lat, per, pc = rt.get("latency_us", {}), rt.get("period_us", {}), rt.get("plant_compute_us", {})
            lines.append(f"| `{v}` | {rt.get('ticks')} | {100 * rt.get('missed_fraction', float('nan')):.2f} % | "
                         f"{_f(lat.get('p50'), '{:.0f}')} | {_f(lat.get('p99'), '{:.0f}')} | "
                         f"{_f(lat.get('max'), '{:.0f}')} | {_f(per.get('p99'), '{:.0f}')} | "
                         f"{_f(pc.get('p50'), '{:.0f}')} | {run.get('recorder_lost_total')} | {_proc_cells(run)} | "
                         f"{_f((run.get('machine_window') or {}).get('steal_pct'), '{:.2f} %')} | "
                         f"<= {100 * RT_TARGETS['missed_fraction']:g} %, p99 <= {RT_TARGETS['latency_p99_us']:g}, 0 |")
        lines.append("")
        for v, run in rts.items():
            if run.get("hops_us"):
                lines.append(f"Hops, realtime `{v}` (µs p50 / p99): " + "; ".join(
                    f"{n} {_f(h.get('p50'), '{:.0f}')} / {_f(h.get('p99'), '{:.0f}')}"
                    for n, h in run["hops_us"].items()))
                rr = run.get("recorder_receive_us", {}).get("/quadmanip/sim/measurement")
                if rr:
                    lines.append(f"  recorder receive (measurement) {_f(rr.get('p50'), '{:.0f}')} / "
                                 f"{_f(rr.get('p99'), '{:.0f}')}")
        if any(run.get("hops_us") and run.get("local_delivery") and VARIANTS.get(v, {}).get("QUADMANIP_LOCAL_DEFER", "1") != "0"
               for v, run in rts.items()):
            lines.append("  " + DEFERRED_HOPS_NOTE)
        lines.append("")
        timelines = [(v, run["steal_timeline"]) for v, run in rts.items() if run.get("steal_timeline")]
        if timelines:
            lines += ["Missed ticks against the steal inside each run, per sampler window (`steal_timeline`; "
                      f"plot: `{REALTIME_PLOT}` beside this file; docs/performance.md, \"Session 22\"):", ""]
            lines += [f"- `{v}`: {stealtime.describe(tl)}" for v, tl in timelines]
            lines.append("")
    return lines


def markdown(r: dict[str, Any]) -> str:
    m = r["machine"]
    s = r["scenario"]
    lines = [f"# quadmanip bench{' (quick)' if r['quick'] else ''} -- {r['created_utc']}", "",
             f"Machine: {m['nproc']} cores ({m['cpu_model']}), load average {m['loadavg'][0]:.2f} at start, "
             f"{m['loadavg_end'][0]:.2f} at end; Python {m['python']}, numpy {m['numpy']}, pinocchio "
             f"{m['pinocchio']}, {m['rmw']}; commit {r.get('git')}. Scenario {s['name']!r} (seed {s['seed']}).",
             "", "Variants (environment of every node process): " + "; ".join(
                 f"`{v}` = {e['QUADMANIP_EXECUTOR']} executor, {e['RMW_FASTRTPS_PUBLICATION_MODE'].lower()} "
                 f"publication{', local delivery' if e.get('QUADMANIP_LOCAL_DELIVERY') == '1' else ''}"
                 + "".join(f", {k}={x}" for k, x in e.items() if k not in _VARIANT_BASE_KEYS)
                 for v, e in r.get("variants", {}).items()), ""]
    if "engine" in r:
        e = r["engine"]
        lines += ["## In-process engine (sim s / wall s)", "", "| what | sim s | wall s | real-time factor | target |",
                  "|---|---|---|---|---|",
                  f"| no recording | {e['no_record']['sim_s']:g} | {e['no_record']['wall_s']:.2f} | "
                  f"{e['no_record']['real_time_factor']:.2f}x | >= {TARGETS['engine']:g}x |",
                  *([f"| no recording, per tick (`fused=False`: the stages' Python methods around their kernels) | "
                     f"{e['no_record_per_tick']['sim_s']:g} | {e['no_record_per_tick']['wall_s']:.2f} | "
                     f"{e['no_record_per_tick']['real_time_factor']:.2f}x | |"]
                    if "no_record_per_tick" in e else []),
                  *([f"| no recording, no compiled kernels (`QUADMANIP_COMPILED=0`) | "
                     f"{e['no_record_uncompiled']['sim_s']:g} | {e['no_record_uncompiled']['wall_s']:.2f} | "
                     f"{e['no_record_uncompiled']['real_time_factor']:.2f}x | |"]
                    if "no_record_uncompiled" in e else []),
                  f"| recording | {e['record']['sim_s']:g} | {e['record']['wall_s']:.2f} | "
                  f"{e['record']['real_time_factor']:.2f}x | |",
                  *([f"| recording, rclpy's `serialize_message` instead of the CDR writer (`QUADMANIP_CDR=rclpy`) | "
                     f"{e['record_rclpy_cdr']['sim_s']:g} | {e['record_rclpy_cdr']['wall_s']:.2f} | "
                     f"{e['record_rclpy_cdr']['real_time_factor']:.2f}x | |"]
                    if "record_rclpy_cdr" in e else []), ""]
    lock = r.get("lockstep") or {}
    if lock:
        vs = list(lock)
        lines += [f"## ROS graph, lockstep ({s['ros_duration_s']:g} s sim): real-time factor of the tick loop", "",
                  "Ratio = variant / baseline, same run. CPU: cores used per process during the loop."
                  + (f" Each case: the median of {s['lockstep_repeat']} runs [min-max], interleaved with the other "
                     "variants' runs." if s.get("lockstep_repeat", 1) > 1 else ""), "",
                  "| deployment | recorder | " + " | ".join(f"`{v}`" for v in vs) + " | target |",
                  "|---|---|" + "---|" * len(vs) + "---|"]
        for d in DEPLOY_ORDER:
            for rec in ("record", "no_record"):
                cells = []
                base = _lock_rtf(lock.get(BASELINE, {}).get(d, {}).get(rec))
                if not any(d in lock[v] for v in vs):
                    continue
                for v in vs:
                    run = lock[v].get(d, {}).get(rec)
                    x = _lock_rtf(run)
                    if run is None:
                        cells.append("-")
                    elif x is None:
                        cells.append(f"failed: {_clip(run.get('error'), 60)}")
                    else:
                        ratio = f" ({x / base:.2f})" if base and v != BASELINE else ""
                        reps = [y for y in run.get("repeats") or () if y is not None]
                        spread = f" [{min(reps):.2f}-{max(reps):.2f}]" if len(reps) > 1 else ""
                        cells.append(f"{x:.2f}x{spread}{ratio}")
                tgt = f">= {TARGETS[d]:g}x" if rec == "record" else ""
                lines.append(f"| {d} | {'on' if rec == 'record' else 'off'} | " + " | ".join(cells) + f" | {tgt} |")
        lines += ["", "CPU per process (cores) during the loop, recorder on:", ""]
        for d in DEPLOY_ORDER:
            for v in vs:
                run = lock[v].get(d, {}).get("record")
                if run and run.get("available"):
                    lines.append(f"- {d}, `{v}`: {_proc_cells(run)}; {_machine_cell(run.get('machine_window'))}")
        reps = [(d, rec, v, lock[v][d][rec]) for d in DEPLOY_ORDER for rec in ("record", "no_record") for v in vs
                if len(lock[v].get(d, {}).get(rec, {}).get("repeats") or ()) > 1]
        if reps:
            lines += ["", "Each run of the repeated cases, in order (loop factor; the machine during its loop):", ""]
            for d, rec, v, run in reps:
                ms = run.get("repeats_machine") or [None] * len(run["repeats"])
                lines.append(f"- {d}, recorder {'on' if rec == 'record' else 'off'}, `{v}`: " + "; ".join(
                    f"{_f(x)}x ({_machine_cell(m).removeprefix('machine ')})" for x, m in zip(run["repeats"], ms)))
        lines.append("")
        hop_runs = [(v, lock[v].get("aircraft", {}).get("record")) for v in vs]
        hop_runs = [(v, x) for v, x in hop_runs if x and x.get("hops_us")]
        if hop_runs:
            lines += ["Per-hop latency, lockstep `aircraft`, recorder on (µs, p50 / p99; publish to publish, from "
                      "the DDS source timestamps in the bag):", "",
                      "| hop | " + " | ".join(f"`{v}`" for v, _ in hop_runs) + " |", "|---|" + "---|" * len(hop_runs)]
            for name, *_ in HOPS:
                lines.append(f"| {name} | " + " | ".join(
                    f"{_f(x['hops_us'][name].get('p50'), '{:.0f}')} / {_f(x['hops_us'][name].get('p99'), '{:.0f}')}"
                    for _, x in hop_runs) + " |")
            if any(VARIANTS.get(v, {}).get("QUADMANIP_LOCAL_DELIVERY") == "1"
                   and VARIANTS.get(v, {}).get("QUADMANIP_LOCAL_DEFER", "1") != "0" for v, _ in hop_runs):
                lines += ["", DEFERRED_HOPS_NOTE]
            lines.append("")
        ex = [(d, v, lock[v][d]["record"]) for d in DEPLOY_ORDER for v in vs
              if lock[v].get(d, {}).get("record", {}).get("executor_stats")]
        if ex:
            lines += ["Per node, lean executor, recorder on (µs per tick: callback = compute + publish; take = "
                      "DDS take + deserialise):", "", "| deployment | variant | node | callback | take | takes/tick |",
                      "|---|---|---|---|---|---|"]
            for d, v, run in ex:
                for n, st in sorted(run["executor_stats"].items()):
                    lines.append(f"| {d} | `{v}` | {n} | {st['callback_us_per_tick']:.0f} | "
                                 f"{st['take_us_per_tick']:.0f} | {st['takes_per_tick']:.1f} |")
            lines.append("")
    for rkey, rlabel in (("realtime", "on"), ("realtime_no_record", "off")):
        lines += _realtime_md(r, rkey, rlabel)
    if "soak" in r:
        sk = r["soak"]
        lines += [f"## Soak: {s.get('soak_clock') or 'realtime'} `aircraft`, recorder on, `{SOAK_VARIANT}` "
                  f"({s['soak_duration_s']:g} s sim, loop wall {_f(sk.get('loop_wall_s'), '{:.0f}')} s)", ""]
        if not sk.get("available"):
            rt = sk.get("realtime") or {}
            lines += [f"failed: {sk.get('error')}" + (f" (at tick {rt.get('ticks')}; the figures below are up to "
                                                      "there)" if rt else ""), ""]
        if sk.get("available") or sk.get("processes"):
            rt = sk.get("realtime") or {}
            if sk.get("plant_fault"):
                lines += [f"The flight failed, the bag is complete: {sk['plant_fault']}.", ""]
            if rt:
                lines += [f"Missed {100 * rt.get('missed_fraction', float('nan')):.2f} %, latency p99 "
                          f"{_f(rt.get('latency_us', {}).get('p99'), '{:.0f}')} µs."]
            lines += [f"Lost (published - written, 1 kHz topics): {sk.get('recorder_lost_total')}.",
                      "", "| process | RSS kB after warm-up | end | max | growth | CPU (cores) |", "|---|---|---|---|---|---|"]
            for n, p in sorted((sk.get("processes") or {}).items()):
                lines.append(f"| {n} | {p['rss_kb_start']} | {p['rss_kb_end']} | {p['rss_kb_max']} | "
                             f"{p['rss_growth_pct']:.1f} % | {p['cpu_cores']:.2f} |")
        lines.append("")
    if "cores_us" in r:
        c = r["cores_us"]
        lines += [f"## Per-core compute per tick, in-process engine (µs; ticks {c['from_tick']}..{c['ticks'] - 1}, "
                  "FTRLS updating)", "", "| core | median | p90 | mean |", "|---|---|---|---|"]
        for k in ("plant_step", "impedance", "dob", "estimator", "msg_fill_serialise", "msg_fill", "msg_serialise",
                  "plant_measure", "plant_truth", "bag_write", "tick_total"):
            v = c["cores"][k]
            lines.append(f"| {k} | {v['median']:.1f} | {v['p90']:.1f} | {v['mean']:.1f} |")
        lines += ["", f"Yardstick: one bare Pinocchio ABA call {c['aba_us']:.2f} µs (same run).", ""]
    missing = {f"{d} ({v})": cases["record"].get("recorder_missing") for v, per in lock.items()
               for d, cases in per.items() if cases.get("record", {}).get("recorder_missing")}
    if missing:
        lines += ["Recorder: messages missing from the bag (one per tick expected):", ""]
        for d, mm in missing.items():
            lines.append(f"- `{d}`: " + ", ".join(f"{t} -{n}" for t, n in mm.items()))
        lines.append("")
    return "\n".join(lines)


#: the realtime runs' missed ticks against the steal, written beside latest.md when there are any
REALTIME_PLOT = "latest-realtime.png"


def write_results(r: dict[str, Any], directory: pathlib.Path = RESULTS_DIR) -> tuple[pathlib.Path, pathlib.Path]:
    directory.mkdir(parents=True, exist_ok=True)
    j, md = directory / "latest.json", directory / "latest.md"
    j.write_text(json.dumps(r, indent=2, allow_nan=True) + "\n")
    md.write_text(markdown(r))
    runs = {f"{v}, recorder {label}": run.get("steal_timeline")
            for key, label in (("realtime", "on"), ("realtime_no_record", "off"))
            for v, run in (r.get(key) or {}).items()}
    png = directory / REALTIME_PLOT
    if not stealtime.plot(runs, png) and png.exists():
        png.unlink()                # an older bench's plot would not be this one's
    return j, md


# ---------------------------------------------------------------------------------------- CLI
def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmark: engine and ROS-graph real-time factors, realtime latency, soak",
                       description="Measure, side by side in one run, the in-process engine, the ROS graph in "
                                   "lockstep (every deployment, recorder on and off, each executor variant) and "
                                   "in realtime at 1 kHz (aircraft, recorder on) on the paper scenario; write "
                                   "bench/results/latest.json and latest.md (keys: docs/performance.md).")
    p.add_argument("--quick", action="store_true",
                   help="short durations (3 s engine, 2 s lockstep, 5 s realtime; ~8 min)")
    p.add_argument("--deploy", action="append", choices=DEPLOY_ORDER,
                   help="lockstep deployments to measure (repeatable; default all)")
    p.add_argument("--variant", action="append", choices=tuple(VARIANTS),
                   help=f"lockstep variants (repeatable; default {', '.join(DEFAULT_VARIANTS)})")
    p.add_argument("--realtime-variant", action="append", choices=tuple(VARIANTS),
                   help=f"realtime variants (repeatable; default {', '.join(REALTIME_VARIANTS)})")
    p.add_argument("--no-ros", action="store_true", help="skip the ROS graph (lockstep and realtime)")
    p.add_argument("--no-lockstep", action="store_true", help="skip the lockstep ROS runs")
    p.add_argument("--no-realtime", action="store_true", help="skip the realtime ROS runs")
    p.add_argument("--no-engine", action="store_true", help="skip the in-process engine and per-core timings")
    p.add_argument("--engine-duration", type=float, help="sim seconds of the engine runs (default 30, quick 3)")
    p.add_argument("--ros-duration", type=float, help="sim seconds of the lockstep runs (default 10, quick 2)")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="lockstep runs per case, interleaved; the table shows the median [min-max] (default 1)")
    p.add_argument("--realtime-duration", type=float, help="seconds of the realtime runs (default 60, quick 5)")
    p.add_argument("--soak", nargs="?", type=float, const=600.0, default=None, metavar="SECONDS",
                   help=f"also a soak run: realtime aircraft with the recorder, {SOAK_VARIANT}, RSS of every "
                        "process sampled every 5 s (default 600 s)")
    p.add_argument("--soak-clock", choices=("realtime", "lockstep"), default="realtime",
                   help="clock of the soak run (lockstep: the same code paths for a memory check when the "
                        "realtime loop cannot keep up; the duration is then sim seconds)")
    p.add_argument("--out", type=pathlib.Path, default=RESULTS_DIR, help="results directory")
    p.set_defaults(func=main)


def main(args) -> int:
    if args.repeat < 1:
        print(f"quadmanip bench: --repeat {args.repeat}: must be at least 1", file=sys.stderr)
        return 2
    deploys = () if args.no_ros or args.no_lockstep else tuple(args.deploy or DEPLOY_ORDER)
    rt = () if args.no_ros or args.no_realtime else tuple(args.realtime_variant or REALTIME_VARIANTS)
    try:
        r = run_bench(args.quick, deploys, args.engine_duration, args.ros_duration,
                      log=lambda s: print(s, file=sys.stderr, flush=True),
                      variants=tuple(args.variant or DEFAULT_VARIANTS), realtime_variants=rt,
                      realtime_duration=args.realtime_duration, soak_duration=args.soak,
                      engine=not args.no_engine, soak_clock=args.soak_clock, repeat=args.repeat)
    except ScenarioError as exc:
        print(f"quadmanip bench: {exc}", file=sys.stderr)
        return 2
    j, md = write_results(r, args.out)
    print(markdown(r))
    print(f"quadmanip bench: wrote {j} and {md}", file=sys.stderr)
    return 0
