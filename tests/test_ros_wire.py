"""rmw_zenoh's wire conventions, byte for byte against the upstream examples (ros2/rmw_zenoh docs/design.md)."""

from __future__ import annotations

import pytest

from stackcause.errors import UnknownFrame
from stackcause.ros import rmw
from stackcause.ros.frames import Frames, parse_frame, yaw_and_tilt

STRING = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ADD_TWO_INTS = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"


def test_data_keys_as_upstream():
    assert rmw.data_key(0, "/chatter", "std_msgs/msg/String", STRING) == f"0/chatter/std_msgs::msg::dds_::String_/{STRING}"
    assert rmw.data_key(0, rmw.fully_qualified("/robot1", "chatter"), "std_msgs/msg/String", STRING) == \
        f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING}"
    assert rmw.data_key(2, "/add_two_ints", "example_interfaces/srv/AddTwoInts", ADD_TWO_INTS) == \
        f"2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/{ADD_TWO_INTS}"


def test_liveliness_tokens_as_upstream():
    listener = rmw.Node(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener")
    assert listener.token() == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    assert listener.entity_token(10, rmw.SUBSCRIPTION, "/chatter", "std_msgs/msg/String", STRING,
                                 rmw.qos_string(depth=10)) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
        f"{STRING}/::,10:,:,:,,")
    talker = rmw.Node(2, "8b20917502ee955ac4476e0266340d5c", 0, "talker")
    assert talker.entity_token(10, rmw.PUBLISHER, "/chatter", "std_msgs/msg/String", STRING,
                               rmw.qos_string(depth=7)).endswith(f"/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{STRING}/::,7:,:,:,,")
    server = rmw.Node(2, "f9980ee0495eaafb3e38f0d19e2eae12", 0, "add_two_ints_server")
    assert server.entity_token(10, rmw.SERVICE, "/add_two_ints", "example_interfaces/srv/AddTwoInts", ADD_TWO_INTS,
                               rmw.SERVICE_QOS) == (
        "@ros2_lv/2/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
        f"example_interfaces::srv::dds_::AddTwoInts_/{ADD_TWO_INTS}/::,10:,:,:,,")


def test_tokens_parse_back_and_namespaces_are_mangled():
    node = rmw.Node(0, "ab12", 0, "stackcause", "/robot1/arm")
    key = node.entity_token(3, rmw.SERVICE, "/robot1/arm/stackcause/stability", "stackcause_interfaces/srv/Stability",
                            "RIHS01_x", rmw.SERVICE_QOS)
    assert "/%/%robot1%arm/stackcause/%robot1%arm%stackcause%stability/" in key
    token = rmw.parse_token(key)
    assert (token.kind, token.namespace, token.node, token.name) == (
        "SS", "/robot1/arm", "stackcause", "/robot1/arm/stackcause/stability")
    assert rmw.ros_type_name(token.dds_type) == "stackcause_interfaces/srv/Stability"
    assert rmw.parse_token("@ros2_lv/x/1/2") is None


def test_qos_of_actions_and_services():
    assert rmw.SERVICE_QOS == "::,10:,:,:,,"
    assert rmw.ACTION_STATUS_QOS == ":1:,1:,:,:,,"  # transient local, keep last 1
    assert rmw.qos_string() == "::,:,:,:,,"  # every component at rmw_zenoh's default


GID = bytes(range(16))


def test_compact_attachment_layout():
    # int64 LE 5, int64 LE 1_700_000_000_123_456_789, GID length 16, the GID (rmw_zenoh design.md)
    data = bytes.fromhex("0500000000000000" "15cd853dfe9c9717" "10") + GID
    att = rmw.parse_attachment(data)
    assert (att.sequence_number, att.source_timestamp_ns, att.gid, att.form) == (5, 1_700_000_000_123_456_789, GID,
                                                                                 rmw.COMPACT)
    assert len(data) == 33 and att.to_bytes() == data
    reply = att.reply(1_700_000_000_999_999_999).to_bytes()
    assert reply[:8] == data[:8] and reply[16:] == data[16:] and reply[8:16] != data[8:16]


def test_labelled_attachment_of_jazzy_0_2_0_to_0_2_3():
    # zenoh-ext serializer: each label a LEB128-length-prefixed string, int64s little-endian, the GID a slice
    data = (b"\x0fsequence_number" + bytes.fromhex("0500000000000000") + b"\x10source_timestamp"
            + bytes.fromhex("15cd853dfe9c9717") + b"\x0asource_gid" + b"\x10" + GID)
    att = rmw.parse_attachment(data)
    assert (att.sequence_number, att.gid, att.form) == (5, GID, rmw.LABELLED)
    assert len(data) == 77 and att.to_bytes() == data
    assert rmw.parse_attachment(att.reply(9).to_bytes()).form == rmw.LABELLED  # answered in the form it came


@pytest.mark.parametrize("data", [None, b"", b"\x01" * 32, b"\x01" * 34, bytes(16) + b"\x08" + bytes(16),
                                  b"\x0fsequence_number" + bytes(4)])
def test_bad_attachments_are_named(data):
    with pytest.raises(rmw.AttachmentError):
        rmw.parse_attachment(data)


def test_cdr_payloads_byte_exact(tmp_path):
    from stackcause.ros.interfaces import load_interfaces

    pkg = tmp_path / "example_interfaces"
    (pkg / "srv").mkdir(parents=True)
    (pkg / "srv" / "AddTwoInts.srv").write_text("int64 a\nint64 b\n---\nint64 sum\n")
    itf = load_interfaces(pkg)
    request = itf.new("example_interfaces/srv/AddTwoInts_Request", a=2, b=3)
    # encapsulation CDR_LE (00 01 00 00), then two int64 LE, 8-aligned from the end of the header
    assert itf.serialize(request, "example_interfaces/srv/AddTwoInts_Request") == bytes.fromhex(
        "00010000" "0200000000000000" "0300000000000000")
    hello = itf.new("std_msgs/msg/String", data="hello")
    assert itf.serialize(hello, "std_msgs/msg/String") == bytes.fromhex("00010000" "06000000" "68656c6c6f00")
    assert itf.deserialize(bytes.fromhex("00010000" "06000000" "68656c6c6f00"), "std_msgs/msg/String").data == "hello"


def test_frames_transform_and_refuse_unknown_ones():
    name, base = parse_frame("base_link=0.5,0,-0.1,1.5707963267948966")
    frames = Frames("table", {name: base})
    t = frames.to_table("base_link", "tower.header.frame_id")
    position, orientation = t.apply([1.0, 0.0, 0.1], [0, 0, 0, 1])
    assert position == pytest.approx([0.5, 1.0, 0.0], abs=1e-12)
    assert yaw_and_tilt(orientation) == pytest.approx((1.5707963267948966, 0.0), abs=1e-12)
    back = t.inverse().apply(position, orientation)
    assert back[0] == pytest.approx([1.0, 0.0, 0.1], abs=1e-12) and back[1] == pytest.approx([0, 0, 0, 1], abs=1e-12)
    assert frames.to_table("table", "f").is_identity
    with pytest.raises(UnknownFrame) as err:
        frames.to_table("camera_link", "tower.header.frame_id")
    assert "'camera_link'" in str(err.value) and "'base_link'" in str(err.value)
    assert err.value.field == "tower.header.frame_id" and err.value.code == "unknown_frame"
    with pytest.raises(UnknownFrame, match="is empty"):
        frames.to_table("", "tower.header.frame_id")
