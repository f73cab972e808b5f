"""The report of a recorded run: metrics beside the paper's numbers, and the paper's figures.

``write_report(BAG)`` writes ``BAG/report/metrics.json``, ``summary.md`` and PNG figures (definitions:
docs/report.md). With ground truth in the bag (a simulated run) the contact-wrench estimate is checked
against the paper's bounds ("Estimation of the End-effector Contact Force"): after the first 3 s,
max |F_e_hat - F_e| <= 0.03 N in x and y, 0.005 N in z, 0.0015 N m in psi and 0.007 N m in theta and
phi; tracking is evaluated on the true chi_e before and after the uncertainty step (15 s, "Impedance
Control"). Without ground truth (a real flight) the report is estimate-only: the estimates themselves,
and tracking of chi_e computed from the measured q by forward kinematics.

Time in the report is t_k = k dt from the loop tick (0 at tick 0), the same axis for every topic.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from . import bagdata as bd
from .bagdata import BagError, RunData, TopicData

AXES = ("x", "y", "z", "psi", "theta", "phi")
POSE_UNITS = ("m", "m", "m", "rad", "rad", "rad")
WRENCH_UNITS = ("N", "N", "N", "N m", "N m", "N m")
# the paper's largest contact-wrench estimation errors after the first 3 s
PAPER_WRENCH_BOUNDS = {"x": 0.03, "y": 0.03, "z": 0.005, "psi": 0.0015, "theta": 0.007, "phi": 0.007}
PAPER_TRACKING = {"x": "no effect of the step", "y": "no effect of the step", "z": "no effect of the step",
                  "psi": "no effect of the step", "theta": "affected, recovers quickly",
                  "phi": "affected, recovers quickly"}
ESTIMATION_START_S = 3.0      # "This initial time is about 3 s"
PAPER_STEP_S = 15.0           # "a step disturbance is applied at 15 s"
RECOVERY_SMOOTHING_S = 0.05   # moving mean of |e| before comparing with the pre-step band
RECOVERY_HOLD_S = 1.0         # an excursion ending less than this before the end: not recovered
MARKER_PERIOD_S = 2.0         # orientation triads on the 3D path
REPORT_DIR = "report"
ANGLE_AXES = (3, 4, 5)


class ReportError(BagError):
    """A bag that cannot be reported on; the message says what is missing or wrong."""


# ------------------------------------------------------------------------------------- helpers


def _clean(value: Any) -> Any:
    """JSON-safe: numpy -> Python, non-finite floats -> None."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    return value


def _first_unique(tick: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ticks, index of their first occurrence), sorted by tick."""
    ticks, idx = np.unique(tick, return_index=True)
    return ticks, idx


def align(a: TopicData, b: TopicData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(common ticks, rows of a, rows of b): the two topics joined on the tick."""
    ta, ia = _first_unique(a.tick)
    tb, ib = _first_unique(b.tick)
    common, ja, jb = np.intersect1d(ta, tb, assume_unique=True, return_indices=True)
    return common, ia[ja], ib[jb]


def wrap_angles(e: np.ndarray) -> np.ndarray:
    """Pose differences with the three angle columns wrapped to [-pi, pi)."""
    out = np.array(e, dtype=float, copy=True)
    out[:, 3:6] = (out[:, 3:6] + np.pi) % (2 * np.pi) - np.pi
    return out


def tick_stats(td: TopicData, max_gaps: int = 10) -> dict[str, Any]:
    """Gaps in the tick sequence of one 1 kHz topic."""
    if len(td) == 0:
        return {"messages": 0}
    ticks = np.unique(td.tick)
    steps = np.diff(ticks)
    holes = np.nonzero(steps > 1)[0]
    return {
        "messages": len(td), "first": int(ticks[0]), "last": int(ticks[-1]),
        "span": int(ticks[-1] - ticks[0] + 1), "unique": int(ticks.size),
        "missing": int(ticks[-1] - ticks[0] + 1 - ticks.size),
        "duplicates": int(len(td) - ticks.size),
        "out_of_order": int(np.count_nonzero(np.diff(td.tick) < 0)),
        "tick_from_stamp": td.tick_from_stamp,
        "gaps": [[int(ticks[i] + 1), int(ticks[i + 1] - 1)] for i in holes[:max_gaps]],
    }


def moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Trailing mean over n samples (fewer at the start)."""
    n = max(1, int(n))
    c = np.cumsum(np.insert(np.asarray(x, float), 0, 0.0))
    k = np.arange(1, x.size + 1)
    lo = np.maximum(0, k - n)
    return (c[k] - c[lo]) / (k - lo)


def recovery(t: np.ndarray, abs_err: np.ndarray, step: float, pre_start: float, dt: float
             ) -> dict[str, Any]:
    """Recovery of one axis after the step (docs/report.md). s = trailing 50 ms mean of |e|; over the
    pre-step window [pre_start, step): band = 95th percentile of s, ceiling = max of s. If s never
    exceeds the ceiling after the step: no excursion, recovery 0. Else recovery = time from the step
    to the first sample below the band after the last post-step sample above the ceiling; not
    recovered (None) if there is none, or if the last excursion ends less than 1 s before the run."""
    s = moving_mean(abs_err, round(RECOVERY_SMOOTHING_S / dt))
    pre = (t >= pre_start) & (t < step)
    post = np.nonzero(t >= step)[0]
    if not pre.any() or post.size == 0:
        return {"band": None, "ceiling": None, "peak": None, "peak_time_s": None, "recovery_s": None,
                "status": "not evaluated (run does not cover both sides of the step)"}
    band, ceiling = float(np.percentile(s[pre], 95)), float(np.max(s[pre]))
    ipk = int(post[np.argmax(s[post])])
    out: dict[str, Any] = {"band": band, "ceiling": ceiling, "peak": float(s[ipk]),
                           "peak_time_s": float(t[ipk])}
    above = post[s[post] > ceiling]
    if above.size == 0:
        return out | {"recovery_s": 0.0, "status": "no excursion beyond the pre-step range"}
    last = int(above[-1])
    below = np.nonzero(s[last:] < band)[0]
    if below.size == 0 or t[-1] - t[last] < RECOVERY_HOLD_S:
        return out | {"recovery_s": None, "status": "not recovered"}
    t_back = float(t[last + int(below[0])])
    return out | {"recovery_s": t_back - step, "status": f"recovered after {t_back - step:.3f} s"}


# ----------------------------------------------------------------------------------- the data


@dataclass
class Series:
    """Everything the report plots and measures, on the tick axis t = k dt."""

    mode: str                          # "ground_truth" | "estimate_only"
    dt: float
    t_est: np.ndarray                  # ticks of the environment estimate
    f_hat: np.ndarray                  # (N, 6)
    eta: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    t_fe: np.ndarray | None            # estimate and truth joined
    f_err: np.ndarray | None
    f_true: np.ndarray | None
    truth_source: str | None
    t_pose: np.ndarray                 # pose and reference joined
    chi: np.ndarray
    chi_ref: np.ndarray
    pose_source: str
    step_s: float | None
    step_source: str
    params: Any                        # quadmanip_model Params (bag's params.yaml over the defaults)
    params_from_bag: bool


def _params(run: RunData) -> tuple[Any, bool, list[str]]:
    from quadmanip_model.params import (ParameterError, Params, default_params_path, flatten,
                                        load_param_tree, unflatten)
    flat = flatten(load_param_tree(default_params_path()))
    if run.params is None:
        return Params.from_tree(unflatten(flat)), False, []
    flat.update(flatten(run.params))
    try:
        return Params.from_tree(unflatten(flat)), True, []
    except ParameterError as exc:
        return (Params.from_tree(unflatten(flatten(load_param_tree(default_params_path())))), False,
                [f"params.yaml of the bag is not valid ({exc}); the default parameters are used"])


def _step(run: RunData) -> tuple[float | None, str]:
    if run.scenario is None:
        return PAPER_STEP_S, "assumed: the paper's 15 s (no scenario.yaml in the bag)"
    events = (run.scenario.get("plant") or {}).get("events") or []
    times = [float(e["time"]) for e in events if isinstance(e, dict) and e.get("kind") == "uncertainty"
             and isinstance(e.get("time"), (int, float))]
    if not times:
        return None, "none: the scenario schedules no uncertainty step"
    return min(times), "scenario.yaml (first uncertainty event)"


def _measured_pose(meas: TopicData, params: Any) -> np.ndarray:
    from quadmanip_model.kinematics import Kinematics
    kin = Kinematics(params.robot)
    q = meas["q"]
    return np.array([kin.end_effector(row) for row in q]) if len(q) else np.zeros((0, 6))


def series(run: RunData) -> tuple[Series, list[str]]:
    params, from_bag, notes = _params(run)
    dt = run.dt
    env = run[bd.ENVIRONMENT_ESTIMATE]
    _, ie = _first_unique(env.tick)
    t_est = env.tick[ie] * dt
    f_hat = env["contact_wrench"][ie]
    truth: TopicData | None = None
    truth_source = None
    if run.has(bd.GROUND_TRUTH):
        truth, truth_source = run[bd.GROUND_TRUTH], f"{bd.GROUND_TRUTH} contact_wrench"
        true_wrench = truth["contact_wrench"]
    elif run.has(bd.CONTACT_WRENCH_TRUE):
        truth, truth_source = run[bd.CONTACT_WRENCH_TRUE], bd.CONTACT_WRENCH_TRUE
        true_wrench = truth.wrench()
    t_fe = f_err = f_true = None
    if truth is not None:
        ticks, a, b = align(env, truth)
        t_fe, f_true = ticks * dt, true_wrench[b]
        f_err = np.abs(env["contact_wrench"][a] - f_true)
    ref = run[bd.REFERENCE]
    if run.has(bd.GROUND_TRUTH):
        gt = run[bd.GROUND_TRUTH]
        ticks, a, b = align(gt, ref)
        chi, pose_source = gt["chi_e"][a], "ground truth chi_e"
    else:
        meas = run[bd.MEASUREMENT]
        ticks, a, b = align(meas, ref)
        chi = _measured_pose(_subset(meas, a), params)
        pose_source = "measured q through forward kinematics (no ground truth)"
    step, step_source = _step(run)
    return Series(
        mode="ground_truth" if truth is not None else "estimate_only", dt=dt, t_est=t_est, f_hat=f_hat,
        eta=env["forgetting_factor"][ie], stiffness=env["stiffness"][ie], damping=env["damping"][ie],
        t_fe=t_fe, f_err=f_err, f_true=f_true, truth_source=truth_source, t_pose=ticks * dt, chi=chi,
        chi_ref=ref["chi"][b], pose_source=pose_source, step_s=step, step_source=step_source,
        params=params, params_from_bag=from_bag), notes


def _subset(td: TopicData, rows: np.ndarray) -> TopicData:
    return TopicData(td.name, td.type_name, td.tick[rows], td.t[rows], td.log_time_ns[rows],
                     {k: v[rows] for k, v in td.fields.items()}, td.tick_from_stamp, td.decoder)


# ------------------------------------------------------------------------------------- metrics


def wrench_metrics(s: Series) -> dict[str, Any]:
    out: dict[str, Any] = {"window": f"t >= {ESTIMATION_START_S} s", "window_start_s": ESTIMATION_START_S}
    if s.f_err is None or s.t_fe is None:
        after = s.t_est >= ESTIMATION_START_S
        out |= {"evaluated": False, "reason": "no ground truth in the bag (estimate-only report)",
                "estimate": {ax: {"unit": WRENCH_UNITS[i],
                                  "max_abs": float(np.max(np.abs(s.f_hat[after, i]))) if after.any() else None,
                                  "rms": float(np.sqrt(np.mean(s.f_hat[after, i] ** 2))) if after.any() else None,
                                  "final": float(s.f_hat[-1, i]) if len(s.f_hat) else None}
                             for i, ax in enumerate(AXES)}}
        return out
    after = s.t_fe >= ESTIMATION_START_S
    out |= {"evaluated": True, "truth": s.truth_source, "samples": int(np.count_nonzero(after))}
    if not after.any():
        return out | {"evaluated": False, "reason": f"the run ends before {ESTIMATION_START_S} s"}
    axes = {}
    for i, ax in enumerate(AXES):
        e = s.f_err[after, i]
        k = int(np.argmax(e))
        bound = PAPER_WRENCH_BOUNDS[ax]
        axes[ax] = {"unit": WRENCH_UNITS[i], "max_abs_error": float(e[k]),
                    "max_at_s": float(s.t_fe[after][k]), "rms_error": float(np.sqrt(np.mean(e ** 2))),
                    "paper_bound": bound, "pass": bool(e[k] <= bound)}
    out["axes"] = axes
    out["all_pass"] = all(a["pass"] for a in axes.values())
    out["failed_axes"] = [ax for ax, a in axes.items() if not a["pass"]]
    return out


def _err_stats(e: np.ndarray) -> dict[str, Any] | None:
    if e.size == 0:
        return None
    return {"rms": float(np.sqrt(np.mean(e ** 2))), "max_abs": float(np.max(np.abs(e))), "samples": int(e.size)}


def tracking_metrics(s: Series) -> dict[str, Any]:
    e = wrap_angles(s.chi - s.chi_ref) if len(s.chi) else np.zeros((0, 6))
    t = s.t_pose
    step = s.step_s
    pre_start = ESTIMATION_START_S if step is not None and step > ESTIMATION_START_S + 1.0 else 0.0
    out: dict[str, Any] = {"source": s.pose_source, "step_s": step, "step_source": s.step_source,
                           "band_window_s": [pre_start, step], "samples": int(t.size), "axes": {}}
    for i, ax in enumerate(AXES):
        ei = e[:, i]
        entry: dict[str, Any] = {"unit": POSE_UNITS[i], "paper": PAPER_TRACKING[ax],
                                 "whole_run": _err_stats(ei)}
        if step is not None:
            entry["before_step"] = _err_stats(ei[t < step])
            entry["after_step"] = _err_stats(ei[t >= step])
            entry["recovery"] = recovery(t, np.abs(ei), step, pre_start, s.dt)
        out["axes"][ax] = entry
    if step is not None:
        rec = [a["recovery"] for a in out["axes"].values()]
        evaluated = [r for r in rec if r["band"] is not None]
        out["all_recovered"] = all(r["recovery_s"] is not None for r in evaluated) if evaluated else None
        out["not_recovered_axes"] = [ax for ax, a in out["axes"].items()
                                     if a["recovery"]["band"] is not None and a["recovery"]["recovery_s"] is None]
    return out


def _truth_environment(s: Series, run: RunData) -> tuple[np.ndarray, np.ndarray] | None:
    """(N, 6) true S_c and D_c diagonals on t_est from params.yaml and scenario environment events."""
    if not s.params_from_bag:
        return None
    env = s.params.environment
    kind = str(getattr(env, "kind", "linear"))
    S = np.tile(np.asarray(env.stiffness, float) * (kind != "none"), (s.t_est.size, 1))
    D = np.tile(np.asarray(env.damping, float) * (kind != "none"), (s.t_est.size, 1))
    events = ((run.scenario or {}).get("plant") or {}).get("events") or []
    for ev in sorted((e for e in events if isinstance(e, dict) and e.get("kind") == "environment"),
                     key=lambda e: float(e.get("time", 0.0))):
        on = s.t_est >= float(ev.get("time", 0.0))
        if ev.get("model") == "none":
            S[on], D[on] = 0.0, 0.0
        if "stiffness" in ev:
            S[on] = np.asarray(ev["stiffness"], float)
        if "damping" in ev:
            D[on] = np.asarray(ev["damping"], float)
    return S, D


def environment_metrics(s: Series, truth: tuple[np.ndarray, np.ndarray] | None) -> dict[str, Any]:
    last = s.t_est >= (s.t_est[-1] - 1.0) if s.t_est.size else np.zeros(0, bool)
    out: dict[str, Any] = {
        "forgetting_factor": {"min": float(np.min(s.eta)), "max": float(np.max(s.eta)),
                              "final": float(s.eta[-1]),
                              "eta_min_param": float(s.params.estimation.min_forgetting_factor)},
        "final_window_s": 1.0,
        "stiffness_estimate_final": np.mean(s.stiffness[last], axis=0),
        "damping_estimate_final": np.mean(s.damping[last], axis=0),
        "truth": "params.yaml of the bag" if truth is not None else "unknown (no params.yaml in the bag)",
    }
    if truth is not None:
        out["stiffness_true_final"] = truth[0][-1]
        out["damping_true_final"] = truth[1][-1]
    return out


def actuator_metrics(run: RunData) -> dict[str, Any] | None:
    if not run.has(bd.ACTUATOR_CMD):
        return None
    status = run[bd.ACTUATOR_CMD]["status"].astype(np.int64)
    flags = {1: "holding_last_safe", 2: "failsafe_hold", 4: "damped_jacobian_inverse", 8: "estimate_stale",
             16: "measurement_stale", 32: "reference_stale"}
    return {name: int(np.count_nonzero(status & bit)) for bit, name in flags.items()}


def diagnostics_metrics(run: RunData) -> dict[str, Any] | None:
    if not run.has(bd.DIAGNOSTICS):
        return None
    worst: dict[str, dict[str, Any]] = {}
    names = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
    for msg in run[bd.DIAGNOSTICS].messages or []:
        for st in msg.status:
            level = st.level if isinstance(st.level, int) else int.from_bytes(bytes(st.level), "little")
            w = worst.setdefault(st.name, {"worst": 0, "last_message": ""})
            w["worst"] = max(w["worst"], level)
            w["last_message"] = st.message
    return {name: {"worst": names.get(w["worst"], str(w["worst"])), "last_message": w["last_message"]}
            for name, w in worst.items()}


def run_info(run: RunData) -> dict[str, Any]:
    meta = run.metadata
    info: dict[str, Any] = {
        "bag": str(run.directory), "ros_distro": meta.get("ros_distro"),
        "start_time_ns": meta.get("starting_time", {}).get("nanoseconds_since_epoch"),
        "duration_s": (meta.get("duration", {}).get("nanoseconds") or 0) / 1e9,
        "message_count": meta.get("message_count"), "custom_data": meta.get("custom_data") or {},
        "dt_s": run.dt, "files_beside_bag": [f for f in bd.RUN_FILES if (run.directory / f).is_file()],
    }
    if run.scenario is not None:
        info["scenario"] = {k: run.scenario.get(k) for k in ("name", "description", "duration", "seed", "source")
                            if k in run.scenario}
    if run.run is not None:
        info["run"] = run.run
    return info


# ------------------------------------------------------------------------------------- figures


def _figure(rows: int, cols: int, size: tuple[float, float], **kw: Any) -> tuple[Any, Any]:
    from matplotlib.figure import Figure
    fig = Figure(figsize=size, dpi=110, layout="constrained")
    return fig, fig.subplots(rows, cols, squeeze=False, **kw)


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path)
    return path


PLOT_POINTS = 2000   # buckets per line: each drawn as its min and max, so peaks survive decimation


def envelope(t: np.ndarray, y: np.ndarray, buckets: int = PLOT_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(t, y) reduced to the min and max of each of ``buckets`` equal runs (NaN-aware), in time order."""
    n = y.shape[0]
    per = n // buckets if buckets > 0 else 0
    if per < 3:
        return t, y
    m = per * buckets
    seg = y[:m].reshape(buckets, per)
    finite = np.isfinite(seg)
    lo = np.argmin(np.where(finite, seg, np.inf), axis=1)
    hi = np.argmax(np.where(finite, seg, -np.inf), axis=1)
    keep = finite.any(axis=1)
    base = np.arange(buckets) * per
    idx = np.sort(np.column_stack([lo + base, hi + base])[keep], axis=1).ravel()
    idx = np.concatenate([idx, np.arange(m, n)])
    return t[idx], y[idx]


