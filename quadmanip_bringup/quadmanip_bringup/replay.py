"""Offline replay: re-run the FTRLS contact estimator over a recorded bag, and compare runs.

``replay(BAG, ["estimation.KEY=VALUE", ...], OUT)`` reads the bag's ``params.yaml`` (else the package
defaults) with the overrides applied, feeds ``ContactEstimator`` the recorded
``/quadmanip/sim/measurement`` q and ``/quadmanip/control/dob`` tau, tau_dis_hat tick by tick (the
engine's order: step 5 of a tick), and writes a new bag in OUT with every original topic copied
through (the raw CDR bytes, with their log times), the replayed estimates on
``/quadmanip/replay/estimation/environment`` and ``/quadmanip/replay/contact_wrench_estimate`` (filled
by ``quadmanip_ros.convert``, serialised by rclpy, as the nodes do), the run files, and
``comparison.json`` / ``comparison.md``: replayed vs recorded estimates and, with ground truth, both
against the truth (the report's metric functions).

``compare(BAG_A, BAG_B, OUT)``: the report metrics of both bags side by side (``compare.json``,
``compare.md``) and overlay figures of the contact-wrench estimate error, the tracking errors and the
forgetting factor.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from . import bagdata as bd
from . import report as rp
from .bagfile import BagError, BagReader, BagWriter

REPLAY_ENVIRONMENT = f"{bd.NAMESPACE}/replay/estimation/environment"
REPLAY_WRENCH = f"{bd.NAMESPACE}/replay/contact_wrench_estimate"
REPLAY_REQUIRED: tuple[str, ...] = (bd.MEASUREMENT, bd.DOB_OUTPUT)
REPLAY_OPTIONAL: tuple[str, ...] = (bd.ENVIRONMENT_ESTIMATE, bd.GROUND_TRUTH, bd.CONTACT_WRENCH_TRUE,
                                    bd.REFERENCE)
ESTIMATE_FIELDS = ("contact_wrench", "stiffness", "damping", "wind", "forgetting_factor", "residual_norm")


class ReplayError(BagError):
    """A bag or an override that replay refuses; the message says what and why."""


# ------------------------------------------------------------------------------------ parameters


def replay_params(run_params: Mapping[str, Any] | None, overrides: Iterable[str]) -> tuple[Any, list[tuple[str, Any]]]:
    """Params from the bag's parameter tree (else the defaults) with ``estimation.KEY=VALUE`` overrides."""
    from quadmanip_estimation.estimator import _DEFAULTS
    from quadmanip_model.params import ParameterError, Params, default_params_path, flatten, load_param_tree, unflatten

    from .scenario import ScenarioError, parse_set

    try:
        sets = parse_set(overrides)
    except ScenarioError as exc:
        raise ReplayError(str(exc)) from None
    flat = flatten(load_param_tree(default_params_path()))
    if run_params is not None:
        flat.update(flatten(run_params))
    for key, value in sets:
        if not key.startswith("estimation.") or key == "estimation.":
            raise ReplayError(f"--set {key}: replay re-runs the estimator only; keys must start with 'estimation.'")
        if key not in flat and key[len("estimation."):] not in _DEFAULTS:
            raise ReplayError(f"--set {key}: no such estimation parameter")
        flat[key] = value
    try:
        return Params.from_tree(unflatten(flat)), sets
    except (ParameterError, ValueError) as exc:
        raise ReplayError(f"parameters: {exc}") from None


# --------------------------------------------------------------------------------------- inputs


