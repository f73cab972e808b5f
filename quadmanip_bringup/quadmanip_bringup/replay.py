"""Offline replay: re-run the FTRLS contact estimator (and the DOb stage) over a recorded bag; compare runs.

``replay(BAG, ["estimation.KEY=VALUE", "control.dob.KEY=VALUE", ...], OUT, dob="recorded")`` reads the
bag's ``params.yaml`` (else the package defaults) with the overrides applied and re-runs, tick by tick
in the engine's order (:mod:`.rerun`):

- the DOb stage (``DObStage``, eq:tau .. eq:ufinal) on the recorded ``/quadmanip/sim/measurement`` q and
  ``/quadmanip/control/joint_accel_cmd`` ddzeta_des, when the bag has the command on every tick and
  ``dob`` is not ``"off"``; without the command the estimator alone is re-run and the comparison says so;
- ``ContactEstimator`` on q and the DOb's tau, tau_dis_hat: the recorded ``/quadmanip/control/dob``
  (``dob="recorded"``, the default, so an estimator retune stays comparable with the recording) or the
  re-run DOb's (``dob="replay"``, to see what a DOb change does to the estimates).

It writes a new bag in OUT: every original topic copied through (the source's MCAP chunks byte for byte,
:func:`.mcapraw.copy_with`; message by message for sources it cannot copy so), the replayed messages
on ``/quadmanip/replay/estimation/environment``, ``/quadmanip/replay/contact_wrench_estimate`` and, with
the DOb re-run, ``/quadmanip/replay/control/dob`` and ``/quadmanip/replay/control/actuator_cmd``
(serialised column-wise by :class:`.cdr.FixedEncoder`, the log time of the tick's measurement), the
run files, and ``comparison.json`` / ``comparison.md``: replayed vs recorded estimates and DOb outputs
and, with ground truth, both estimates against the truth (the report's metric functions).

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
from .rerun import Inputs, Result

JOINT_ACCEL_CMD = f"{bd.NAMESPACE}/control/joint_accel_cmd"
REPLAY_ENVIRONMENT = f"{bd.NAMESPACE}/replay/estimation/environment"
REPLAY_WRENCH = f"{bd.NAMESPACE}/replay/contact_wrench_estimate"
REPLAY_DOB = f"{bd.NAMESPACE}/replay/control/dob"
REPLAY_ACTUATOR = f"{bd.NAMESPACE}/replay/control/actuator_cmd"
REPLAY_TOPICS = (REPLAY_ENVIRONMENT, REPLAY_WRENCH, REPLAY_DOB, REPLAY_ACTUATOR)
REPLAY_REQUIRED: tuple[str, ...] = (bd.MEASUREMENT, bd.DOB_OUTPUT)
REPLAY_OPTIONAL: tuple[str, ...] = (bd.ENVIRONMENT_ESTIMATE, bd.GROUND_TRUTH, bd.CONTACT_WRENCH_TRUE,
                                    bd.REFERENCE, JOINT_ACCEL_CMD, bd.ACTUATOR_CMD)
DOB_MODES = ("recorded", "replay", "off")
ESTIMATE_FIELDS = ("contact_wrench", "stiffness", "damping", "wind", "forgetting_factor", "residual_norm")
DOB_FIELDS = ("tau", "tau_dis_hat", "ddq_des", "sigma_ref")
OVERRIDE_PREFIXES = ("estimation.", "control.dob.", "control.attitude.")
Q_AXES = ("x", "y", "z", "psi", "theta", "phi", "theta1", "theta2")
U_AXES = ("F1", "F2", "F3", "F4", "tau_m1", "tau_m2")
FRAME = "world"
_TYPES = {REPLAY_ENVIRONMENT: "quadmanip_msgs/msg/EnvironmentEstimate",
          REPLAY_WRENCH: "geometry_msgs/msg/WrenchStamped",
          REPLAY_DOB: "quadmanip_msgs/msg/DObOutput",
          REPLAY_ACTUATOR: "quadmanip_msgs/msg/ActuatorCommand"}
_WRENCH_COLUMNS = ("wrench.force.x", "wrench.force.y", "wrench.force.z",
                   "wrench.torque.x", "wrench.torque.y", "wrench.torque.z")


class ReplayError(BagError):
    """A bag or an override that replay refuses; the message says what and why."""


# ------------------------------------------------------------------------------------ parameters


def replay_params(run_params: Mapping[str, Any] | None, overrides: Iterable[str]) -> tuple[Any, list[tuple[str, Any]]]:
    """Params from the bag's parameter tree (else the defaults) with ``estimation.KEY=VALUE``,
    ``control.dob.KEY=VALUE`` and ``control.attitude.KEY=VALUE`` overrides."""
    from quadmanip_control.controller import _EXTRA_DEFAULTS as CONTROL_EXTRAS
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
        if not key.startswith(OVERRIDE_PREFIXES) or key in OVERRIDE_PREFIXES:
            raise ReplayError(f"--set {key}: replay re-runs the estimator and the DOb stage; keys must start "
                              f"with {', '.join(repr(p) for p in OVERRIDE_PREFIXES)}")
        if key.startswith("estimation."):
            if key not in flat and key[len("estimation."):] not in _DEFAULTS:
                raise ReplayError(f"--set {key}: no such estimation parameter")
        elif key not in flat and key not in CONTROL_EXTRAS:
            raise ReplayError(f"--set {key}: no such control parameter of the DOb stage")
        flat[key] = value
    try:
        return Params.from_tree(unflatten(flat)), sets
    except (ParameterError, ValueError) as exc:
        raise ReplayError(f"parameters: {exc}") from None


# --------------------------------------------------------------------------------------- inputs


def _by_tick(td: bd.TopicData, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(ticks ascending, row of each); ReplayError on a gap (duplicates: first message wins)."""
    if td.tick_from_stamp:
        raise ReplayError(f"{what} needs a tick field")
    ticks, rows = np.unique(td.tick, return_index=True)
    gaps = np.nonzero(np.diff(ticks) > 1)[0]
    if gaps.size:
        i = int(gaps[0])
        raise ReplayError(f"{what}: ticks {int(ticks[i]) + 1}..{int(ticks[i + 1]) - 1} are missing "
                          f"({gaps.size} gap(s)); replay needs every tick")
    return ticks, rows


