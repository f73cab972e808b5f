"""A small synthetic run bag (BagWriter + rclpy serialisation) whose errors are known by construction.

5 s at 1 kHz (ticks 0..4999, t = k dt). The contact-wrench estimate is the truth plus ``WRENCH_ERR``:
1 N(m) e^-t before 3 s, then ``WRENCH_AMPLITUDE[axis] * sin(2 pi t + axis)`` -- some axes inside the
paper's bounds, some outside. The true end-effector pose is the reference plus a 1e-3 7 Hz ripple;
after the step at ``STEP_S`` (scenario.yaml) theta gets a decaying bump (recovers) and phi a lasting
offset (does not recover). Measurement ticks ``MEAS_GAP`` and reference tick 2000 are left out.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from rclpy.serialization import serialize_message

from quadmanip_bringup.bagfile import BagWriter
from quadmanip_bringup.scenario import dump_params_file
from quadmanip_model.params import default_params_path, load_param_tree
from quadmanip_msgs.msg import ActuatorCommand, EnvironmentEstimate, GroundTruth, Measurement, TaskReference

N = 5000
DT = 1e-3
STEP_S = 2.5
WRENCH_AMPLITUDE = np.array([0.02, 0.04, 0.004, 0.001, 0.008, 0.005])   # y and theta above the bounds
MEAS_GAP = range(1000, 1005)
REF_GAP = (2000,)

NS = "/quadmanip"
T_MEAS, T_GT, T_REF, T_ENV = (f"{NS}/sim/measurement", f"{NS}/sim/ground_truth", f"{NS}/reference",
                              f"{NS}/estimation/environment")
T_CMD, T_WTRUE, T_DIAG = f"{NS}/control/actuator_cmd", f"{NS}/sim/contact_wrench_true", "/diagnostics"
TYPES = {T_MEAS: "quadmanip_msgs/msg/Measurement", T_GT: "quadmanip_msgs/msg/GroundTruth",
         T_REF: "quadmanip_msgs/msg/TaskReference", T_ENV: "quadmanip_msgs/msg/EnvironmentEstimate",
         T_CMD: "quadmanip_msgs/msg/ActuatorCommand", T_WTRUE: "geometry_msgs/msg/WrenchStamped",
         T_DIAG: "diagnostic_msgs/msg/DiagnosticArray"}


def signals(amplitude: np.ndarray = WRENCH_AMPLITUDE) -> dict[str, np.ndarray]:
    t = np.arange(N) * DT
    ref = np.column_stack([0.15 * np.cos(0.2 * np.pi * t), 0.15 * np.sin(0.2 * np.pi * t), 1.0 + 0.01 * t,
                           0.1 * np.sin(t), 0.05 * np.sin(0.5 * t), -0.05 * np.sin(0.5 * t)])
    track = np.column_stack([1e-3 * np.sin(2 * np.pi * 7 * t + i) for i in range(6)])
    after = t >= STEP_S
    track[after, 4] += 0.02 * np.exp(-(t[after] - STEP_S) / 0.1)
    track[after, 5] += 0.01
    chi = ref + track
    f_true = 0.1 * chi + 0.01 * np.gradient(chi, DT, axis=0)
    err = np.where((t < 3.0)[:, None], np.exp(-t)[:, None] * np.ones(6),
                   amplitude * np.sin(2 * np.pi * t[:, None] + np.arange(6)))
    return {"t": t, "ref": ref, "chi": chi, "f_true": f_true, "f_hat": f_true + err,
            "eta": 0.8 + 0.2 * np.exp(-t), "stiffness": 0.1 + 0.05 * np.exp(-t)[:, None] * np.ones(6)}


def _stamp(msg, k: int) -> None:
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * 1_000_000, 10**9)
    msg.header.frame_id = "world"


def _wrench(k: int, w: np.ndarray) -> WrenchStamped:
    m = WrenchStamped()
    _stamp(m, k)
    (m.wrench.force.x, m.wrench.force.y, m.wrench.force.z,
     m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z) = (float(v) for v in w)
    return m


def messages(*, ground_truth: bool = True, skip: Iterable[str] = (), ticks: int = N,
             amplitude: np.ndarray = WRENCH_AMPLITUDE) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time ns, CDR bytes) of the synthetic run, in tick order."""
    s = signals(amplitude)
    skip = set(skip) | (set() if ground_truth else {T_GT, T_WTRUE})
    for k in range(ticks):
        out: list[tuple[str, object]] = []
        q = np.zeros(8)
        q[0:3] = s["ref"][k, 0:3] + [0.0, 0.0, 0.2]
        q[3] = s["ref"][k, 3]
        if k not in MEAS_GAP:
            out.append((T_MEAS, Measurement(q=q, tick=k)))
        out.append((T_GT, GroundTruth(tick=k, q=q, chi_e=s["chi"][k], contact_wrench=s["f_true"][k],
                                      chi_e_ref=np.full(6, np.nan))))
        out.append((T_WTRUE, _wrench(k, s["f_true"][k])))
        if k not in REF_GAP:
            out.append((T_REF, TaskReference(tick=k, chi=s["ref"][k])))
        out.append((T_ENV, EnvironmentEstimate(
            tick=k, contact_wrench=s["f_hat"][k], stiffness=s["stiffness"][k], damping=np.full(6, 0.01),
            forgetting_factor=float(s["eta"][k]), residual_norm=0.5, skipped_updates=0, status=0)))
        out.append((T_CMD, ActuatorCommand(tick=k, u=np.full(6, 2.5), status=4 if k < 10 else 0)))
        if k % 1000 == 0:
            out.append((T_DIAG, DiagnosticArray(status=[DiagnosticStatus(
                level=DiagnosticStatus.WARN if k == 2000 else DiagnosticStatus.OK, name="plant",
                message=f"tick {k}")])))
        for topic, msg in out:
            if topic not in skip:
                _stamp(msg, k)
                yield topic, k * 1_000_000, serialize_message(msg)


