"""The ROS 2 interface package: typed definitions, CDR through rosbags, RIHS01 hashes held to ROS's own values."""

from __future__ import annotations

import json

import pytest

from stackcause.ros.interfaces import PACKAGE_DIR, load_interfaces, read_package  # noqa: E402

# Upstream hashes as ROS generated them. Build-farm type descriptions (share/<pkg>/**/<Type>.json in the
# ros-<pkg> wheels of Jazzy 2.0.3/5.3.6 and Kilted 2.3.0/5.5.1; identical in both), the rmw_zenoh design
# document's examples (String, AddTwoInts), and rosidl_generator_type_description 4.6.6 run on
# example_interfaces' Fibonacci.action (its SendGoal value is also the one third-party rmw_zenoh clients use).
UPSTREAM = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "std_msgs/msg/Header": "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
    "builtin_interfaces/msg/Time": "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
    "geometry_msgs/msg/Pose": "RIHS01_d501954e9476cea2996984e812054b68026ae0bfae789d9a10b23daf35cc90fa",
    "geometry_msgs/msg/PoseStamped": "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "geometry_msgs/msg/Vector3": "RIHS01_cc12fe83e4c02719f1ce8070bfd14aecd40f75a96696a67a2a1f37f7dbb0765d",
    "unique_identifier_msgs/msg/UUID": "RIHS01_1b8e8aca958cbea28fe6ef60bf6c19b683c97a9ef60bb34752067d0f2f7ab437",
    "service_msgs/msg/ServiceEventInfo": "RIHS01_41bcbbe07a75c9b52bc96bfd5c24d7f0fc0a08c0cb7921b3373c5732345a6f45",
    "action_msgs/msg/GoalInfo": "RIHS01_6398fe763154554353930716b225947f93b672f0fb2e49fdd01bb7a7e37933e9",
    "action_msgs/msg/GoalStatusArray": "RIHS01_6c1684b00f177d37438febe6e709fc4e2b0d4248dca4854946f9ed8b30cda83e",
    "action_msgs/srv/CancelGoal": "RIHS01_573d8b0a534451d7bc2ac8c5ffde8ac14b8593b7001175d0cd6516dcbeb8689a",
}
EXAMPLES = {
    "example_interfaces/srv/AddTwoInts": "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a",
    "example_interfaces/action/Fibonacci_SendGoal":
        "RIHS01_d1a57fb2a4afe8c21e34fb10db206f16ce6729b28531141472df92277c55b557",
    "example_interfaces/action/Fibonacci_GetResult":
        "RIHS01_1b0de0d5d29dc955d92f546706568428632771db13ec84c15ec1c1a59f424a57",
    "example_interfaces/action/Fibonacci_FeedbackMessage":
        "RIHS01_c1de71afd52e49a89c53d8262366884185bc0a02f78ce051c4e46b0a7fe59bb2",
}


@pytest.fixture(scope="module")
def itf():
    return load_interfaces()


def test_upstream_types_hash_as_ros_built_them(itf):
    assert {name: itf.hash(name) for name in UPSTREAM} == UPSTREAM


def test_every_stackcause_hash_is_the_one_ros_generator_recorded(itf):
    """type_hashes.json came from rosidl_adapter + rosidl_generator_type_description (ros/tools/)."""
    record = json.loads((PACKAGE_DIR / "type_hashes.json").read_text())
    assert record["command"] == "sh ros/tools/record_type_hashes.sh"
    golden = record["hashes"]
    ours = {name: itf.hash(name) for name in golden}
    assert ours == golden
    served = [*itf.services, *itf.actions]
    assert all(name in golden for name in served)
    for action in itf.actions:
        for part in ("_SendGoal", "_GetResult", "_FeedbackMessage", "_Goal", "_Result", "_Feedback"):
            assert action + part in golden


def test_example_interfaces_hash_as_upstream(tmp_path):
    """The same machinery on a package of upstream definitions: services and an action."""
    pkg = tmp_path / "example_interfaces"
    (pkg / "srv").mkdir(parents=True)
    (pkg / "action").mkdir()
    (pkg / "msg").mkdir()
    (pkg / "srv" / "AddTwoInts.srv").write_text("int64 a\nint64 b\n---\nint64 sum\n")
    (pkg / "action" / "Fibonacci.action").write_text("int32 order\n---\nint32[] sequence\n---\nint32[] sequence\n")
    itf = load_interfaces(pkg)
    assert {name: itf.hash(name) for name in EXAMPLES} == EXAMPLES


