"""Full message definitions in the layout rosbag2 writes into ``ros2msg`` schemas."""
from __future__ import annotations

from pathlib import Path

import pytest

from quadmanip_bringup.definitions import (
    SEPARATOR,
    DefinitionError,
    field_dependencies,
    find_definition_file,
    full_type_name,
    message_definition,
)


def sections(text: str) -> list[tuple[str, str]]:
    """[(name, body)] of a full text: the root first (name ''), then every 'MSG:' section."""
    parts = text.split(f"\n{SEPARATOR}\n")
    out = [("", parts[0])]
    for part in parts[1:]:
        head, _, body = part.partition("\n")
        assert head.startswith("MSG: "), head
        out.append((head[len("MSG: "):], body))
    return out


def test_wrench_stamped_layout_matches_rosbag2():
    d = message_definition("geometry_msgs/msg/WrenchStamped")
    root = find_definition_file("geometry_msgs/msg/WrenchStamped").read_text()
    names = [n for n, _ in sections(d.text)]
    # depth first, the dependencies of one file sorted, each type once
    assert names == ["", "geometry_msgs/Wrench", "geometry_msgs/Vector3", "std_msgs/Header",
                     "builtin_interfaces/Time"]
    assert d.text.startswith(root)
    for name, body in sections(d.text)[1:]:
        assert body == find_definition_file(name).read_text(), name
    assert d.type_name == "geometry_msgs/msg/WrenchStamped"
    assert d.encoding == "ros2msg"
    assert d.type_hash.startswith("RIHS01_") and len(d.type_hash) == 7 + 64


def test_project_and_clock_types_include_time():
    m = message_definition("quadmanip_msgs/Measurement")
    assert m.type_name == "quadmanip_msgs/msg/Measurement"
    assert m.dependencies == ("std_msgs/Header", "builtin_interfaces/Time")
    c = message_definition("rosgraph_msgs/msg/Clock")
    assert c.dependencies == ("builtin_interfaces/Time",)
    assert c.text.count(SEPARATOR) == 1


def test_field_parser():
    text = """# comment with a Type in it
Header header          # bare Header is std_msgs/Header
Point[] points
Point32[3] fixed
geometry_msgs/msg/Vector3[<=4] bounded
string<=10 name
string<=5[<=3] names
int8 STATUS_OK = 0     # constant
float64 x 1.5          # default value

builtin_interfaces/Time stamp
"""
    assert field_dependencies(text, "geometry_msgs") == [
        "builtin_interfaces/Time", "geometry_msgs/Point", "geometry_msgs/Point32",
        "geometry_msgs/Vector3", "std_msgs/Header"]


def test_bad_names_and_missing_types():
    with pytest.raises(DefinitionError):
        full_type_name("not a type")
    with pytest.raises(DefinitionError, match="no definition"):
        message_definition("quadmanip_msgs/msg/NoSuchType")
    with pytest.raises(DefinitionError, match="cannot parse"):
        field_dependencies("float64[x y\n", "pkg")


def test_prefixes_are_searched_in_order(tmp_path: Path):
    share = tmp_path / "share" / "fake_msgs" / "msg"
    share.mkdir(parents=True)
    (share / "Outer.msg").write_text("Inner a\nInner b\nfake_msgs/Inner c\n")
    (share / "Inner.msg").write_text("float64 x\n")
    d = message_definition("fake_msgs/msg/Outer", prefixes=(tmp_path,))
    assert d.text == f"Inner a\nInner b\nfake_msgs/Inner c\n\n{SEPARATOR}\nMSG: fake_msgs/Inner\nfloat64 x\n"
    assert d.type_hash == ""
