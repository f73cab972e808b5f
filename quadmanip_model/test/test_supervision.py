"""InputGuard and Watchdog: the rejection policy and the latched timeout (quadmanip_model.supervision)."""
import math

import numpy as np
import pytest

from quadmanip_model.supervision import InputGuard, Watchdog


def test_guard_rejects_by_reason_and_counts_add_up():
    g = InputGuard("meas", {"q": 100.0})
    cases = [(0, [0.0] * 8, None), (1, [np.nan] + [0.0] * 7, "nonfinite"), (1, [np.inf] * 8, "nonfinite"),
             (1, [1e3] + [0.0] * 7, "magnitude"), (1, [99.0] * 8, None), (1, [0.0] * 8, "out_of_order"),
             (0, [0.0] * 8, "out_of_order"), (5, [-100.0] * 8, None)]
    for tick, q, want in cases:
        assert g.check(tick, q=q) == want
    assert g.received == len(cases)
    assert g.accepted + g.rejected_total == g.received
    assert g.rejected == {"nonfinite": 2, "magnitude": 1, "out_of_order": 2}
    assert g.last_tick == 5


def test_guard_rejected_message_does_not_advance_the_tick():
    g = InputGuard("acc")
    assert g.check(3, a=[np.nan]) == "nonfinite"
    assert g.check(3, a=[0.0]) is None  # tick 3 was never accepted, so it is still new


def test_watchdog_latches_until_fed_and_counts_trips():
    w = Watchdog("cmd", 0.05)
    assert not w.expired(10.0)  # never armed: no timeout
    w.start(0.0)
    assert not w.expired(0.05)
    assert w.expired(0.0501) and w.expired(0.2) and w.trips == 1
    w.feed(0.3)
    assert not w.tripped and not w.expired(0.34)
    assert w.expired(0.36) and w.trips == 2
    assert math.isclose(w.age(0.4), 0.1)


def test_watchdog_disabled_and_invalid_timeout():
    w = Watchdog("off", 0.0)
    w.start(0.0)
    assert not w.expired(1e9)
    with pytest.raises(ValueError, match="off2"):
        Watchdog("off2", math.nan)
