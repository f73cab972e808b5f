"""TickJoin releases each tick exactly once, in order, whatever the arrival order."""
import numpy as np

from quadmanip_ros.tickbuffer import TickJoin


def test_join_in_any_order_with_previous_tick_input():
    j = TickJoin(["meas", "est"], offsets={"est": -1})
    rng = np.random.default_rng(0)
    events = [("meas", k) for k in range(50)] + [("est", k) for k in range(49)]
    order = rng.permutation(len(events))
    out = []
    for i in order:
        name, k = events[i]
        j.put(name, k, (name, k))
        out.extend(j.ready())
    assert [k for k, _ in out] == list(range(50))
    assert out[0][1]["est"] is None
    for k, got in out[1:]:
        assert got["meas"] == ("meas", k) and got["est"] == ("est", k - 1)


def test_stale_inputs_are_counted_not_used():
    j = TickJoin(["a"])
    j.put("a", 0, "x")
    assert [k for k, _ in j.ready()] == [0]
    j.put("a", 0, "late duplicate")
    assert j.dropped_stale == 1 and list(j.ready()) == []