def _same_ticks(run: bd.RunData, topic: str, ticks: np.ndarray) -> np.ndarray:
    """Rows of ``topic`` for ``ticks`` (the measurement's); ReplayError if it does not cover exactly them."""
    t, rows = _by_tick(run[topic], topic)
    if not np.array_equal(t, ticks):
        raise ReplayError(f"bag {run.directory}: {bd.MEASUREMENT} has ticks {int(ticks[0])}..{int(ticks[-1])}, "
                          f"{topic} {int(t[0])}..{int(t[-1])}; they must cover the same ticks")
    return rows


@dataclasses.dataclass
class _Plan:
    inputs: Inputs
    stamp_ns: np.ndarray        # (N,) header stamps of the measurements
    log_ns: np.ndarray          # (N,) log times of the measurements
    dob_rows: np.ndarray | None  # rows of the recorded DOb output (None: not in the bag)
    rerun_dob: bool
    note: str | None            # why the DOb is not re-run, or what to know about it


def _plan(run: bd.RunData, dob: str) -> _Plan:
    meas = run[bd.MEASUREMENT]
    ticks, rm = _by_tick(meas, bd.MEASUREMENT)
    stamp = meas.stamp_ns[rm] if meas.stamp_ns is not None else np.rint(meas.t[rm] * 1e9).astype(np.int64)
    inputs = Inputs(ticks=ticks, q=np.ascontiguousarray(meas["q"][rm], dtype=np.float64))
    dob_rows = None
    if run.has(bd.DOB_OUTPUT):
        try:
            dob_rows = _same_ticks(run, bd.DOB_OUTPUT, ticks)
        except ReplayError:
            if dob != "replay":
                raise
        if dob_rows is not None:
            d = run[bd.DOB_OUTPUT]
            inputs.tau = np.ascontiguousarray(d["tau"][dob_rows], dtype=np.float64)
            inputs.tau_dis_hat = np.ascontiguousarray(d["tau_dis_hat"][dob_rows], dtype=np.float64)
    note = None
    rerun_dob = False
    if dob == "off":
        note = "the DOb was not re-run (--dob off): estimator only"
    elif not run.has(JOINT_ACCEL_CMD):
        note = f"the bag has no {JOINT_ACCEL_CMD}: the DOb was not re-run (estimator only)"
    else:
        try:
            ra = _same_ticks(run, JOINT_ACCEL_CMD, ticks)
            acc = run[JOINT_ACCEL_CMD]
            inputs.ddzeta_des = np.ascontiguousarray(acc["ddzeta_des"][ra], dtype=np.float64)
            if "status" in acc.fields:
                inputs.accel_status = acc["status"][ra]
            rerun_dob = True
            if int(ticks[0]) != 0:
                note = (f"the bag starts at tick {int(ticks[0])}: the DOb re-run starts from rest there, "
                        "so it differs from the recording at first")
        except (ReplayError, BagError) as exc:
            note = f"the DOb was not re-run ({exc}): estimator only"
    if dob == "replay" and not rerun_dob:
        raise ReplayError(f"bag {run.directory}: --dob replay needs the DOb re-run, but {note}")
    return _Plan(inputs, np.asarray(stamp, dtype=np.int64), meas.log_time_ns[rm], dob_rows, rerun_dob, note)