def test_char_is_hashed_as_uint8_as_rosidl_does(tmp_path):
    """rosidl's msg->IDL step maps char to uint8; rosbags alone hashes it as char (type id 13)."""
    pkg = tmp_path / "demo_pkg"
    (pkg / "msg").mkdir(parents=True)
    (pkg / "msg" / "C.msg").write_text("char c\n")
    (pkg / "msg" / "U.msg").write_text("uint8 c\n")
    itf = load_interfaces(pkg)
    assert itf.hash("demo_pkg/msg/C") != itf.hash("demo_pkg/msg/U")  # the names differ...
    c = itf.typestore.fielddefs["demo_pkg/msg/C"][1]
    assert c == itf.typestore.fielddefs["demo_pkg/msg/U"][1]  # ...the fields do not


def test_a_definition_change_changes_the_hash(tmp_path):
    import shutil

    pkg = tmp_path / "stackcause_interfaces"
    shutil.copytree(PACKAGE_DIR, pkg)
    block = pkg / "msg" / "Block.msg"
    block.write_text(block.read_text().replace("float64 mass_kg", "float32 mass_kg"))
    changed, original = load_interfaces(pkg), load_interfaces()
    for name in ("stackcause_interfaces/msg/Block", "stackcause_interfaces/srv/Stability",
                 "stackcause_interfaces/action/Place_SendGoal"):
        assert changed.hash(name) != original.hash(name)
    assert changed.hash("stackcause_interfaces/srv/Status") == original.hash("stackcause_interfaces/srv/Status")


def test_typed_fields_a_ros_user_expects(itf):
    fields = {name: dict(itf.typestore.fielddefs[name][1]) for name in (
        "stackcause_interfaces/msg/Tower", "stackcause_interfaces/msg/Block",
        "stackcause_interfaces/action/Place_Result", "stackcause_interfaces/msg/Cause")}
    assert fields["stackcause_interfaces/msg/Tower"]["header"][1] == "std_msgs/msg/Header"
    assert fields["stackcause_interfaces/msg/Block"]["pose"][1] == "geometry_msgs/msg/Pose"
    assert fields["stackcause_interfaces/msg/Block"]["size"][1] == "geometry_msgs/msg/Vector3"
    assert fields["stackcause_interfaces/action/Place_Result"]["pose"][1] == "geometry_msgs/msg/PoseStamped"
    assert set(fields["stackcause_interfaces/msg/Cause"]) >= {"pn", "ps", "pns", "label", "variable"}
    assert itf.services == ("stackcause_interfaces/srv/Stability", "stackcause_interfaces/srv/Status")
    assert itf.actions == ("stackcause_interfaces/action/Explain", "stackcause_interfaces/action/Place")


def test_cmake_lists_every_interface_file():
    cmake = (PACKAGE_DIR / "CMakeLists.txt").read_text()
    files = sorted(str(p.relative_to(PACKAGE_DIR)) for p in PACKAGE_DIR.glob("*/*") if p.suffix in
                   (".msg", ".srv", ".action"))
    assert files and all(f'"{f}"' in cmake for f in files)
    bodies, _, _ = read_package()
    assert "stackcause_interfaces/msg/Tower" in bodies


def test_cdr_round_trip_and_bytes(itf):
    """rosbags' CDR: little-endian encapsulation header, then the fields, aligned as CDR says."""
    request = itf.new("stackcause_interfaces/srv/Stability_Request", samples=200, seed=7)
    data = itf.serialize(request, "stackcause_interfaces/srv/Stability_Request")
    assert data[:4] == b"\x00\x01\x00\x00"
    back = itf.deserialize(data, "stackcause_interfaces/srv/Stability_Request")
    assert back.samples == 200 and back.seed == 7 and back.tower.header.frame_id == ""
    status = itf.serialize(itf.new("stackcause_interfaces/srv/Status_Request"), "stackcause_interfaces/srv/Status_Request")
    assert status == b"\x00\x01\x00\x00\x00"  # the empty request's structure_needs_at_least_one_member