def _line(ax: Any, t: np.ndarray, y: np.ndarray, **kw: Any) -> None:
    ax.plot(*envelope(t, y), **kw)


def _log_limits(ax: Any, values: np.ndarray, ref: float | None) -> None:
    """Log axis from the 0.5th percentile of the positive values (at most 4 decades below the top)
    to twice the largest of the values and ``ref``."""
    v = values[np.isfinite(values) & (values > 0)]
    if not v.size:
        return
    top = max(float(np.max(v)), ref or 0.0) * 2.0
    ax.set_ylim(max(float(np.percentile(v, 0.5)), top * 1e-4, (ref or 0.0) * 1e-3), top)


def _mark_step(ax: Any, step: float | None) -> None:
    if step is not None:
        ax.axvline(step, color="0.3", ls=":", lw=1.2, label=f"uncertainty step {step:g} s")


def plot_wrench_error(s: Series, m: Mapping[str, Any], path: Path) -> Path:
    fig, axs = _figure(3, 2, (11, 8.5), sharex=True)
    for i, ax_name in enumerate(AXES):
        ax = axs[i % 3, i // 3]
        e = np.where(s.f_err[:, i] > 0, s.f_err[:, i], np.nan)
        bound = PAPER_WRENCH_BOUNDS[ax_name]
        _line(ax, s.t_fe, e, lw=0.7, color="tab:blue", label="|F_e_hat - F_e|")
        ax.set_yscale("log")
        t_end = float(s.t_fe[-1]) if s.t_fe.size else ESTIMATION_START_S
        ax.hlines(bound, ESTIMATION_START_S, max(t_end, ESTIMATION_START_S), colors="tab:red",
                  linestyles="--", lw=1.3, label=f"paper bound {bound:g} {WRENCH_UNITS[i]} (t >= 3 s)")
        ax.axvspan(0, ESTIMATION_START_S, color="0.9", zorder=0, label="initial 3 s (not evaluated)")
        _log_limits(ax, e, bound)
        a = (m.get("axes") or {}).get(ax_name)
        verdict = (f"max after 3 s {a['max_abs_error']:.3g} {WRENCH_UNITS[i]} (paper {bound:g}): "
                   f"{'PASS' if a['pass'] else 'FAIL'}") if a else ""
        ax.set_title(f"{ax_name}   {verdict}", fontsize=10)
        ax.set_ylabel(f"|error| [{WRENCH_UNITS[i]}]")
        ax.grid(True, which="major", alpha=0.3)
        if i == 0:
            ax.legend(fontsize=7, loc="best")
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("Contact-wrench estimation error per axis (log scale)")
    return _save(fig, path)


def plot_wrench(s: Series, path: Path) -> Path:
    fig, axs = _figure(3, 2, (11, 8.5), sharex=True)
    for i, ax_name in enumerate(AXES):
        ax = axs[i % 3, i // 3]
        _line(ax, s.t_est, s.f_hat[:, i], lw=0.8, color="tab:blue", label="estimate F_e_hat")
        if s.f_true is not None and s.t_fe is not None:
            _line(ax, s.t_fe, s.f_true[:, i], lw=0.8, ls="--", color="k", label="truth F_e")
        ax.axvspan(0, ESTIMATION_START_S, color="0.9", zorder=0)
        ax.set_title(ax_name, fontsize=10)
        ax.set_ylabel(f"F_e [{WRENCH_UNITS[i]}]")
        ax.grid(True, alpha=0.3)
        if i == 0:
            ax.legend(fontsize=8)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("Contact generalized force F_e: estimate" + (" vs truth" if s.f_true is not None else
                                                                " (no ground truth in the bag)"))
    return _save(fig, path)


def plot_ee_response(s: Series, path: Path) -> Path:
    fig, axs = _figure(3, 2, (11, 8.5), sharex=True)
    letters = "abcdef"
    for i, ax_name in enumerate(AXES):
        ax = axs[i % 3, i // 3]
        _line(ax, s.t_pose, s.chi[:, i], lw=1.0, color="tab:blue", label="actual" if s.mode == "ground_truth"
                else "from measured q")
        _line(ax, s.t_pose, s.chi_ref[:, i], lw=1.0, ls="--", color="tab:orange", label="reference chi_e,r")
        _mark_step(ax, s.step_s)
        ax.set_title(f"{letters[i]}) {ax_name}_e", fontsize=10)
        ax.set_ylabel(f"{ax_name}_e [{POSE_UNITS[i]}]")
        ax.grid(True, alpha=0.3)
        if i == 0:
            ax.legend(fontsize=8)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"End-effector response ({s.pose_source}) and reference")
    return _save(fig, path)


def plot_tracking_error(s: Series, m: Mapping[str, Any], path: Path) -> Path:
    fig, axs = _figure(3, 2, (11, 8.5), sharex=True)
    e = np.abs(wrap_angles(s.chi - s.chi_ref))
    for i, ax_name in enumerate(AXES):
        ax = axs[i % 3, i // 3]
        rec = m["axes"][ax_name].get("recovery") or {}
        ei = np.where(e[:, i] > 0, e[:, i], np.nan)
        _line(ax, s.t_pose, ei, lw=0.6, color="tab:blue", label="|chi_e - chi_e,r|")
        _line(ax, s.t_pose, moving_mean(np.nan_to_num(e[:, i]), round(RECOVERY_SMOOTHING_S / s.dt)),
                lw=1.0, color="tab:green", label="50 ms mean")
        if np.isfinite(ei).any():
            ax.set_yscale("log")
            _log_limits(ax, ei, rec.get("band"))
        else:
            ax.text(0.5, 0.5, "error is exactly zero", transform=ax.transAxes, ha="center")
        if rec.get("band") is not None:
            ax.axhline(rec["band"], color="tab:red", ls="--", lw=1.0, label="pre-step 95th percentile (50 ms mean)")
            ax.axhline(rec["ceiling"], color="tab:red", ls=":", lw=1.0, label="pre-step max (50 ms mean)")
        _mark_step(ax, s.step_s)
        ax.set_title(f"{ax_name}   {rec.get('status', '')}", fontsize=9)
        ax.set_ylabel(f"|error| [{POSE_UNITS[i]}]")
        ax.grid(True, which="major", alpha=0.3)
        if i == 0:
            ax.legend(fontsize=7)
    for ax in axs[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"Tracking error per task axis ({s.pose_source})")
    return _save(fig, path)


def plot_ee_path_3d(s: Series, path: Path) -> Path:
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the 3d projection)
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    from quadmanip_model.kinematics import rot_zyx
    fig = Figure(figsize=(8.5, 7.5), dpi=110, layout="constrained")
    ax = fig.add_subplot(projection="3d")
    p, r = s.chi[:, 0:3], s.chi_ref[:, 0:3]
    ax.plot(r[:, 0], r[:, 1], r[:, 2], ls="--", color="0.45", lw=1.0, label="reference")
    ax.plot(p[:, 0], p[:, 1], p[:, 2], color="k", lw=1.0, label="end-effector")
    span = float(np.max(np.ptp(np.vstack([p, r]), axis=0))) if len(p) else 1.0
    length = 0.08 * (span if span > 0 else 1.0)
    every = max(1, round(MARKER_PERIOD_S / s.dt))
    for k in range(0, len(p), every):
        R = rot_zyx(*s.chi[k, 3:6])
        for col, color in zip(range(3), ("green", "blue", "red")):   # the paper's caption
            d = R[:, col] * length
            ax.plot([p[k, 0], p[k, 0] + d[0]], [p[k, 1], p[k, 1] + d[1]], [p[k, 2], p[k, 2] + d[2]],
                    color=color, lw=1.6)
    ax.set_xlabel("x_e [m]")
    ax.set_ylabel("y_e [m]")
    ax.set_zlabel("z_e [m]")
    handles = [Line2D([], [], color="k", label="end-effector"),
               Line2D([], [], color="0.45", ls="--", label="reference"),
               Line2D([], [], color="green", label="EE x-axis"), Line2D([], [], color="blue", label="EE y-axis"),
               Line2D([], [], color="red", label="EE z-axis")]
    ax.legend(handles=handles, fontsize=8, loc="upper left")
    ax.set_title(f"3D end-effector path; orientation triads every {MARKER_PERIOD_S:g} s\n({s.pose_source})",
                 fontsize=10)
    return _save(fig, path)


def plot_forgetting(s: Series, path: Path) -> Path:
    fig, axs = _figure(1, 1, (9, 4))
    ax = axs[0, 0]
    _line(ax, s.t_est, s.eta, lw=0.9, color="tab:purple", label="eta_h")
    eta_min = float(s.params.estimation.min_forgetting_factor)
    ax.axhline(eta_min, color="tab:red", ls="--", lw=1.0, label=f"eta_h^min = {eta_min:g}")
    _mark_step(ax, s.step_s)
    mode = str(getattr(s.params.estimation, "forgetting_mode", "rate"))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("eta_h [1/s]" if mode == "rate" else "eta_h [-]")
    ax.set_title("Adaptive forgetting factor of the FTRLS estimator")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_environment(s: Series, truth: tuple[np.ndarray, np.ndarray] | None, path: Path) -> Path:
    fig, axs = _figure(2, 1, (10, 7), sharex=True)
    colors = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
    for row, (name, est, unit, tr) in enumerate((
            ("stiffness S_c", s.stiffness, "N/m | N m/rad", truth[0] if truth else None),
            ("damping D_c", s.damping, "N s/m | N m s/rad", truth[1] if truth else None))):
        ax = axs[row, 0]
        for i, ax_name in enumerate(AXES):
            _line(ax, s.t_est, est[:, i], lw=0.8, color=colors[i], label=f"{ax_name} estimate")
        vals = [est[s.t_est >= ESTIMATION_START_S]] if (s.t_est >= ESTIMATION_START_S).any() else [est]
        if tr is not None:
            for i in range(6):
                _line(ax, s.t_est, tr[:, i], lw=1.2, ls="--", color=colors[i])
            ax.plot([], [], ls="--", color="k", label="truth (params.yaml)")
            vals.append(tr)
        v = np.concatenate([x.ravel() for x in vals])
        v = v[np.isfinite(v)]
        if v.size:
            lo, hi = np.percentile(v, [1, 99])
            pad = 0.1 * max(hi - lo, abs(hi) * 0.1, 1e-6)
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel(f"{name} [{unit}]")
        ax.set_title(f"estimated {name} diagonal" + ("" if tr is not None else " (truth unknown)"), fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=4)
    axs[-1, 0].set_xlabel("t [s]")
    return _save(fig, path)


# ------------------------------------------------------------------------------------ summary


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def summary_markdown(m: Mapping[str, Any]) -> str:
    lines = [f"# Report: {Path(m['run']['bag']).name}", ""]
    scen = m["run"].get("scenario") or {}
    lines += [f"- mode: **{m['mode']}**" + (" (no ground truth: estimate-only report)"
                                             if m["mode"] == "estimate_only" else ""),
              f"- scenario: {scen.get('name', 'unknown')}, seed {scen.get('seed', '–')}, "
              f"bag duration {m['run']['duration_s']:.3f} s, {m['run']['message_count']} messages", ""]
    w = m["contact_wrench"]
    lines += ["## Contact-wrench estimate (paper: \"Estimation of the End-effector Contact Force\")", ""]
    if w.get("evaluated"):
        lines += [f"Largest |F_e_hat - F_e| for t >= {w['window_start_s']:g} s (truth: {w['truth']}).", "",
                  "| axis | paper (max) | ours (max) | ours (RMS) | result |", "|---|---|---|---|---|"]
        for ax, a in w["axes"].items():
            lines.append(f"| {ax} | {a['paper_bound']:g} {a['unit']} | {_fmt(a['max_abs_error'])} {a['unit']} "
                         f"| {_fmt(a['rms_error'])} {a['unit']} | {'PASS' if a['pass'] else '**FAIL**'} |")
        lines.append("")
        if w["all_pass"]:
            lines.append("All six axes are within the paper's bounds.")
        else:
            lines.append(f"**The paper's bound is NOT met** on: {', '.join(w['failed_axes'])}.")
    else:
        lines += [f"Not evaluated: {w.get('reason')}.", ""]
        if "estimate" in w:
            lines += ["| axis | max |F_e_hat| (t >= 3 s) | RMS | final |", "|---|---|---|---|"]
            for ax, a in w["estimate"].items():
                lines.append(f"| {ax} | {_fmt(a['max_abs'])} {a['unit']} | {_fmt(a['rms'])} {a['unit']} "
                             f"| {_fmt(a['final'])} {a['unit']} |")
    tr = m["tracking"]
    lines += ["", "## Tracking (paper: \"Impedance Control\")", "",
              f"chi_e from: {tr['source']}; step at {_fmt(tr['step_s'])} s ({tr['step_source']}).", ""]
    if tr["step_s"] is not None:
        lines += ["| axis | paper | RMS before | RMS after | max before | max after | recovery |",
                  "|---|---|---|---|---|---|---|"]
        for ax, a in tr["axes"].items():
            b, f = a.get("before_step") or {}, a.get("after_step") or {}
            lines.append(f"| {ax} [{a['unit']}] | {a['paper']} | {_fmt(b.get('rms'))} | {_fmt(f.get('rms'))} "
                         f"| {_fmt(b.get('max_abs'))} | {_fmt(f.get('max_abs'))} | {a['recovery']['status']} |")
        lines.append("")
        if tr.get("not_recovered_axes"):
            lines.append(f"**Tracking does NOT recover after the step** on: {', '.join(tr['not_recovered_axes'])}.")
        elif tr.get("all_recovered"):
            lines.append("Tracking recovers after the step on every axis.")
    else:
        lines += ["| axis | RMS | max |", "|---|---|---|"]
        for ax, a in tr["axes"].items():
            lines.append(f"| {ax} [{a['unit']}] | {_fmt((a['whole_run'] or {}).get('rms'))} "
                         f"| {_fmt((a['whole_run'] or {}).get('max_abs'))} |")
    lines += ["", "## Topics", "", "| topic | messages | missing ticks | duplicates |", "|---|---|---|---|"]
    for name, count in m["topics"]["counts"].items():
        ts = m["topics"]["ticks"].get(name) or {}
        lines.append(f"| `{name}` | {count} | {_fmt(ts.get('missing'))} | {_fmt(ts.get('duplicates'))} |")
    if m.get("warnings"):
        lines += ["", "## Warnings", ""] + [f"- {x}" for x in m["warnings"]]
    if m["figures"]:
        lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in m["figures"]]
    lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------- entry


def write_report(bag_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str] | None = None, *,
                 figures: bool = True) -> dict[str, Any]:
    """Write metrics.json, summary.md and (unless ``figures`` is False) the figures of the bag at
    ``bag_dir`` to ``out_dir`` (default ``bag_dir/report``); returns the metrics. BagError if the bag
    lacks a required topic or cannot be read."""
    run = bd.load_run(bag_dir, bd.REPORT_REQUIRED + bd.REPORT_OPTIONAL, required=bd.REPORT_REQUIRED)
    out = Path(out_dir) if out_dir is not None else run.directory / REPORT_DIR
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"cannot create the report directory {out}: {exc}") from None
    s, notes = series(run)
    if s.t_pose.size == 0:
        raise ReportError(f"bag {run.directory}: {bd.REFERENCE} shares no tick with the pose topic")
    truth_env = _truth_environment(s, run)
    metrics: dict[str, Any] = {
        "report_version": 1, "mode": s.mode, "run": run_info(run),
        "contact_wrench": wrench_metrics(s), "tracking": tracking_metrics(s),
        "environment": environment_metrics(s, truth_env),
        "actuator_status_ticks": actuator_metrics(run), "diagnostics": diagnostics_metrics(run),
        "topics": {"counts": dict(run.counts),
                   "ticks": {n: tick_stats(td) for n, td in run.topics.items() if n != bd.DIAGNOSTICS}},
        "warnings": run.warnings + notes + [f"{n}: fields {list(td.dropped)} vary in length and were left out"
                                            for n, td in run.topics.items() if td.dropped],
    }
    names = _write_figures(s, metrics, truth_env, out) if figures else []
    metrics["figures"] = names
    metrics["verdict"] = {
        "contact_wrench_bounds": ("PASS" if metrics["contact_wrench"]["all_pass"] else "FAIL")
        if metrics["contact_wrench"].get("evaluated") else "not evaluated",
        "tracking_recovered": None if s.step_s is None else metrics["tracking"].get("all_recovered"),
    }
    metrics = _clean(metrics)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    (out / "summary.md").write_text(summary_markdown(metrics), encoding="utf-8")
    return metrics


def _write_figures(s: Series, metrics: Mapping[str, Any], truth_env: tuple[np.ndarray, np.ndarray] | None,
                   out: Path) -> list[str]:
    figures = []
    if s.f_err is not None:
        figures.append(plot_wrench_error(s, metrics["contact_wrench"], out / "contact_wrench_error.png").name)
    figures.append(plot_wrench(s, out / "contact_wrench.png").name)
    figures.append(plot_ee_response(s, out / "ee_response.png").name)
    figures.append(plot_tracking_error(s, metrics["tracking"], out / "tracking_error.png").name)
    figures.append(plot_ee_path_3d(s, out / "ee_path_3d.png").name)
    figures.append(plot_forgetting(s, out / "forgetting_factor.png").name)
    figures.append(plot_environment(s, truth_env, out / "stiffness_damping.png").name)
    return figures


__all__ = ["PAPER_WRENCH_BOUNDS", "ReportError", "align", "recovery", "tick_stats", "write_report"]
