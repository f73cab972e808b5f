"""load_run: arrays per topic, decoding through rclpy and from the embedded schemas alike, run files."""
from __future__ import annotations

import numpy as np
import pytest

from quadmanip_bringup.bagdata import BagError, load_run


def test_arrays_per_topic(synthetic_bag, synth):
    run = load_run(synthetic_bag)
    gt = run[synth.T_GT]
    assert gt["chi_e"].shape == (synth.N, 6) and gt["q"].shape == (synth.N, 8)
    np.testing.assert_array_equal(gt.tick, np.arange(synth.N))
    np.testing.assert_array_equal(gt.t, np.arange(synth.N) * 1_000_000 / 1e9)
    np.testing.assert_array_equal(gt["chi_e"], synth.signals()["chi"])
    assert gt.decoder == "rclpy" and not gt.tick_from_stamp
    w = run[synth.T_WTRUE]
    assert w.tick_from_stamp and w.wrench().shape == (synth.N, 6)
    np.testing.assert_array_equal(w.tick, np.arange(synth.N))
    assert len(run[synth.T_DIAG].messages) == 5
    assert run.scenario["name"] == "synthetic" and run.run["engine"] == "synthetic"
    assert run.params["sensors"]["rate"] == 1000.0 and run.dt == 1e-3
    with pytest.raises(BagError, match="no numeric field 'chi'"):
        gt["chi"]


def test_schema_decoding_equals_rclpy(synthetic_bag, synth):
    topics = [synth.T_GT, synth.T_WTRUE, synth.T_ENV]
    a = load_run(synthetic_bag, topics)
    b = load_run(synthetic_bag, topics, force_schema=True)
    for t in topics:
        assert b[t].decoder == "schema"
        assert sorted(a[t].fields) == sorted(b[t].fields)
        for name in a[t].fields:
            np.testing.assert_array_equal(a[t].fields[name], b[t].fields[name], err_msg=f"{t} {name}")
        np.testing.assert_array_equal(a[t].tick, b[t].tick)


def test_required_topic_missing_or_wrong(synthetic_bag_no_truth, synth):
    with pytest.raises(BagError, match=r"/quadmanip/sim/ground_truth \(quadmanip_msgs/msg/GroundTruth\) is missing"):
        load_run(synthetic_bag_no_truth, required=[synth.T_GT])