def _by_tick(td: bd.TopicData, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(ticks ascending, row of each); ReplayError on a gap (duplicates: first message wins)."""
    ticks, rows = np.unique(td.tick, return_index=True)
    gaps = np.nonzero(np.diff(ticks) > 1)[0]
    if gaps.size:
        i = int(gaps[0])
        raise ReplayError(f"{what}: ticks {int(ticks[i]) + 1}..{int(ticks[i + 1]) - 1} are missing "
                          f"({gaps.size} gap(s)); replay needs every tick")
    return ticks, rows


def _inputs(run: bd.RunData) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    meas, dob = run[bd.MEASUREMENT], run[bd.DOB_OUTPUT]
    if meas.tick_from_stamp or dob.tick_from_stamp:
        raise ReplayError(f"bag {run.directory}: {bd.MEASUREMENT} and {bd.DOB_OUTPUT} need a tick field")
    tm, rm = _by_tick(meas, bd.MEASUREMENT)
    td, rd = _by_tick(dob, bd.DOB_OUTPUT)
    if not np.array_equal(tm, td):
        raise ReplayError(f"bag {run.directory}: {bd.MEASUREMENT} has ticks {int(tm[0])}..{int(tm[-1])}, "
                          f"{bd.DOB_OUTPUT} {int(td[0])}..{int(td[-1])}; they must cover the same ticks")
    stamp_ns = np.rint(meas.t[rm] * 1e9).astype(np.int64)
    q = np.ascontiguousarray(meas["q"][rm], dtype=np.float64)
    tau = np.ascontiguousarray(dob["tau"][rd], dtype=np.float64)
    tau_dis = np.ascontiguousarray(dob["tau_dis_hat"][rd], dtype=np.float64)
    return tm, stamp_ns, q, tau, tau_dis


# --------------------------------------------------------------------------------------- replay


def replay(bag_dir: str | Path, overrides: Sequence[str] = (), out_dir: str | Path | None = None) -> dict[str, Any]:
    """Re-run the estimator over ``bag_dir``; write the new bag and the comparison to ``out_dir``
    (default ``<bag>-replay``). Returns the comparison (also in ``out_dir/comparison.json``)."""
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import serialize_message

    from quadmanip_estimation.estimator import ContactEstimator
    from quadmanip_msgs.msg import EnvironmentEstimate
    from quadmanip_ros import convert

    src = Path(bag_dir)
    out = Path(out_dir) if out_dir is not None else src.with_name(src.name.rstrip("/") + "-replay")
    t_start = time.perf_counter()
    run = bd.load_run(src, REPLAY_REQUIRED + REPLAY_OPTIONAL, required=REPLAY_REQUIRED, keep_messages=())
    params, sets = replay_params(run.params, overrides)
    ticks, stamp_ns, q, tau, tau_dis = _inputs(run)
    t_loaded = time.perf_counter()

    # the estimator, tick by tick
    est = ContactEstimator(params)
    n = ticks.size
    res = {"contact_wrench": np.empty((n, 6)), "stiffness": np.empty((n, 6)), "damping": np.empty((n, 6)),
           "wind": np.empty((n, est.wind.size)), "forgetting_factor": np.empty(n),
           "residual_norm": np.empty(n), "skipped": np.empty(n, np.int64), "status": np.empty(n, np.int64)}
    env_msg, w_msg = EnvironmentEstimate(), WrenchStamped()
    env_raw: list[bytes] = []
    w_raw: list[bytes] = []
    for i in range(n):
        F = est.step(q[i], tau[i], tau_dis[i])
        ns = int(stamp_ns[i])
        res["contact_wrench"][i] = F
        res["stiffness"][i] = est.stiffness
        res["damping"][i] = est.damping
        res["wind"][i] = est.wind
        res["forgetting_factor"][i] = est.forgetting_factor
        res["residual_norm"][i] = est.residual_norm
        res["skipped"][i] = est.skipped
        res["status"][i] = 0 if est.accepted else 1
        env_raw.append(serialize_message(convert.environment(
            env_msg, int(ticks[i]), ns, F, est.stiffness, est.damping, est.wind, est.forgetting_factor,
            est.residual_norm, est.skipped, 0 if est.accepted else 1)))
        w_raw.append(serialize_message(convert.wrench(w_msg, ns, F)))
    t_estimated = time.perf_counter()

    _write_bag(src, out, ticks, run, env_raw, w_raw, sets)
    t_written = time.perf_counter()
    comparison = _comparison(run, out, ticks, res, sets)
    comparison["timing"] = {"load_s": t_loaded - t_start, "estimate_s": t_estimated - t_loaded,
                            "write_s": t_written - t_estimated, "total_s": time.perf_counter() - t_start,
                            "ticks": int(n), "recorded_s": float(n * run.dt)}
    comparison = rp._clean(comparison)
    (out / "comparison.json").write_text(json.dumps(comparison, indent=2) + "\n", encoding="utf-8")
    (out / "comparison.md").write_text(comparison_markdown(comparison), encoding="utf-8")
    return comparison


def _write_bag(src: Path, out: Path, ticks: np.ndarray, run: bd.RunData, env_raw: list[bytes],
               w_raw: list[bytes], sets: list[tuple[str, Any]]) -> None:
    from .definitions import MessageDefinition, message_definition

    reader = BagReader(src)
    custom = dict(reader.metadata.get("custom_data") or {})
    custom["replay_of"] = str(src)
    custom["replay_overrides"] = json.dumps([f"{k}={v}" for k, v in sets])
    defs = reader.definitions()
    meas_log = dict(zip(run[bd.MEASUREMENT].tick.tolist(), run[bd.MEASUREMENT].log_time_ns.tolist()))
    try:
        writer = BagWriter(out, custom_data=custom, chunk_wall_s=None)
    except BagError as exc:
        raise ReplayError(str(exc)) from None
    try:
        for name, info in reader.topics.items():
            if name in (REPLAY_ENVIRONMENT, REPLAY_WRENCH):
                continue
            try:
                definition = message_definition(info.type_name)
            except Exception:  # a type not installed here: keep the bag's own schema
                definition = MessageDefinition(info.type_name, defs.get(info.type_name, ""), info.type_hash, ())
            writer.add_topic(name, info.type_name, info.qos_yaml or None, definition=definition)
        writer.add_topic(REPLAY_ENVIRONMENT, bd.TOPIC_TYPES[bd.ENVIRONMENT_ESTIMATE])
        writer.add_topic(REPLAY_WRENCH, bd.TOPIC_TYPES[bd.CONTACT_WRENCH_ESTIMATE])
        # the replayed estimate of tick k goes right after the recorded message of tick k's measurement
        replay_log = [int(meas_log[int(k)]) for k in ticks]
        j = 0
        for topic, log_ns, raw in reader.messages():
            while j < len(replay_log) and replay_log[j] < log_ns:
                writer.write(REPLAY_ENVIRONMENT, env_raw[j], replay_log[j])
                writer.write(REPLAY_WRENCH, w_raw[j], replay_log[j])
                j += 1
            writer.write(topic, raw, log_ns)
        for k in range(j, len(replay_log)):
            writer.write(REPLAY_ENVIRONMENT, env_raw[k], replay_log[k])
            writer.write(REPLAY_WRENCH, w_raw[k], replay_log[k])
    finally:
        writer.close()
    for name in bd.RUN_FILES:
        if (src / name).is_file():
            shutil.copyfile(src / name, out / name)
    (out / "replay.json").write_text(json.dumps(
        {"source_bag": str(src), "overrides": [f"{k}={v}" for k, v in sets]}, indent=2) + "\n", encoding="utf-8")


# ----------------------------------------------------------------------------------- comparison


def _axis_diff(a: np.ndarray, b: np.ndarray, names: Sequence[str]) -> dict[str, float]:
    d = np.abs(np.asarray(a, float) - np.asarray(b, float))
    if d.ndim == 1:
        return {"value": float(np.max(d)) if d.size else None}
    return {names[i] if i < len(names) else str(i): float(np.max(d[:, i])) if d.shape[0] else None
            for i in range(d.shape[1])}


def _wrench_vs_truth(run: bd.RunData) -> dict[str, Any] | None:
    if not (run.has(bd.GROUND_TRUTH) or run.has(bd.CONTACT_WRENCH_TRUE)) or not run.has(bd.REFERENCE):
        return None
    s, _ = rp.series(run)
    return rp.wrench_metrics(s)


def _comparison(run: bd.RunData, out: Path, ticks: np.ndarray, res: Mapping[str, np.ndarray],
                sets: list[tuple[str, Any]]) -> dict[str, Any]:
    cmp: dict[str, Any] = {"source_bag": str(run.directory), "replay_bag": str(out),
                           "overrides": [f"{k}={v}" for k, v in sets], "ticks": int(ticks.size)}
    if run.has(bd.ENVIRONMENT_ESTIMATE):
        env = run[bd.ENVIRONMENT_ESTIMATE]
        et, first = np.unique(env.tick, return_index=True)
        common, a, b = np.intersect1d(ticks, et, assume_unique=True, return_indices=True)
        rows = first[b]
        diff: dict[str, Any] = {"ticks_compared": int(common.size)}
        for name in ESTIMATE_FIELDS:
            if name in env.fields:
                axes = rp.AXES if name in ("contact_wrench", "stiffness", "damping") else ()
                diff[name] = _axis_diff(res[name][a], env[name][rows], axes)
        cmp["replayed_vs_recorded"] = diff
        cmp["identical"] = all(v == 0.0 for k, d in diff.items() if isinstance(d, dict) for v in d.values())
    else:
        cmp["replayed_vs_recorded"] = None
        cmp["identical"] = None
        cmp["note"] = f"the bag has no {bd.ENVIRONMENT_ESTIMATE}: nothing recorded to compare with"
    truth = {}
    if (rec := _wrench_vs_truth(run) if run.has(bd.ENVIRONMENT_ESTIMATE) else None) is not None:
        truth["recorded"] = rec
    # the replayed estimates as the environment topic of the same run (the report's metrics on them)
    meas = run[bd.MEASUREMENT]
    _, first_meas = np.unique(meas.tick, return_index=True)
    replayed = bd.TopicData(
        name=REPLAY_ENVIRONMENT, type_name=bd.TOPIC_TYPES[bd.ENVIRONMENT_ESTIMATE], tick=np.asarray(ticks),
        t=meas.t[first_meas], log_time_ns=meas.log_time_ns[first_meas],
        fields={k: np.asarray(v) for k, v in res.items()})
    new = dataclasses.replace(run, topics={**run.topics, bd.ENVIRONMENT_ESTIMATE: replayed})
    if (rep := _wrench_vs_truth(new)) is not None:
        truth["replayed"] = rep
    cmp["against_truth"] = truth or None
    return cmp


def comparison_markdown(c: Mapping[str, Any]) -> str:
    lines = [f"# Replay of `{c['source_bag']}`", "",
             f"Replay bag: `{c['replay_bag']}`; overrides: {', '.join(c['overrides']) or 'none'}; "
             f"{c['ticks']} ticks.", ""]
    diff = c.get("replayed_vs_recorded")
    if diff:
        lines += [f"## Replayed vs recorded (max |difference|, {diff['ticks_compared']} ticks)", "",
                  "identical bit for bit" if c.get("identical") else "**the estimates differ**", "",
                  "| field | " + " | ".join(rp.AXES) + " |", "|---" * 7 + "|"]
        for name in ("contact_wrench", "stiffness", "damping"):
            if name in diff:
                lines.append(f"| {name} | " + " | ".join(rp._fmt(diff[name].get(ax), 3) for ax in rp.AXES) + " |")
        for name in ("forgetting_factor", "residual_norm"):
            if name in diff:
                lines.append(f"| {name} | {rp._fmt(diff[name].get('value'), 3)} |" + " |" * 5)
        lines.append("")
    else:
        lines += [c.get("note", ""), ""]
    truth = c.get("against_truth")
    if truth:
        lines += ["## Contact-wrench estimate against the truth (t >= 3 s, max |error|)", "",
                  "| axis | bound | " + " | ".join(truth) + " |", "|---|---|" + "---|" * len(truth)]
        for ax in rp.AXES:
            cells = []
            for m in truth.values():
                a = (m.get("axes") or {}).get(ax)
                cells.append(rp._fmt(a["max_abs_error"], 3) if a else "-")
            lines.append(f"| {ax} | {rp.PAPER_WRENCH_BOUNDS[ax]} | " + " | ".join(cells) + " |")
        lines.append("")
    timing = c.get("timing")
    if timing:
        lines += [f"Replay took {timing['total_s']:.2f} s wall for {timing['recorded_s']:.2f} s recorded.", ""]
    return "\n".join(lines)


# -------------------------------------------------------------------------------------- compare


def _bag_metrics(bag: str | Path) -> tuple[rp.Series, dict[str, Any]]:
    """Report metrics of one bag; a replay bag is measured on its replayed estimates."""
    run = bd.load_run(bag, bd.REPORT_REQUIRED + bd.REPORT_OPTIONAL + (REPLAY_ENVIRONMENT,),
                      required=bd.REPORT_REQUIRED, keep_messages=())
    estimate = bd.ENVIRONMENT_ESTIMATE
    if run.has(REPLAY_ENVIRONMENT):
        run.topics[bd.ENVIRONMENT_ESTIMATE] = run.topics[REPLAY_ENVIRONMENT]
        estimate = REPLAY_ENVIRONMENT
    s, _ = rp.series(run)
    m = {"mode": s.mode, "estimate_topic": estimate, "contact_wrench": rp.wrench_metrics(s), "tracking": rp.tracking_metrics(s),
         "environment": rp.environment_metrics(s, rp._truth_environment(s, run))}
    return s, rp._clean(m)


def _wrench_cell(m: Mapping[str, Any], ax: str) -> str:
    cw = m["contact_wrench"]
    if cw.get("axes"):
        return rp._fmt(cw["axes"][ax]["max_abs_error"], 3)
    est = (cw.get("estimate") or {}).get(ax)
    return f"|F_hat| {rp._fmt(est['max_abs'], 3)}" if est else "-"


def _track_cell(m: Mapping[str, Any], ax: str, key: str) -> str:
    e = m["tracking"]["axes"][ax].get(key)
    return rp._fmt(e["rms"], 3) if e else "-"


def compare(bag_a: str | Path, bag_b: str | Path, out_dir: str | Path | None = None, *,
            figures: bool = True) -> dict[str, Any]:
    """Report metrics of two bags side by side (compare.json, compare.md) and overlay figures."""
    sa, ma = _bag_metrics(bag_a)
    sb, mb = _bag_metrics(bag_b)
    out = Path(out_dir) if out_dir is not None else Path(bag_a) / "compare"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BagError(f"cannot create {out}: {exc}") from None
    result: dict[str, Any] = {"a": {"bag": str(bag_a), **ma}, "b": {"bag": str(bag_b), **mb}}
    lines = [f"# Compare", "", f"- A: `{bag_a}` ({ma['mode']}, `{ma['estimate_topic']}`)",
             f"- B: `{bag_b}` ({mb['mode']}, `{mb['estimate_topic']}`)", "",
             "## Contact-wrench estimate (t >= 3 s: max |error| with truth, else max |estimate|)", "",
             "| axis | bound | A | B |", "|---|---|---|---|"]
    lines += [f"| {ax} | {rp.PAPER_WRENCH_BOUNDS[ax]} | {_wrench_cell(ma, ax)} | {_wrench_cell(mb, ax)} |"
              for ax in rp.AXES]
    lines += ["", "## Tracking error RMS (whole run / after the step)", "",
              "| axis | A whole | B whole | A after step | B after step |", "|---|---|---|---|---|"]
    lines += [f"| {ax} | {_track_cell(ma, ax, 'whole_run')} | {_track_cell(mb, ax, 'whole_run')} | "
              f"{_track_cell(ma, ax, 'after_step')} | {_track_cell(mb, ax, 'after_step')} |" for ax in rp.AXES]
    fa, fb = ma["environment"]["forgetting_factor"], mb["environment"]["forgetting_factor"]
    lines += ["", "## Forgetting factor", "", "| | A | B |", "|---|---|---|"]
    lines += [f"| {k} | {rp._fmt(fa[k])} | {rp._fmt(fb[k])} |" for k in ("min", "max", "final")]
    names = _compare_figures(sa, sb, out) if figures else []
    result["figures"] = names
    lines += ["", "## Figures", ""] + [f"![{n}]({n})" for n in names] + [""]
    (out / "compare.json").write_text(json.dumps(rp._clean(result), indent=2) + "\n", encoding="utf-8")
    (out / "compare.md").write_text("\n".join(lines), encoding="utf-8")
    return result


def _compare_figures(sa: rp.Series, sb: rp.Series, out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    names = []
    fig, axs = rp._figure(3, 2, (11, 9), sharex=True)
    for i, ax in enumerate(rp.AXES):
        a = axs[i // 2, i % 2]
        for s, label, color in ((sa, "A", "tab:blue"), (sb, "B", "tab:orange")):
            if s.f_err is not None:
                rp._line(a, s.t_fe, s.f_err[:, i], lw=0.8, color=color, label=label)
            else:
                rp._line(a, s.t_est, np.abs(s.f_hat[:, i]), lw=0.8, color=color, label=f"{label} |F_hat|")
        if sa.f_err is not None or sb.f_err is not None:
            a.axhline(rp.PAPER_WRENCH_BOUNDS[ax], color="k", ls="--", lw=0.8)
        a.set_yscale("log")
        a.set_title(f"{ax} [{rp.WRENCH_UNITS[i]}]")
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("|F_e_hat - F_e| (|F_e_hat| without truth)")
    names.append(rp._save(fig, out / "compare_contact_wrench_error.png").name)
    fig, axs = rp._figure(3, 2, (11, 9), sharex=True)
    for i, ax in enumerate(rp.AXES):
        a = axs[i // 2, i % 2]
        for s, label, color in ((sa, "A", "tab:blue"), (sb, "B", "tab:orange")):
            if len(s.chi):
                e = np.abs(rp.wrap_angles(s.chi - s.chi_ref)[:, i])
                rp._line(a, s.t_pose, e, lw=0.8, color=color, label=label)
        a.set_title(f"|e| {ax} [{rp.POSE_UNITS[i]}]")
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("Tracking error |chi_e - chi_e,r|")
    names.append(rp._save(fig, out / "compare_tracking_error.png").name)
    fig, axs = rp._figure(1, 1, (9, 4))
    a = axs[0, 0]
    for s, label, color in ((sa, "A", "tab:blue"), (sb, "B", "tab:orange")):
        rp._line(a, s.t_est, s.eta, lw=0.9, color=color, label=label)
    a.set_xlabel("t [s]")
    a.set_ylabel("eta_h")
    a.set_title("Forgetting factor")
    a.grid(True, alpha=0.3)
    a.legend(fontsize=8)
    names.append(rp._save(fig, out / "compare_forgetting_factor.png").name)
    return names


__all__ = ["REPLAY_ENVIRONMENT", "REPLAY_REQUIRED", "REPLAY_WRENCH", "ReplayError", "compare", "replay",
           "replay_params"]


# ------------------------------------------------------------------------------------------ CLI


def _fail(command: str, exc: BaseException) -> int:
    import sys
    print(f"quadmanip {command}: {exc}", file=sys.stderr)
    return 2


def add_replay_parser(sub: Any) -> None:
    p = sub.add_parser("replay", help="re-run the contact estimator over a recorded bag",
                       description="Re-run the FTRLS estimator over BAG's measurements and DOb outputs; "
                       "write a new bag (originals + /quadmanip/replay/... estimates) and comparison.md/json.")
    p.add_argument("bag", metavar="BAG", help="the bag directory")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="estimation.KEY=VALUE",
                   help="override an estimation parameter (repeatable)")
    p.add_argument("--out", metavar="DIR", help="the new bag directory (default: BAG-replay)")
    p.set_defaults(func=replay_command)


def replay_command(args: Any) -> int:
    try:
        c = replay(args.bag, args.sets, args.out)
    except (BagError, OSError, ValueError) as exc:
        return _fail("replay", exc)
    diff = c.get("replayed_vs_recorded") or {}
    worst = max((v for v in (diff.get("contact_wrench") or {}).values() if v is not None), default=None)
    print(f"replay written to {c['replay_bag']}: {c['ticks']} ticks in {c['timing']['total_s']:.2f} s; "
          f"identical to the recorded estimates: {c['identical']}"
          + (f" (max |dF_e_hat| {worst:.3g})" if worst is not None else ""))
    return 0


def add_compare_parser(sub: Any) -> None:
    p = sub.add_parser("compare", help="compare two bags: metrics side by side and overlay figures")
    p.add_argument("bag_a", metavar="BAG_A")
    p.add_argument("bag_b", metavar="BAG_B")
    p.add_argument("--out", metavar="DIR", help="output directory (default: BAG_A/compare)")
    p.set_defaults(func=compare_command)


def compare_command(args: Any) -> int:
    try:
        compare(args.bag_a, args.bag_b, args.out)
    except (BagError, OSError, ValueError) as exc:
        return _fail("compare", exc)
    print(f"comparison written to {args.out or str(Path(args.bag_a) / 'compare')}")
    return 0
