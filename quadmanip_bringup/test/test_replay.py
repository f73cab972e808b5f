"""replay / compare on bags flown by the in-process engine (paper scenario, 4 s): unchanged parameters
reproduce the recorded estimates bit for bit, another forgetting gain changes them, a bag from the
rosbags Writer is accepted, a missing required topic or a corrupt bag is refused in one line."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message

from quadmanip_bringup import cli
from quadmanip_bringup.bagdata import DOB_OUTPUT, ENVIRONMENT_ESTIMATE, MEASUREMENT
from quadmanip_bringup.bagfile import BagError, BagReader, BagWriter
from quadmanip_bringup.engine import Engine
from quadmanip_bringup.replay import REPLAY_ENVIRONMENT, REPLAY_WRENCH, ReplayError, compare, replay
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
