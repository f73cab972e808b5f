"""Re-run the DOb stage and the contact estimator over recorded arrays, tick by tick. No I/O, no rclpy.

The order is the in-process engine's (engine.py, steps 4 and 5 of a tick) and the nodes': for tick k,
``DObStage.step(q_k, ddzeta_des_k)`` (reset to rest with the gravity G(q) as disturbance estimate on
the first tick, as the DOb node does at tick 0), then ``ContactEstimator.step(q_k, tau_k,
tau_dis_hat_k)`` fed either the recorded DOb outputs (``estimator_input="recorded"``) or the
re-run ones (``"replay"``).

With ``estimator_input="recorded"`` the two re-runs are independent; given ``parallel`` (and a
``fork`` start method) the DOb loop runs in a forked child process while this one runs the
estimator, and its arrays come back through a pipe (same code, same libraries: the same bits). If the
child cannot be started, fails or dies, the DOb loop runs here after all.

The status of a re-run DOb output is the DOb node's: the stage's own ``status`` bits with the
propagated bits of the joint-acceleration command's status (``quadmanip_model.supervision``).
"""
from __future__ import annotations

import multiprocessing
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

__all__ = ["DObResult", "EstimateResult", "Inputs", "Result", "rerun"]



@dataclass
class Inputs:
    """Rows in tick order, one per tick (no gaps)."""

    ticks: np.ndarray                   # (N,) int64
    q: np.ndarray                       # (N, 8) measured q
    tau: np.ndarray | None = None       # (N, 8) recorded DOb tau (None: not in the bag)
    tau_dis_hat: np.ndarray | None = None
    ddzeta_des: np.ndarray | None = None  # (N, 6) recorded impedance output (None: DOb not re-run)
    accel_status: np.ndarray | None = None  # (N,) status of the recorded joint-acceleration commands


@dataclass
class DObResult:
    u: np.ndarray                       # (N, 6)
    tau: np.ndarray                     # (N, 8)
    tau_dis_hat: np.ndarray             # (N, 8)
    ddq_des: np.ndarray                 # (N, 8): zeta part the input, sigma part eq:K_sig
    sigma_ref: np.ndarray               # (N, 2)
    status: np.ndarray                  # (N,) int64, as the DOb node sets it (module docstring)


@dataclass
class EstimateResult:
    contact_wrench: np.ndarray          # (N, 6)
    stiffness: np.ndarray
    damping: np.ndarray
    wind: np.ndarray                    # (N, n_w)
    forgetting_factor: np.ndarray       # (N,)
    residual_norm: np.ndarray
    skipped: np.ndarray                 # (N,) int64
    status: np.ndarray                  # (N,) int64: 0 accepted, 1 not

    def fields(self) -> dict[str, np.ndarray]:
        return dict(self.__dict__)


@dataclass
class Result:
    estimate: EstimateResult
    dob: DObResult | None               # None: the DOb stage was not re-run
    dob_in_child: bool = False          # the DOb loop ran in a child process, beside the estimator


PARALLEL_MIN_TICKS = 2000   # below this a child process costs more than it saves


def _estimate_arrays(n: int, n_w: int) -> EstimateResult:
    return EstimateResult(np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6)), np.empty((n, n_w)),
                          np.empty(n), np.empty(n), np.empty(n, np.int64), np.empty(n, np.int64))


def _dob_arrays(n: int, ddzeta_des: np.ndarray) -> DObResult:
    from quadmanip_model.kinematics import ZETA_IDX
    d = DObResult(np.empty((n, 6)), np.empty((n, 8)), np.empty((n, 8)), np.empty((n, 8)), np.empty((n, 2)),
                  np.empty(n, np.int64))
    d.ddq_des[:, ZETA_IDX] = ddzeta_des
    return d


def rerun(params: Any, inputs: Inputs, *, dob: bool, estimator_input: str = "recorded",
          parallel: bool = True) -> Result:
    """Run the cores over ``inputs``. ``dob``: re-run the DOb stage (needs ``ddzeta_des``);
    ``estimator_input``: "recorded" (needs ``tau``) or "replay" (needs ``dob``); ``parallel``: the
    DOb loop in a child process when the two are independent (module docstring)."""
    from quadmanip_estimation.estimator import ContactEstimator

    if estimator_input not in ("recorded", "replay"):
        raise ValueError(f"estimator_input {estimator_input!r}: 'recorded' or 'replay'")
    if dob and inputs.ddzeta_des is None:
        raise ValueError("the DOb re-run needs ddzeta_des")
    if estimator_input == "replay" and not dob:
        raise ValueError("estimator_input 'replay' needs the DOb re-run")
    if estimator_input == "recorded" and inputs.tau is None:
        raise ValueError("estimator_input 'recorded' needs the recorded tau")
    n = int(inputs.ticks.shape[0])
    q = np.ascontiguousarray(inputs.q, dtype=np.float64)
    est = ContactEstimator(params)
    ctrl = None
    if dob:
        from quadmanip_control.controller import Controller
        ctrl = Controller(params)       # the DOb node builds it the same way (eq:gi_gv checked here)
    if estimator_input == "replay":
        return _fused(ctrl, est, q, inputs)
    tau = np.ascontiguousarray(inputs.tau, dtype=np.float64)
    dis = np.ascontiguousarray(inputs.tau_dis_hat if inputs.tau_dis_hat is not None else np.zeros_like(tau))
    if ctrl is None:
        return Result(_estimator_loop(est, q, tau, dis), None)
    job = (lambda: _dob_loop(ctrl, q, inputs))
    child = _Child.start(job) if parallel and n >= PARALLEL_MIN_TICKS else None
    e = _estimator_loop(est, q, tau, dis)
    d = child.result() if child is not None else None
    return Result(e, d, True) if d is not None else Result(e, job())