# --------------------------------------------------------------------------------------- replay


def replay(bag_dir: str | Path, overrides: Sequence[str] = (), out_dir: str | Path | None = None, *,
           dob: str = "recorded", parallel: bool = True) -> dict[str, Any]:
    """Re-run the estimator (and the DOb stage) over ``bag_dir``; write the new bag and the comparison to
    ``out_dir`` (default ``<bag>-replay``). ``dob``: "recorded" (the estimator gets the recorded DOb
    outputs; the DOb re-run is compared only), "replay" (it gets the re-run DOb's) or "off" (no DOb
    re-run). ``parallel``: with "recorded", the DOb re-run in a child process beside the estimator
    (:func:`.rerun.rerun`). Returns the comparison (also in ``out_dir/comparison.json``)."""
    from .rerun import rerun

    if dob not in DOB_MODES:
        raise ReplayError(f"--dob {dob!r}: must be one of {', '.join(DOB_MODES)}")
    src = Path(bag_dir)
    out = Path(out_dir) if out_dir is not None else src.with_name(src.name.rstrip("/") + "-replay")
    t_start = time.perf_counter()
    required = REPLAY_REQUIRED if dob != "replay" else (bd.MEASUREMENT, JOINT_ACCEL_CMD)
    run = bd.load_run(src, REPLAY_REQUIRED + REPLAY_OPTIONAL, required=required, keep_messages=(),
                      columnar=True)
    params, sets = replay_params(run.params, overrides)
    plan = _plan(run, dob)
    if not plan.rerun_dob and (control := [k for k, _ in sets if k.startswith("control.")]):
        raise ReplayError(f"--set {control[0]}: {plan.note}; control.* overrides need the DOb re-run")
    t_loaded = time.perf_counter()
    try:
        result = rerun(params, plan.inputs, dob=plan.rerun_dob,
                       estimator_input="replay" if dob == "replay" else "recorded", parallel=parallel)
    except ValueError as exc:       # e.g. eq:gi_gv violated by a changed DOb bandwidth
        raise ReplayError(f"parameters: {exc}") from None
    t_rerun = time.perf_counter()
    added = _encode(plan, result)
    t_encoded = time.perf_counter()
    how = _write_bag(src, out, added, plan.log_ns, sets, dob)
    t_written = time.perf_counter()
    comparison = _comparison(run, out, plan, result, sets, dob)
    t_compared = time.perf_counter()
    total = t_compared - t_start
    recorded = float(plan.inputs.ticks.size * run.dt)
    comparison["timing"] = {"load_s": t_loaded - t_start, "rerun_s": t_rerun - t_loaded,
                            "encode_s": t_encoded - t_rerun, "write_s": t_written - t_encoded,
                            "compare_s": t_compared - t_written, "total_s": total,
                            "ticks": int(plan.inputs.ticks.size), "recorded_s": recorded,
                            "ratio": total / recorded if recorded > 0 else None, "copy": how,
                            "dob_in_child": result.dob_in_child}
    comparison = rp._clean(comparison)
    (out / "comparison.json").write_text(json.dumps(comparison, indent=2) + "\n", encoding="utf-8")
    (out / "comparison.md").write_text(comparison_markdown(comparison), encoding="utf-8")
    return comparison


