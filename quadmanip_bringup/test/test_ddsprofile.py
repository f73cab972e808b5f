"""Reader queues reserved at creation by a Fast DDS profile (ddsprofile.py; the soak of issue 10)."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET

import pytest

from quadmanip_bringup.ddsprofile import (PROFILES_ENV, ProfileError, reader_reservation_xml,
                                          user_profiles_file)
from quadmanip_bringup.isolation import acquire_domain
from quadmanip_bringup.runner import RECORDED, recorder_env

NS = "{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}"


def test_one_reader_profile_per_topic_named_by_its_ros_name():
    doc = ET.fromstring(reader_reservation_xml({"/quadmanip/sim/measurement": 10_000, "/clock": 250}))
    readers = doc.findall(f"{NS}profiles/{NS}data_reader")
    got = {r.get("profile_name"): int(r.find(f"{NS}topic/{NS}resourceLimitsQos/{NS}allocated_samples").text)
           for r in readers}
    assert got == {"/quadmanip/sim/measurement": 10_000, "/clock": 250}
    # nothing else: every other policy stays rmw's own
    assert [e.tag for r in readers for e in r.iter()] == [
        f"{NS}{t}" for _ in readers for t in ("data_reader", "topic", "resourceLimitsQos", "allocated_samples")]


@pytest.mark.parametrize("reserve, words", [
    ({}, "no topic"),
    ({"sim/measurement": 10}, "'sim/measurement'"),
    ({"/a//b": 10}, "'/a//b'"),
    ({'/a"><x': 10}, "fully qualified"),
    ({"/a": 0}, "samples = 0"),
    ({"/a": 2_000_000}, "[1, 1000000]"),
    ({"/a": 10.0}, "samples = 10.0"),
    ({"/a": True}, "samples = True"),
])
def test_an_invalid_reservation_is_refused_naming_the_topic_and_value(reserve, words):
    with pytest.raises(ProfileError) as err:
        reader_reservation_xml(reserve)
    assert words in str(err.value)


def test_a_users_profiles_file_is_found_under_either_name():
    assert user_profiles_file({}) is None
    assert user_profiles_file({PROFILES_ENV[0]: ""}) is None
    for name in PROFILES_ENV:
        assert user_profiles_file({name: "/etc/mine.xml"}) == "/etc/mine.xml"


def test_recorder_env_reserves_every_1khz_recorded_topic(tmp_path):
    env, reserved = recorder_env({"A": "1"}, tmp_path, 10_000)
    assert reserved == 10_000 and env["A"] == "1"
    doc = ET.parse(env[PROFILES_ENV[0]]).getroot()
    names = {r.get("profile_name") for r in doc.iter(f"{NS}data_reader")}
    assert names == {t.full() for t in RECORDED if t.rate_hz >= 1000.0}
    assert "/diagnostics" not in names and len(names) == len(RECORDED) - 1


def test_recorder_env_leaves_a_users_profiles_file_alone(tmp_path):
    mine = {PROFILES_ENV[1]: "/etc/mine.xml"}
    env, reserved = recorder_env(mine, tmp_path, 10_000)
    assert env == mine and reserved == 0 and not list(tmp_path.iterdir())


RSS_AFTER_SUBSCRIBING = textwrap.dedent("""
    import sys, rclpy
    from rclpy.qos import QoSProfile, HistoryPolicy, ReliabilityPolicy
    from quadmanip_msgs.msg import GroundTruth
    rclpy.init()
    node = rclpy.create_node("reserve_probe")
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(sys.argv[1]), reliability=ReliabilityPolicy.RELIABLE)
    subs = [node.create_subscription(GroundTruth, f"/reserve_probe/t{i}", lambda m: None, qos, raw=True)
            for i in range(2)]
    rss = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmRSS:"))
    print("RSS_KB", rss, flush=True)
    node.destroy_node()
    rclpy.shutdown()
""")


def _rss_after_subscribing(depth: int, env: dict[str, str]) -> int:
    out = subprocess.run([sys.executable, "-c", RSS_AFTER_SUBSCRIBING, str(depth)], env=env, timeout=60,
                         capture_output=True, text=True, start_new_session=True)
    assert out.returncode == 0, out.stderr
    assert "XMLPARSER" not in out.stderr, out.stderr   # Fast DDS refused the file
    return int(next(ln for ln in out.stdout.splitlines() if ln.startswith("RSS_KB")).split()[1])


def test_fast_dds_reserves_the_profiled_reader_queues_at_creation(tmp_path):
    """The names and the element path must be the ones rmw_fastrtps looks up: if they were not, the
    profile would be ignored silently and both processes would start at the same size."""
    depth = 4000
    lease = acquire_domain()
    try:
        env = lease.env()
        for name in PROFILES_ENV:
            env.pop(name, None)
        plain = _rss_after_subscribing(depth, env)
        path = tmp_path / "profiles.xml"
        path.write_text(reader_reservation_xml({f"/reserve_probe/t{i}": depth for i in range(2)}))
        reserved = _rss_after_subscribing(depth, {**env, PROFILES_ENV[0]: str(path)})
    finally:
        lease.release()
    print(f"\nVmRSS after two depth-{depth} subscriptions: {plain} kB plain, {reserved} kB reserved")
    # a GroundTruth sample of the reader history costs ~700 B here: 2 x 4000 x 700 B = 5.6 MB
    assert reserved - plain > 2 * depth * 300 / 1024
