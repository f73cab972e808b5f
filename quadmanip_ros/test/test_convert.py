"""The fills of quadmanip_ros.convert write into the message's own arrays (its slots) instead of going
through rosidl's setters: the message they give is the one the setters give, byte for byte (the
nodes and the in-process engine must write the same bytes), whatever was in it before, and it shares
no array with its inputs."""
from __future__ import annotations

import types

import numpy as np
import pytest
from geometry_msgs.msg import WrenchStamped
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock

from quadmanip_msgs.msg import (ActuatorCommand, DObOutput, EnvironmentEstimate, GroundTruth, JointAccelCommand,
                                Measurement, TaskReference)
from quadmanip_ros import convert
from quadmanip_ros.cdr import fast_serialize
from quadmanip_ros.stamps import set_stamp, stamp_ns


def _setter_stamp(stamp, ns):
    stamp.sec, stamp.nanosec = divmod(ns, 1_000_000_000)


def _header(msg, tick, ns):
    _setter_stamp(msg.header.stamp, ns)
    msg.header.frame_id = convert.FRAME
    msg.tick = tick


# the fills as they were, through the public setters: the reference
def _ref_measurement(msg, tick, ns, q):
    _header(msg, tick, ns)
    msg.q = q
    return msg


def _ref_ground_truth(msg, tick, ns, tr, chi_e_ref=None):
    _header(msg, tick, ns)
    msg.q, msg.dq, msg.ddq = tr.q, tr.dq, tr.ddq
    msg.chi_e, msg.dchi_e = tr.chi_e, tr.dchi_e
    msg.chi_e_ref = np.full(6, np.nan) if chi_e_ref is None else chi_e_ref
    msg.contact_wrench, msg.wind_force, msg.u_applied = tr.F_e, tr.F_w, tr.u_applied
    return msg


def _ref_reference(msg, tick, ns, chi, dchi, ddchi):
    _header(msg, tick, ns)
    msg.chi, msg.dchi, msg.ddchi = chi, dchi, ddchi
    return msg


def _ref_joint_accel(msg, tick, ns, ddzeta, ddchi, smin, status):
    _header(msg, tick, ns)
    msg.ddzeta_des, msg.ddchi_des = ddzeta, ddchi
    msg.jacobian_sigma_min, msg.status = float(smin), int(status)
    return msg


def _ref_actuator(msg, tick, ns, u, status):
    _header(msg, tick, ns)
    msg.u, msg.status = u, int(status)
    return msg


def _ref_dob_output(msg, tick, ns, tau, tau_dis, ddq_des, sigma_ref, status):
    _header(msg, tick, ns)
    msg.tau, msg.tau_dis_hat, msg.ddq_des, msg.sigma_ref = tau, tau_dis, ddq_des, sigma_ref
    msg.status = int(status)
    return msg


def _ref_environment(msg, tick, ns, F, S, D, wind, eta, res, skipped, status):
    _header(msg, tick, ns)
    msg.contact_wrench, msg.stiffness, msg.damping, msg.wind = F, S, D, wind
    msg.forgetting_factor, msg.residual_norm = float(eta), float(res)
    msg.skipped_updates, msg.status = int(skipped), int(status)
    return msg


def _cases(rng):
    r = lambda n: rng.normal(size=n) * 10.0 ** rng.integers(-3, 4)      # noqa: E731
    tr = types.SimpleNamespace(q=r(8), dq=r(8), ddq=r(8), chi_e=r(6), dchi_e=r(6), F_e=r(6), F_w=r(3),
                               u_applied=r(6))
    tick = int(rng.integers(0, 10**6))
    ns = tick * 1_000_000 + int(rng.integers(0, 10**6))
    return [
        (Measurement, convert.measurement, _ref_measurement, (tick, ns, r(8))),
        (GroundTruth, convert.ground_truth, _ref_ground_truth, (tick, ns, tr)),
        (GroundTruth, convert.ground_truth, _ref_ground_truth, (tick, ns, tr, r(6))),
        (TaskReference, convert.reference, _ref_reference, (tick, ns, r(6), r(6), r(6))),
        (JointAccelCommand, convert.joint_accel, _ref_joint_accel, (tick, ns, r(6), r(6), 0.25, 5)),
        (ActuatorCommand, convert.actuator, _ref_actuator, (tick, ns, r(6), 3)),
        (DObOutput, convert.dob_output, _ref_dob_output, (tick, ns, r(8), r(8), r(8), r(2), 1)),
        (EnvironmentEstimate, convert.environment, _ref_environment,
         (tick, ns, r(6), r(6), r(6), r(4), 0.99, 1e-3, 7, 2)),
    ]


