"""The engine's fused nominal ticks (compiled_engine.run_block) against the per-tick path: after the
same run, every attribute of every core (plant, controller stages, estimator, their filters and
counters, the noise generator's state) is bit for bit the same, and so is the run's result."""
from __future__ import annotations

import math

import numpy as np
import pytest

from quadmanip_bringup import compiled_engine
from quadmanip_bringup.engine import Engine
from quadmanip_bringup.scenario import load
from quadmanip_model import compiled

pytestmark = pytest.mark.skipif(not compiled.enabled(), reason="numba kernels off (QUADMANIP_COMPILED=0)")


@pytest.fixture(autouse=True)
def no_uninitialised_scratch(monkeypatch):
    """The cores allocate scratch buffers with np.empty; whatever memory held before would differ
    between two engines and hide nothing but noise in the comparison: zeros instead."""
    monkeypatch.setattr(np, "empty", np.zeros)
    monkeypatch.setattr(np, "empty_like", np.zeros_like)


def snapshot(obj, path="engine", seen=None, out=None) -> dict:
    """path -> a comparable value for every attribute reachable from ``obj`` through the project's
    own objects, containers and arrays (arrays by dtype, shape and bytes; floats by their bits)."""
    seen = set() if seen is None else seen
    out = {} if out is None else out
    if isinstance(obj, np.ndarray):
        out[path] = (obj.dtype.str, obj.shape, obj.tobytes())
        return out
    if isinstance(obj, np.random.Generator):
        out[path] = repr(obj.bit_generator.state)
        return out
    if isinstance(obj, float):
        out[path] = ("nan",) if math.isnan(obj) else obj.hex()
        return out
    if obj is None or isinstance(obj, (bool, int, str, np.generic)):
        out[path] = repr(obj)
        return out
    if id(obj) in seen:
        return out
    seen.add(id(obj))
    if isinstance(obj, dict):
        for k, v in obj.items():
            snapshot(v, f"{path}[{k!r}]", seen, out)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            snapshot(v, f"{path}[{i}]", seen, out)
    elif type(obj).__module__.startswith("quadmanip") and hasattr(obj, "__dict__"):
        for k, v in vars(obj).items():
            if not callable(v) or isinstance(v, np.ndarray):
                snapshot(v, f"{path}.{k}", seen, out)
    return out


def cores(eng: Engine) -> dict:
    return {"plant": eng.plant, "ctrl": eng.ctrl, "estimator": eng.estimator}


def fly(overrides, fused: bool, ticks: int | None = None, **kw):
    eng = Engine(load("paper", overrides))
    res = eng.run(ticks=ticks, fused=fused, **kw)
    return eng, res


def assert_same(a: Engine, ra, b: Engine, rb) -> None:
    sa, sb = snapshot(cores(a)), snapshot(cores(b))
    assert sa.keys() == sb.keys()
    differ = [k for k in sa if sa[k] != sb[k]]
    assert not differ, f"{len(differ)} attributes differ, e.g. {differ[:8]}"
    assert len(sa) > 500                    # the walk reached the cores' insides
    assert ra.faults == rb.faults and ra.ticks == rb.ticks


def test_fused_run_equals_the_per_tick_run_across_an_event():
    # the paper's uncertainty step moved to 0.6 s: a block must end at the event's tick; past the
    # estimator's 2 s warm-up, so that the FTRLS updates (and swaps its information matrices)
    ov = ["duration=2.6", "plant.events=[{time: 0.6, kind: uncertainty, inertia_scale: 1.1, actuator_scale: 0.9}]"]
    a, ra = fly(ov, fused=False)
    b, rb = fly(ov, fused=True)
    assert ra.fused_ticks == 0 and rb.fused_ticks == 2599      # all but tick 0
    assert b.plant.inertia_scale == 1.1
    assert a.estimator.ftrls.updates > 100
    assert_same(a, ra, b, rb)


def test_fused_blocks_of_any_length_give_the_same_run(monkeypatch):
    ov = ["duration=0.8"]
    a, ra = fly(ov, fused=False)
    monkeypatch.setattr(compiled_engine.FusedTicks, "BLOCK", 7)
    calls = []
    b, rb = fly(ov, fused=True, progress=lambda k, n, w: calls.append(k))
    assert rb.fused_ticks == 799 and calls[-1] == 800
    assert_same(a, ra, b, rb)