def _encode(plan: _Plan, result: Result) -> dict[str, np.ndarray]:
    """The replayed messages, column-wise: topic -> (N, size) uint8 CDR rows."""
    from .cdr import FixedEncoder
    from .definitions import message_definition

    n = plan.inputs.ticks.size
    base = {"header.stamp": plan.stamp_ns, "tick": plan.inputs.ticks}
    e = result.estimate
    columns: dict[str, dict[str, Any]] = {
        REPLAY_ENVIRONMENT: {**base, "contact_wrench": e.contact_wrench, "stiffness": e.stiffness,
                             "damping": e.damping, "wind": e.wind, "forgetting_factor": e.forgetting_factor,
                             "residual_norm": e.residual_norm, "skipped_updates": e.skipped, "status": e.status},
        REPLAY_WRENCH: {"header.stamp": plan.stamp_ns,
                        **{c: e.contact_wrench[:, i] for i, c in enumerate(_WRENCH_COLUMNS)}},
    }
    if result.dob is not None:
        d = result.dob
        columns[REPLAY_DOB] = {**base, "tau": d.tau, "tau_dis_hat": d.tau_dis_hat, "ddq_des": d.ddq_des,
                               "sigma_ref": d.sigma_ref, "status": d.status}
        columns[REPLAY_ACTUATOR] = {**base, "u": d.u, "status": d.status}
    out = {}
    for topic, cols in columns.items():
        type_name = _TYPES[topic]
        enc = FixedEncoder(type_name, message_definition(type_name).text, {"header.frame_id": FRAME})
        out[topic] = enc.encode(n, cols)
    return out


def _custom_data(reader: BagReader, src: Path, sets: list[tuple[str, Any]], dob: str) -> dict[str, str]:
    custom = dict(reader.metadata.get("custom_data") or {})
    custom["replay_of"] = str(src)
    custom["replay_overrides"] = json.dumps([f"{k}={v}" for k, v in sets])
    custom["replay_dob"] = dob
    return custom


def _write_bag(src: Path, out: Path, added: Mapping[str, np.ndarray], log_ns: np.ndarray,
               sets: list[tuple[str, Any]], dob: str) -> str:
    """The new bag; returns how the originals were copied: "chunks" or "messages"."""
    from .definitions import message_definition
    from .mcapraw import CopyUnsupported, NewTopic, copy_with

    reader = BagReader(src)
    custom = _custom_data(reader, src, sets, dob)
    new = [NewTopic(topic, message_definition(_TYPES[topic]), log_ns, rows) for topic, rows in added.items()]
    try:
        copy_with(reader, out, new, custom)
        how = "chunks"
    except CopyUnsupported:
        _write_bag_messages(reader, out, added, log_ns, custom)
        how = "messages"
    for name in bd.RUN_FILES:
        if (src / name).is_file():
            shutil.copyfile(src / name, out / name)
    (out / "replay.json").write_text(json.dumps(
        {"source_bag": str(src), "overrides": [f"{k}={v}" for k, v in sets], "dob": dob},
        indent=2) + "\n", encoding="utf-8")
    return how