def _estimator_loop(est: Any, q: np.ndarray, tau: np.ndarray, dis: np.ndarray) -> EstimateResult:
    n = q.shape[0]
    e = _estimate_arrays(n, int(est.wind.size))
    cw, st, dp, wd, ff, rn, sk, ss = (e.contact_wrench, e.stiffness, e.damping, e.wind, e.forgetting_factor,
                                      e.residual_norm, e.skipped, e.status)
    for i in range(n):
        cw[i] = est.step(q[i], tau[i], dis[i])
        st[i] = est.stiffness
        dp[i] = est.damping
        wd[i] = est.wind
        ff[i] = est.forgetting_factor
        rn[i] = est.residual_norm
        sk[i] = est.skipped
        ss[i] = 0 if est.accepted else 1
    return e


def _dob_loop(ctrl: Any, q: np.ndarray, inputs: Inputs) -> DObResult:
    n = q.shape[0]
    stage = ctrl.dob
    dd = np.ascontiguousarray(inputs.ddzeta_des, dtype=np.float64)
    d = _dob_arrays(n, dd)
    if n:
        stage.reset(q[0], ctrl.dynamics.gravity(q[0]))
    for i in range(n):
        _dob_tick(stage, q[i], dd[i], d, i)
    _propagate(d, inputs)
    return d


def _fused(ctrl: Any, est: Any, q: np.ndarray, inputs: Inputs) -> Result:
    """DOb then estimator on every tick, the estimator fed the re-run DOb's outputs (the engine's tick)."""
    n = q.shape[0]
    stage = ctrl.dob
    dd = np.ascontiguousarray(inputs.ddzeta_des, dtype=np.float64)
    d = _dob_arrays(n, dd)
    e = _estimate_arrays(n, int(est.wind.size))
    cw, st, dp, wd, ff, rn, sk, ss = (e.contact_wrench, e.stiffness, e.damping, e.wind, e.forgetting_factor,
                                      e.residual_norm, e.skipped, e.status)
    if n:
        stage.reset(q[0], ctrl.dynamics.gravity(q[0]))
    for i in range(n):
        tau, dis = _dob_tick(stage, q[i], dd[i], d, i)
        cw[i] = est.step(q[i], tau, dis)
        st[i] = est.stiffness
        dp[i] = est.damping
        wd[i] = est.wind
        ff[i] = est.forgetting_factor
        rn[i] = est.residual_norm
        sk[i] = est.skipped
        ss[i] = 0 if est.accepted else 1
    _propagate(d, inputs)
    return Result(e, d)


def _dob_tick(stage: Any, q: np.ndarray, dd: np.ndarray, d: DObResult, i: int) -> tuple[np.ndarray, np.ndarray]:
    """One DObStage step into row i of the DOb arrays, as the DOb node fills its messages; (tau, tau_dis_hat)."""
    u, tau, dis = stage.step(q, dd)
    d.u[i] = u
    d.tau[i] = tau
    d.tau_dis_hat[i] = dis
    d.ddq_des[i, 4:6] = stage.ddsigma_des          # SIGMA_IDX = [4, 5]
    d.sigma_ref[i] = stage.sigma_r
    d.status[i] = stage.status
    return tau, dis


def _propagate(d: DObResult, inputs: Inputs) -> None:
    """OR in the command status bits the DOb node passes on."""
    if inputs.accel_status is not None:
        from quadmanip_model.supervision import STATUS_PROPAGATED
        d.status |= np.asarray(inputs.accel_status, dtype=np.int64) & int(STATUS_PROPAGATED)


class _Child:
    """A function run in a forked child process; its result comes back through a pipe."""

    def __init__(self, proc: Any, conn: Any):
        self._proc, self._conn = proc, conn

    @classmethod
    def start(cls, fn: Callable[[], Any]) -> "_Child | None":
        """None if no child can be forked here (then run ``fn`` in this process)."""
        if "fork" not in multiprocessing.get_all_start_methods():
            return None
        ctx = multiprocessing.get_context("fork")
        recv, send = ctx.Pipe(duplex=False)
        try:
            proc = ctx.Process(target=_child_main, args=(fn, send), daemon=True, name="quadmanip-replay-dob")
            proc.start()
        except OSError:
            recv.close()
            return None
        finally:
            send.close()
        return cls(proc, recv)

    def result(self) -> Any | None:
        """The child's result, or None if it failed or died (then the caller runs the job itself, so
        that an error is raised as it would be without the child)."""
        try:
            ok, value = self._conn.recv()
        except (EOFError, OSError):
            ok, value = False, None
        finally:
            self._conn.close()
            self._proc.join(timeout=10)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join()
        return value if ok else None


def _child_main(fn: Callable[[], Any], conn: Any) -> None:
    try:
        result = (True, fn())
    except BaseException:  # the parent runs fn itself and raises there
        result = (False, None)
    conn.send(result)
    conn.close()