def write_run_files(path: Path, ticks: int = N) -> None:
    (path / "params.yaml").write_text(dump_params_file(load_param_tree(default_params_path())))
    (path / "scenario.yaml").write_text(yaml.safe_dump({
        "name": "synthetic", "duration": ticks * DT, "seed": 7,
        "plant": {"events": [{"time": STEP_S, "kind": "uncertainty", "inertia_scale": 1.1,
                              "actuator_scale": 0.9}]}}))
    (path / "run.json").write_text('{"engine": "synthetic", "seed": 7}\n')


def write_run(path: Path, *, ground_truth: bool = True, skip: Iterable[str] = (), run_files: bool = True,
              ticks: int = N, amplitude: np.ndarray = WRENCH_AMPLITUDE) -> Path:
    skip = set(skip) | (set() if ground_truth else {T_GT, T_WTRUE})
    with BagWriter(path) as w:
        for name, type_name in TYPES.items():
            if name not in skip:
                w.add_topic(name, type_name)
        for topic, log, raw in messages(skip=skip, ticks=ticks, amplitude=amplitude):
            w.write(topic, raw, log)
    if run_files:
        write_run_files(path, ticks)
    return path


@pytest.fixture(scope="session")
def synthetic_bag(tmp_path_factory) -> Path:
    return write_run(tmp_path_factory.mktemp("bags") / "synthetic")


@pytest.fixture(scope="session")
def synthetic_bag_no_truth(tmp_path_factory) -> Path:
    return write_run(tmp_path_factory.mktemp("bags") / "flight", ground_truth=False, run_files=False)


@pytest.fixture(scope="session")
def synth():
    """This module: the constants, signals(), messages(), write_run() of the synthetic run."""
    return sys.modules[__name__]