def test_fused_switching_contact_refines_the_same_ticks():
    # a unilateral wall the helix runs into and leaves: contact switches inside ticks (refined)
    ov = ["duration=5.0", "wind.enabled=false", "environment.kind=surface",
          "environment.surface.point=[-0.08, 0.0, 0.0]", "environment.surface.normal=[1.0, 0.0, 0.0]",
          "environment.surface.stiffness=200.0", "environment.surface.damping=2.0"]
    a, ra = fly(ov, fused=False)
    b, rb = fly(ov, fused=True)
    assert a.plant.refined_ticks > 0, "the wall was never touched: the test does not exercise switching"
    assert rb.fused_ticks > 0
    assert_same(a, ra, b, rb)


def test_a_non_finite_measurement_goes_to_the_per_tick_path():
    # infinite noise on theta2 from tick 1 on: every measurement is repaired by the stages' NaN
    # policy (Python), so the fused block stops before each tick and hands it over
    def spoil(eng):
        eng.plant.sensor.std[7] = math.inf
        return eng
    ov = ["duration=0.3"]
    a = spoil(Engine(load("paper", ov)))
    ra = a.run(fused=False)
    b = spoil(Engine(load("paper", ov)))
    rb = b.run(fused=True)
    assert ra.faults["impedance"] > 0                 # the NaN policy did act
    assert rb.fused_ticks == 0
    assert_same(a, ra, b, rb)


def test_a_block_stopped_early_rewinds_the_noise_and_resumes(monkeypatch):
    # every block pretends its input check failed after at most 37 ticks: the generator is rewound
    # to what those ticks drew, the next tick runs per tick, then fused again
    real = compiled_engine.run_block
    stops = []

    def short(n, k0, dt, z, *rest):
        stop = rest[-1]
        if stops and stops[-1] == k0:         # the tick that "failed": before it, as the kernel does
            stop[0], stop[1] = compiled_engine.STOP_INPUT, k0
            return 0
        m = min(n, 37)
        done = real(m, k0, dt, z[:m], *rest)
        if done == m and m < n:
            stop[0], stop[1] = compiled_engine.STOP_INPUT, k0 + m
            stops.append(k0 + m)
        return done
    ov = ["duration=0.6"]
    a, ra = fly(ov, fused=False)
    monkeypatch.setattr(compiled_engine, "run_block", short)
    b, rb = fly(ov, fused=True)
    assert len(stops) > 5
    assert rb.fused_ticks == 599 - len(stops)
    assert_same(a, ra, b, rb)


def test_no_fusion_when_recording_or_with_a_callback_or_outages(tmp_path):
    from quadmanip_bringup.bagfile import BagWriter
    ov = ["duration=0.2"]
    _, r1 = fly(ov, fused=True, on_tick=lambda k, d: None)
    _, r2 = fly(ov, fused=True, outages={"estimator": (0.1, None)})
    writer = BagWriter(tmp_path / "rec")
    try:
        r3 = Engine(load("paper", ov), writer).run(fused=True)
    finally:
        writer.close()
    assert r1.fused_ticks == 0 and r2.fused_ticks == 0 and r3.fused_ticks == 0
    assert sum(r3.counts.values()) > 0


def test_a_diverging_flight_raises_the_plants_error_at_the_same_tick(monkeypatch):
    # a contact a million times stiffer at 0.3 s: the explicit RK4 at 1 ms blows up within ticks
    ov = ["duration=1.0", "plant.events=[{time: 0.3, kind: environment, stiffness: [1e9, 1e9, 1e9, 1e9, 1e9, 1e9]}]"]
    real, reasons = compiled_engine.run_block, []

    def watched(*args):
        done = real(*args)
        reasons.append(int(args[-1][0]))
        return done
    monkeypatch.setattr(compiled_engine, "run_block", watched)
    seen = {}
    for fused in (False, True):
        eng = Engine(load("paper", ov))
        with pytest.raises(FloatingPointError) as err:
            eng.run(fused=fused)
        seen[fused] = (str(err.value), eng.plant.tick, snapshot(cores(eng)))
    assert reasons[-1] in (compiled_engine.DIVERGED, compiled_engine.TUMBLED)     # found inside a block
    assert seen[True][0] == seen[False][0]
    assert seen[True][1] == seen[False][1] > 300
    differ = [k for k in seen[False][2] if seen[False][2][k] != seen[True][2].get(k)]
    assert not differ, f"{len(differ)} attributes differ, e.g. {differ[:8]}"