@pytest.mark.parametrize("seed", range(5))
def test_fills_write_the_bytes_the_setters_write(seed):
    rng = np.random.default_rng(seed)
    before = _cases(np.random.default_rng(seed + 100))
    for (cls, fill, ref, args), (_, _, _, old) in zip(_cases(rng), before):
        msg = fill(cls(), *old)                 # filled before with other values (the nodes refill one)
        got, want = fill(msg, *args), ref(cls(), *args)
        assert got is msg
        # byte for byte through the CDR writer (rclpy's serializer leaves its padding bytes as they were
        # in memory; rosidl's == has NaN != NaN), also after a round trip through rclpy
        want_bytes = fast_serialize(want)
        assert fast_serialize(got) == want_bytes, cls.__name__
        assert fast_serialize(deserialize_message(serialize_message(got), cls)) == want_bytes, cls.__name__
        inputs = [a for a in args if isinstance(a, np.ndarray)]
        if isinstance(args[2], types.SimpleNamespace):     # the ground truth's arrays
            inputs += list(vars(args[2]).values())
        for slot in cls.__slots__:              # no array shared with the inputs
            v = getattr(got, slot)
            if isinstance(v, np.ndarray):
                assert v.dtype == np.float64
                assert not any(np.shares_memory(v, a) for a in inputs), slot


def test_a_refill_changes_every_field_and_leaves_earlier_copies_alone():
    """The nodes refill one message a tick; a message copied from it before (local delivery's clone)
    or the arrays it was filled from must not change."""
    from quadmanip_ros.localbus import clone
    rng = np.random.default_rng(7)
    msg = DObOutput()
    a = [rng.normal(size=8), rng.normal(size=8), rng.normal(size=8), rng.normal(size=2)]
    convert.dob_output(msg, 1, 1_000_000, *a, 0)
    kept = clone(msg)
    inputs = [x.copy() for x in a]
    b = [rng.normal(size=8), rng.normal(size=8), rng.normal(size=8), rng.normal(size=2)]
    convert.dob_output(msg, 2, 2_000_000, *b, 4)
    assert fast_serialize(msg) == fast_serialize(_ref_dob_output(DObOutput(), 2, 2_000_000, *b, 4))
    assert fast_serialize(kept) == fast_serialize(_ref_dob_output(DObOutput(), 1, 1_000_000, *inputs, 0))
    assert all(np.array_equal(x, y) for x, y in zip(a, inputs))


def test_lists_and_integer_arrays_are_taken_as_float64_and_a_wrong_length_raises():
    msg = Measurement()
    convert.measurement(msg, 3, 3_000_000, [1, 2, 3, 4, 5, 6, 7, 8])
    assert msg.q.dtype == np.float64 and msg.q.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
    assert fast_serialize(msg) == fast_serialize(_ref_measurement(Measurement(), 3, 3_000_000,
                                                                  np.arange(1.0, 9.0)))
    with pytest.raises(ValueError):
        convert.measurement(msg, 4, 4_000_000, np.zeros(7))
    with pytest.raises(ValueError):
        convert.actuator(ActuatorCommand(), 4, 4_000_000, np.zeros(8), 0)


@pytest.mark.parametrize("ns", [0, 1, 999_999_999, 1_000_000_000, 1_797_953_427_736_104_518, 2**31 * 10**9 - 1])
def test_set_stamp_round_trips_and_matches_the_setters(ns):
    a, b = Clock(), Clock()
    set_stamp(a.clock, ns)
    _setter_stamp(b.clock, ns)
    assert stamp_ns(a.clock) == ns
    assert (a.clock.sec, a.clock.nanosec) == (b.clock.sec, b.clock.nanosec)
    assert fast_serialize(a) == fast_serialize(b) and a == b
    w = convert.wrench(WrenchStamped(), ns, np.arange(6.0))
    assert stamp_ns(w.header.stamp) == ns