def _write_bag_messages(reader: BagReader, out: Path, added: Mapping[str, np.ndarray], log_ns: np.ndarray,
                        custom: Mapping[str, str]) -> None:
    """The copy for sources :func:`.mcapraw.copy_with` does not take: message by message (a source topic
    of the same name as a replayed one -- a replay of a replay -- is left out)."""
    from .definitions import MessageDefinition, message_definition

    defs = reader.definitions()
    try:
        writer = BagWriter(out, custom_data=custom, chunk_wall_s=None)
    except BagError as exc:
        raise ReplayError(str(exc)) from None
    topics = list(added)
    rows = [added[t] for t in topics]
    logs = [int(v) for v in log_ns]
    try:
        for name, info in reader.topics.items():
            if name in added:
                continue
            try:
                definition = message_definition(info.type_name)
            except Exception:  # a type not installed here: keep the bag's own schema
                definition = MessageDefinition(info.type_name, defs.get(info.type_name, ""), info.type_hash, ())
            writer.add_topic(name, info.type_name, info.qos_yaml or None, definition=definition)
        for t in topics:
            writer.add_topic(t, _TYPES[t])
        # the replayed messages of tick k go right before the first recorded message logged after tick k
        j = 0
        for topic, log, raw in reader.messages([t for t in reader.topics if t not in added]):
            while j < len(logs) and logs[j] < log:
                for t, r in zip(topics, rows):
                    writer.write(t, r[j].tobytes(), logs[j])
                j += 1
            writer.write(topic, raw, log)
        for k in range(j, len(logs)):
            for t, r in zip(topics, rows):
                writer.write(t, r[k].tobytes(), logs[k])
    finally:
        writer.close()


# ----------------------------------------------------------------------------------- comparison


