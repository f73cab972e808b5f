"""replay / compare on bags flown by the in-process engine (paper scenario, 4 s): unchanged parameters
reproduce the recorded estimates bit for bit, another forgetting gain changes them, a bag from the
rosbags Writer is accepted, a missing required topic or a corrupt bag is refused in one line; the DOb
re-run reproduces the recorded DOb outputs bit for bit, another DOb bandwidth changes them, a bag
without the joint-acceleration command replays the estimator only and says so."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message

from quadmanip_bringup import cli
from quadmanip_bringup.bagdata import ACTUATOR_CMD, DOB_OUTPUT, ENVIRONMENT_ESTIMATE, MEASUREMENT
from quadmanip_bringup.bagfile import BagError, BagReader, BagWriter
from quadmanip_bringup.engine import Engine
from quadmanip_bringup.replay import (JOINT_ACCEL_CMD, REPLAY_ACTUATOR, REPLAY_DOB, REPLAY_ENVIRONMENT, REPLAY_WRENCH,
                                     ReplayError, compare, replay)
from quadmanip_bringup.scenario import load
from quadmanip_msgs.msg import EnvironmentEstimate

FIELDS = ("contact_wrench", "stiffness", "damping", "wind", "forgetting_factor", "residual_norm")


@pytest.fixture(scope="module")
def source_bag(tmp_path_factory) -> Path:
    bag = tmp_path_factory.mktemp("src") / "paper"
    scenario = load("paper", ["duration=4"])
    writer = BagWriter(bag)
    try:
        Engine(scenario, writer).run()
    finally:
        writer.close()
    scenario.write(bag)
    return bag


@pytest.fixture(scope="module")
def replayed(source_bag, tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("rp") / "same"
    return replay(source_bag, [], out), out


def _env_bits(bag: Path, topic: str) -> dict[int, np.ndarray]:
    """tick -> float64 bit patterns (uint64) of every estimate field of the decoded message."""
    out = {}
    for _, _, raw in BagReader(bag).messages([topic]):
        m = deserialize_message(raw, EnvironmentEstimate)
        vals = np.concatenate([np.atleast_1d(np.asarray(getattr(m, f), dtype=np.float64)) for f in FIELDS])
        out[int(m.tick)] = np.concatenate([vals.view(np.uint64), [m.skipped_updates, m.status]])
    return out


def test_unchanged_parameters_reproduce_bit_for_bit(source_bag, replayed):
    comparison, out = replayed
    recorded = _env_bits(source_bag, ENVIRONMENT_ESTIMATE)
    new = _env_bits(out, REPLAY_ENVIRONMENT)
    assert len(new) == len(recorded) == 4000
    assert sorted(new) == sorted(recorded)
    for tick, bits in recorded.items():
        np.testing.assert_array_equal(new[tick], bits, err_msg=f"tick {tick}")
    assert comparison["identical"] is True
    assert all(v == 0.0 for v in comparison["replayed_vs_recorded"]["contact_wrench"].values())


def test_replay_bag_holds_originals_and_run_files(source_bag, replayed):
    _, out = replayed
    src, new = BagReader(source_bag), BagReader(out)
    for name, info in src.topics.items():
        assert new.topics[name].message_count == info.message_count
        assert new.topics[name].type_name == info.type_name
    assert new.topics[REPLAY_ENVIRONMENT].message_count == 4000
    assert new.topics[REPLAY_WRENCH].message_count == 4000
    a = [(log, raw) for _, log, raw in src.messages([MEASUREMENT])]
    b = [(log, raw) for _, log, raw in new.messages([MEASUREMENT])]
    assert a == b   # raw CDR bytes and log times copied through
    for f in ("params.yaml", "scenario.yaml", "comparison.json", "comparison.md"):
        assert (out / f).is_file()
    data = json.loads((out / "comparison.json").read_text())
    assert set(data["against_truth"]) == {"recorded", "replayed"}


def test_other_forgetting_gain_changes_the_estimates(source_bag, tmp_path):
    c = replay(source_bag, ["estimation.forgetting_gain=10000"], tmp_path / "g")
    assert c["identical"] is False
    assert max(c["replayed_vs_recorded"]["contact_wrench"].values()) > 0.0
    assert "**the estimates differ**" in (tmp_path / "g" / "comparison.md").read_text()
    assert c["overrides"] == ["estimation.forgetting_gain=10000"]


def test_override_outside_estimation_is_refused(source_bag, tmp_path):
    with pytest.raises(ReplayError, match="control.dob"):
        replay(source_bag, ["control.dob=1"], tmp_path / "x")
    with pytest.raises(ReplayError, match="no such estimation parameter"):
        replay(source_bag, ["estimation.nope=1"], tmp_path / "y")


def _copy_with_rosbags(src: Path, dst: Path, topics) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    from quadmanip_bringup.definitions import message_definition
    reader = BagReader(src)
    with Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}
        for t in topics:
            d = message_definition(reader.topics[t].type_name)
            conns[t] = writer.add_connection(t, reader.topics[t].type_name, msgdef=d.text, rihs01=d.type_hash)
        for topic, log, raw in reader.messages(topics):
            writer.write(conns[topic], log, raw)


def test_bag_from_rosbags_writer_is_accepted(source_bag, tmp_path):
    foreign = tmp_path / "foreign"
    _copy_with_rosbags(source_bag, foreign, [MEASUREMENT, DOB_OUTPUT])
    c = replay(foreign, [], tmp_path / "out")
    assert c["ticks"] == 4000
    assert c["replayed_vs_recorded"] is None   # nothing recorded to compare with; no params: defaults
    assert BagReader(tmp_path / "out").topics[REPLAY_ENVIRONMENT].message_count == 4000


def test_missing_required_topic_is_refused_by_name(source_bag, tmp_path, capsys):
    bag = tmp_path / "no_dob"
    _copy_with_rosbags(source_bag, bag, [MEASUREMENT, ENVIRONMENT_ESTIMATE])
    with pytest.raises(BagError, match="/quadmanip/control/dob"):
        replay(bag, [], tmp_path / "out")
    assert cli.main(["replay", str(bag), "--out", str(tmp_path / "out2")]) == 2
    err = capsys.readouterr().err
    assert "/quadmanip/control/dob" in err and "Traceback" not in err and err.count("\n") == 1


def test_corrupt_bag_is_one_line_exit_2(source_bag, tmp_path, capsys):
    import shutil
    bag = tmp_path / "corrupt"
    shutil.copytree(source_bag, bag)
    mcap = next(bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 4096] = bytes(4096)
    mcap.write_bytes(bytes(data))
    assert cli.main(["replay", str(bag), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("quadmanip replay:") and err.count("\n") == 1 and "Traceback" not in err


def test_cli_replay_and_compare(source_bag, tmp_path, capsys):
    out = tmp_path / "cli"
    t0 = time.perf_counter()
    assert cli.main(["replay", str(source_bag), "--set", "estimation.forgetting_gain=10000",
                     "--out", str(out)]) == 0
    print(f"replay of a 4 s bag: {time.perf_counter() - t0:.2f} s wall")   # informative, not asserted
    assert "identical to the recorded estimates: False" in capsys.readouterr().out
    cmp_dir = tmp_path / "cmp"
    assert cli.main(["compare", str(source_bag), str(out), "--out", str(cmp_dir)]) == 0
    data = json.loads((cmp_dir / "compare.json").read_text())
    assert data["b"]["estimate_topic"] == REPLAY_ENVIRONMENT
    assert data["a"]["contact_wrench"]["axes"]["psi"]["max_abs_error"] != \
        data["b"]["contact_wrench"]["axes"]["psi"]["max_abs_error"]
    for name in ("compare_contact_wrench_error.png", "compare_tracking_error.png",
                 "compare_forgetting_factor.png"):
        assert (cmp_dir / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| psi |" in (cmp_dir / "compare.md").read_text()


def test_compare_function_without_figures(source_bag, replayed, tmp_path):
    r = compare(source_bag, replayed[1], tmp_path / "c", figures=False)
    assert r["a"]["contact_wrench"]["axes"]["x"]["max_abs_error"] == \
        r["b"]["contact_wrench"]["axes"]["x"]["max_abs_error"]


# ------------------------------------------------------------------------------ the DOb re-run

def _fields_bits(bag: Path, topic: str, cls, fields) -> dict[int, np.ndarray]:
    """tick -> float64 bit patterns of ``fields`` of every message (decoded by rclpy), then its status."""
    out = {}
    for _, _, raw in BagReader(bag).messages([topic]):
        m = deserialize_message(raw, cls)
        vals = np.concatenate([np.asarray(getattr(m, f), dtype=np.float64) for f in fields])
        out[int(m.tick)] = np.concatenate([vals.view(np.uint64), [m.status]])
    return out


def test_dob_rerun_reproduces_the_recorded_dob_outputs_bit_for_bit(source_bag, replayed):
    from quadmanip_msgs.msg import ActuatorCommand, DObOutput
    comparison, out = replayed
    fields = ("tau", "tau_dis_hat", "ddq_des", "sigma_ref")
    recorded = _fields_bits(source_bag, DOB_OUTPUT, DObOutput, fields)
    new = _fields_bits(out, REPLAY_DOB, DObOutput, fields)
    assert len(new) == len(recorded) == 4000
    for tick, bits in recorded.items():
        np.testing.assert_array_equal(new[tick], bits, err_msg=f"tick {tick}")
    u_rec = _fields_bits(source_bag, ACTUATOR_CMD, ActuatorCommand, ("u",))
    u_new = _fields_bits(out, REPLAY_ACTUATOR, ActuatorCommand, ("u",))
    assert sorted(u_new) == sorted(u_rec)
    for tick, bits in u_rec.items():
        np.testing.assert_array_equal(u_new[tick], bits, err_msg=f"u, tick {tick}")
    d = comparison["dob"]
    assert d["rerun"] is True and d["identical"] is True and d["estimator_input"] == "recorded"
    assert all(v == 0.0 for v in d["replayed_vs_recorded"]["tau_dis_hat"].values())
    assert comparison["timing"]["copy"] == "chunks" and comparison["timing"]["ratio"] > 0
    assert comparison["timing"]["dob_in_child"] is True      # DOb beside the estimator, in a forked child
    assert "DOb outputs identical bit for bit" in (out / "comparison.md").read_text()


def test_dob_rerun_in_this_process_gives_the_same_bits(source_bag, replayed, tmp_path):
    from quadmanip_msgs.msg import DObOutput
    c = replay(source_bag, [], tmp_path / "seq", parallel=False)
    assert c["timing"]["dob_in_child"] is False and c["dob"]["identical"] is True
    fields = ("tau", "tau_dis_hat", "ddq_des", "sigma_ref")
    np.testing.assert_equal(_fields_bits(tmp_path / "seq", REPLAY_DOB, DObOutput, fields),
                            _fields_bits(replayed[1], REPLAY_DOB, DObOutput, fields))


def test_estimator_fed_the_rerun_dob_reproduces_the_estimates(source_bag, tmp_path):
    c = replay(source_bag, [], tmp_path / "r", dob="replay")
    assert c["identical"] is True and c["dob"]["identical"] is True and c["dob"]["estimator_input"] == "replay"
    np.testing.assert_equal(_env_bits(tmp_path / "r", REPLAY_ENVIRONMENT), _env_bits(source_bag, ENVIRONMENT_ESTIMATE))


def test_other_dob_bandwidth_changes_the_dob_outputs(source_bag, tmp_path):
    bw = "control.dob.zeta_bandwidth=[4.0, 4.0, 5.0, 10.0, 20.0, 20.0]"
    c = replay(source_bag, [bw], tmp_path / "rec")
    assert c["dob"]["identical"] is False
    assert c["dob"]["replayed_vs_recorded"]["tau_dis_hat"]["x"] > 0.0
    assert c["dob"]["replayed_vs_recorded"]["u"]["F1"] > 0.0
    assert c["identical"] is True          # the estimator still got the recorded DOb outputs
    assert "**the DOb outputs differ**" in (tmp_path / "rec" / "comparison.md").read_text()
    c2 = replay(source_bag, [bw], tmp_path / "rep", dob="replay")
    assert c2["dob"]["identical"] is False and c2["identical"] is False
    assert max(c2["replayed_vs_recorded"]["contact_wrench"].values()) > 0.0
    assert c2["overrides"] == [bw]


def test_dob_bandwidth_against_eq_gi_gv_is_one_line(source_bag, tmp_path, capsys):
    assert cli.main(["replay", str(source_bag), "--set", "control.dob.zeta_bandwidth=[900, 2, 5, 10, 20, 20]",
                     "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("quadmanip replay: parameters:") and err.count("\n") == 1 and "Traceback" not in err
    with pytest.raises(ReplayError, match="no such control parameter"):
        replay(source_bag, ["control.dob.nope=1"], tmp_path / "x")
    with pytest.raises(ReplayError, match="must start with"):
        replay(source_bag, ["control.impedance.stiffness=[1, 1, 1, 1, 1, 1]"], tmp_path / "y")
    with pytest.raises(ReplayError, match="--dob"):
        replay(source_bag, [], tmp_path / "z", dob="sometimes")


def test_bag_without_the_accel_command_replays_the_estimator_only(source_bag, tmp_path, capsys):
    foreign = tmp_path / "foreign"
    _copy_with_rosbags(source_bag, foreign, [MEASUREMENT, DOB_OUTPUT, ENVIRONMENT_ESTIMATE])
    c = replay(foreign, [], tmp_path / "out")
    assert c["identical"] is True and c["dob"]["rerun"] is False
    assert JOINT_ACCEL_CMD in c["dob"]["note"] and "estimator only" in c["dob"]["note"]
    assert c["timing"]["copy"] == "chunks"      # a rosbags-written file is copied chunk by chunk too
    topics = BagReader(tmp_path / "out").topics
    assert REPLAY_DOB not in topics and topics[REPLAY_ENVIRONMENT].message_count == 4000
    assert "estimator only" in (tmp_path / "out" / "comparison.md").read_text()
    assert cli.main(["replay", str(foreign), "--out", str(tmp_path / "cli")]) == 0
    assert f"the bag has no {JOINT_ACCEL_CMD}: the DOb was not re-run (estimator only)" in capsys.readouterr().out
    with pytest.raises(ReplayError, match=f"control.dob.sigma_bandwidth: the bag has no {JOINT_ACCEL_CMD}"):
        replay(foreign, ["control.dob.sigma_bandwidth=[6.0, 6.0]"], tmp_path / "x")
    with pytest.raises(BagError, match=JOINT_ACCEL_CMD):
        replay(foreign, [], tmp_path / "y", dob="replay")
    off = replay(source_bag, [], tmp_path / "off", dob="off")
    assert off["identical"] is True and off["dob"]["rerun"] is False and "--dob off" in off["dob"]["note"]


def test_replay_of_a_replay_bag(replayed, tmp_path):
    _, first = replayed
    c = replay(first, [], tmp_path / "again")
    assert c["timing"]["copy"] == "messages"    # its replay topics are replaced, so copied message by message
    assert c["identical"] is True and c["dob"]["identical"] is True
    topics = BagReader(tmp_path / "again").topics
    assert topics[REPLAY_ENVIRONMENT].message_count == topics[REPLAY_DOB].message_count == 4000
    assert topics[MEASUREMENT].message_count == 4000