def _axis_diff(a: np.ndarray, b: np.ndarray, names: Sequence[str]) -> tuple[dict[str, float | None], bool]:
    """(max |a - b| per axis (0 where the bits agree, None if a NaN differs), bit for bit equal)."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    same = a.view(np.uint64) == b.view(np.uint64)
    d = np.where(same, 0.0, np.abs(a - b))
    if d.ndim == 1:
        return {"value": float(np.max(d)) if d.size else None}, bool(same.all())
    return ({names[i] if i < len(names) else str(i): float(np.max(d[:, i])) if d.shape[0] else None
             for i in range(d.shape[1])}, bool(same.all()))


def _wrench_vs_truth(run: bd.RunData) -> dict[str, Any] | None:
    if not (run.has(bd.GROUND_TRUTH) or run.has(bd.CONTACT_WRENCH_TRUE)) or not run.has(bd.REFERENCE):
        return None
    s, _ = rp.series(run)
    return rp.wrench_metrics(s)


def _estimate_comparison(run: bd.RunData, ticks: np.ndarray, res: Mapping[str, np.ndarray]) -> dict[str, Any]:
    env = run[bd.ENVIRONMENT_ESTIMATE]
    et, first = np.unique(env.tick, return_index=True)
    common, a, b = np.intersect1d(ticks, et, assume_unique=True, return_indices=True)
    rows = first[b]
    diff: dict[str, Any] = {"ticks_compared": int(common.size)}
    identical = True
    for name in ESTIMATE_FIELDS:
        if name in env.fields:
            axes = rp.AXES if name in ("contact_wrench", "stiffness", "damping") else ()
            diff[name], same = _axis_diff(res[name][a], env[name][rows], axes)
            identical &= same
    for name, rec in (("skipped", "skipped_updates"), ("status", "status")):
        if rec in env.fields:
            identical &= bool(np.array_equal(res[name][a], env[rec][rows]))
    return {"diff": diff, "identical": identical and common.size == ticks.size}


def _dob_comparison(run: bd.RunData, plan: _Plan, result: Result, dob: str) -> dict[str, Any]:
    out: dict[str, Any] = {"rerun": plan.rerun_dob,
                           "estimator_input": "replay" if dob == "replay" else "recorded",
                           "note": plan.note, "replayed_vs_recorded": None, "identical": None}
    if result.dob is None:
        return out
    d = result.dob
    diff: dict[str, Any] = {}
    identical = True
    if plan.dob_rows is not None:
        rec = run[bd.DOB_OUTPUT]
        for name in DOB_FIELDS:
            if name in rec.fields:
                diff[name], same = _axis_diff(getattr(d, name), rec[name][plan.dob_rows],
                                              Q_AXES if name != "sigma_ref" else ("theta", "phi"))
                identical &= same
        if "status" in rec.fields:
            identical &= bool(np.array_equal(d.status, rec["status"][plan.dob_rows]))
    if run.has(bd.ACTUATOR_CMD):
        try:
            rows = _same_ticks(run, bd.ACTUATOR_CMD, plan.inputs.ticks)
            act = run[bd.ACTUATOR_CMD]
            diff["u"], same = _axis_diff(d.u, act["u"][rows], U_AXES)
            identical &= same
            if "status" in act.fields:
                identical &= bool(np.array_equal(d.status, act["status"][rows]))
        except ReplayError:
            pass
    if diff:
        out["replayed_vs_recorded"] = diff
        out["identical"] = identical
    else:
        out["note"] = (plan.note + "; " if plan.note else "") + "nothing recorded to compare the DOb re-run with"
    return out


def _comparison(run: bd.RunData, out: Path, plan: _Plan, result: Result, sets: list[tuple[str, Any]],
                dob: str) -> dict[str, Any]:
    ticks = plan.inputs.ticks
    res = result.estimate.fields()
    cmp: dict[str, Any] = {"source_bag": str(run.directory), "replay_bag": str(out),
                           "overrides": [f"{k}={v}" for k, v in sets], "ticks": int(ticks.size), "dob_mode": dob}
    if run.has(bd.ENVIRONMENT_ESTIMATE):
        e = _estimate_comparison(run, ticks, res)
        cmp["replayed_vs_recorded"] = e["diff"]
        cmp["identical"] = e["identical"]
    else:
        cmp["replayed_vs_recorded"] = None
        cmp["identical"] = None
        cmp["note"] = f"the bag has no {bd.ENVIRONMENT_ESTIMATE}: nothing recorded to compare with"
    cmp["dob"] = _dob_comparison(run, plan, result, dob)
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


def _diff_table(diff: Mapping[str, Any], names: Sequence[str], axes: Sequence[str]) -> list[str]:
    lines = ["| field | " + " | ".join(axes) + " |", "|---" * (len(axes) + 1) + "|"]
    for name in names:
        if name in diff:
            lines.append(f"| {name} | " + " | ".join(rp._fmt(diff[name].get(ax), 3) if ax in diff[name] else ""
                                                     for ax in axes) + " |")
    return lines


def comparison_markdown(c: Mapping[str, Any]) -> str:
    lines = [f"# Replay of `{c['source_bag']}`", "",
             f"Replay bag: `{c['replay_bag']}`; overrides: {', '.join(c['overrides']) or 'none'}; "
             f"{c['ticks']} ticks; DOb: --dob {c.get('dob_mode', 'recorded')}.", ""]
    diff = c.get("replayed_vs_recorded")
    if diff:
        lines += [f"## Estimates: replayed vs recorded (max |difference|, {diff['ticks_compared']} ticks)", "",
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
    dob = c.get("dob") or {}
    lines += ["## DOb stage", ""]
    if dob.get("rerun"):
        lines += [f"Re-run over the recorded measurement and {JOINT_ACCEL_CMD}; the estimator was fed the "
                  f"{dob.get('estimator_input')} DOb outputs.", ""]
        if dob.get("note"):
            lines += [dob["note"], ""]
        d = dob.get("replayed_vs_recorded")
        if d:
            lines += ["DOb outputs identical bit for bit" if dob.get("identical") else "**the DOb outputs differ**",
                      "", "Max |replayed - recorded|:", ""]
            lines += _diff_table(d, DOB_FIELDS, Q_AXES) + [""]
            if "u" in d:
                lines += _diff_table(d, ("u",), U_AXES) + [""]
    else:
        lines += [dob.get("note") or "not re-run", ""]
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
        lines += [f"Replay took {timing['total_s']:.2f} s wall for {timing['recorded_s']:.2f} s recorded "
                  f"({timing['ratio']:.2f}x; load {timing['load_s']:.2f} s, re-run {timing['rerun_s']:.2f} s, "
                  f"write {timing['write_s']:.2f} s).", ""]
    return "\n".join(lines)


# -------------------------------------------------------------------------------------- compare


def _bag_metrics(bag: str | Path) -> tuple[rp.Series, dict[str, Any]]:
    """Report metrics of one bag; a replay bag is measured on its replayed estimates."""
    run = bd.load_run(bag, bd.REPORT_REQUIRED + bd.REPORT_OPTIONAL + (REPLAY_ENVIRONMENT,),
                      required=bd.REPORT_REQUIRED, keep_messages=(), columnar=True)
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


__all__ = ["DOB_MODES", "JOINT_ACCEL_CMD", "REPLAY_ACTUATOR", "REPLAY_DOB", "REPLAY_ENVIRONMENT",
           "REPLAY_REQUIRED", "REPLAY_TOPICS", "REPLAY_WRENCH", "ReplayError", "compare", "replay", "replay_params"]


# ------------------------------------------------------------------------------------------ CLI


def _fail(command: str, exc: BaseException) -> int:
    import sys
    print(f"quadmanip {command}: {exc}", file=sys.stderr)
    return 2


def add_replay_parser(sub: Any) -> None:
    p = sub.add_parser("replay", help="re-run the contact estimator (and the DOb) over a recorded bag",
                       description="Re-run the FTRLS estimator over BAG's measurements and DOb outputs and, "
                       f"where BAG has {JOINT_ACCEL_CMD}, the DOb stage; write a new bag (originals + "
                       "/quadmanip/replay/... topics) and comparison.md/json.")
    p.add_argument("bag", metavar="BAG", help="the bag directory")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override an estimation.*, control.dob.* or control.attitude.* parameter (repeatable)")
    p.add_argument("--dob", choices=DOB_MODES, default="recorded",
                   help="which DOb outputs the estimator gets: the recorded ones (default; the DOb re-run is "
                   "only compared), the re-run DOb's, or off (no DOb re-run)")
    p.add_argument("--out", metavar="DIR", help="the new bag directory (default: BAG-replay)")
    p.set_defaults(func=replay_command)


def replay_command(args: Any) -> int:
    try:
        c = replay(args.bag, args.sets, args.out, dob=getattr(args, "dob", "recorded"))
    except (BagError, OSError, ValueError) as exc:
        return _fail("replay", exc)
    diff = c.get("replayed_vs_recorded") or {}
    worst = max((v for v in (diff.get("contact_wrench") or {}).values() if v is not None), default=None)
    t = c["timing"]
    print(f"replay written to {c['replay_bag']}: {c['ticks']} ticks in {t['total_s']:.2f} s "
          f"({t['ratio']:.2f}x the recorded {t['recorded_s']:.1f} s); "
          f"identical to the recorded estimates: {c['identical']}"
          + (f" (max |dF_e_hat| {worst:.3g})" if worst is not None else ""))
    d = c.get("dob") or {}
    if d.get("rerun"):
        print(f"DOb re-run (estimator fed the {d['estimator_input']} outputs): identical to the recorded "
              f"outputs: {d['identical']}" + (f"; {d['note']}" if d.get("note") else ""))
    else:
        print(d.get("note") or "the DOb was not re-run")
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
