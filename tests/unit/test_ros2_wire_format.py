"""The ROS 2 adapter's pure parts: RIHS01 type hashes, CDR bytes, tokens, attachments."""

from __future__ import annotations

import struct

import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap_ros2")

from hypothesis import given
from hypothesis import strategies as st
from tests.unit.ros2_support import mcap_decode, mcap_encode, plain

from ik_service.ros2 import idl, rmw
from ik_service.ros2.cdr import Codec

# Public values: rmw_zenoh docs/design.md (String, AddTwoInts), the rosidl-built JSON shipped in
# ros-trajectory-msgs 5.3.6 (JointTrajectory), a public Trigger test script, ``ros2 topic info -v``
# captures (JointState); GetPositionIK/FK and the rest as computed by rosidl's own generator.
GOLDEN = dict(
    line.split()
    for line in """
std_msgs/msg/String df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
example_interfaces/srv/AddTwoInts e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a
std_srvs/srv/Trigger eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f
trajectory_msgs/msg/JointTrajectory 179b33eba59d676f6d967ac71fe35e7ca2f64b2f3928f4a018cec115e213796e
sensor_msgs/msg/JointState a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
std_msgs/msg/Float64MultiArray 1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
geometry_msgs/msg/PoseStamped 10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
moveit_msgs/msg/RobotState 7c516dc15713e545cb2836c5ca745fbdcfcc10de4855a41c83e6b4bf1afc3f83
moveit_msgs/msg/MoveItErrorCodes dcda8a9950cf6dd6ac221c2c0d2509f52f136afa0403dd19beacdf07e83e4a07
moveit_msgs/srv/GetPositionIK 054ed6f6f71a09b01b5246c5d80beb4dacc6f444f58df039849c76292933e9e3
moveit_msgs/srv/GetPositionFK 2f16ec361a135d84b85a29385abeb9eeb025e39c09038bd6b2826645edc7edad
""".splitlines()
    if line
)


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_type_hash_golden(name: str) -> None:
    assert idl.type_hash(name) == "RIHS01_" + GOLDEN[name]


def test_get_position_ik_closure_has_the_37_types() -> None:
    names = [d.name for d in idl.closure("moveit_msgs/srv/GetPositionIK")]
    assert len(names) == 37 and names == sorted(names)
    assert "service_msgs/msg/ServiceEventInfo" in names
    event = idl.definition("moveit_msgs/srv/GetPositionIK_Event")
    assert [(f.name, f.array, f.size) for f in event.fields] == [
        ("info", "", 0),
        ("request", "bounded", 1),
        ("response", "bounded", 1),
    ]


def test_rosbags_own_hash_differs_for_char() -> None:
    """Why hashes are computed here: rosbags maps msg ``char`` to CHAR (13), rosidl to uint8."""
    from rosbags.typesys import Stores, get_typestore

    name = "service_msgs/msg/ServiceEventInfo"
    gid = next(f for f in idl.definition(name).fields if f.name == "client_gid")
    assert gid.base == "char" and gid.description()["type"]["type_id"] == 3 + 48  # uint8[16]
    assert get_typestore(Stores.ROS2_JAZZY).hash_rihs01(name) != idl.type_hash(name)


def test_empty_request_gets_the_placeholder_member() -> None:
    d = idl.definition("std_srvs/srv/Trigger_Request").description()
    assert d["fields"] == [
        {
            "name": "structure_needs_at_least_one_member",
            "type": {"type_id": 3, "capacity": 0, "string_capacity": 0, "nested_type_name": ""},
        }
    ]


def test_parse_rejects_garbage_and_names_the_line() -> None:
    with pytest.raises(idl.DefinitionError, match="cannot parse"):
        idl.parse_msg("float64 x\nfloat64\n", "a/msg/B")
    with pytest.raises(idl.DefinitionError, match="not vendored"):
        idl.definition("nope_msgs/msg/Nothing")


# -- CDR ----------------------------------------------------------------------------------------

CODEC = Codec(
    [
        "trajectory_msgs/msg/JointTrajectory",
        "moveit_msgs/msg/MoveItErrorCodes",
        "std_msgs/msg/Float64MultiArray",
        "moveit_msgs/srv/GetPositionIK_Request",
        "moveit_msgs/srv/GetPositionIK_Response",
        "sensor_msgs/msg/JointState",
    ]
)

# Hand-checkable XCDR1 vectors (little endian, 4-byte encapsulation header 00 01 00 00).
JOINT_TRAJECTORY = bytes.fromhex(
    "00010000"  # header
    "c4020000"
    "00010000"  # stamp 708 s 256 ns
    "04000000"
    "62617200"  # frame_id "bar"
    "02000000"  # 2 joint names
    "02000000"
    "6100"
    "0000"  # "a" + padding to 4
    "02000000"
    "6200"
    "0000"  # "b" + padding
    "00000000"  # 0 points
)
ERROR_CODE = bytes.fromhex("00010000e1ffffff01000000000000000100000000")
FLOAT64_MULTI_ARRAY = (
    bytes.fromhex("0001000000000000000000000200000000000000")  # dims, offset, n, pad
    + struct.pack("<2d", 0.5, -1.25)
)


@pytest.mark.parametrize(
    ("name", "data", "fields"),
    [
        (
            "trajectory_msgs/msg/JointTrajectory",
            JOINT_TRAJECTORY,
            {
                "header": {"stamp": {"sec": 708, "nanosec": 256}, "frame_id": "bar"},
                "joint_names": ["a", "b"],
                "points": [],
            },
        ),
        ("moveit_msgs/msg/MoveItErrorCodes", ERROR_CODE, {"val": -31, "message": "", "source": ""}),
        (
            "std_msgs/msg/Float64MultiArray",
            FLOAT64_MULTI_ARRAY,
            {"layout": {"dim": [], "data_offset": 0}, "data": [0.5, -1.25]},
        ),
    ],
)
def test_known_bytes_decode_the_same_in_both_codecs(name: str, data: bytes, fields: dict) -> None:
    ours, theirs = CODEC.decode(name, data), mcap_decode(name, data)
    assert plain(ours) == plain(theirs) == fields
    assert CODEC.encode(name, ours) == mcap_encode(name, theirs) == data


def test_get_position_ik_round_trips_through_both_codecs() -> None:
    req = CODEC.new("moveit_msgs/srv/GetPositionIK_Request")
    req.ik_request.group_name = "panda_arm"
    req.ik_request.ik_link_name = "panda_hand_tcp"
    req.ik_request.pose_stamped.header.frame_id = "panda_link0"
    req.ik_request.pose_stamped.pose.position.x = 0.4
    req.ik_request.pose_stamped.pose.orientation.x = 1.0
    req.ik_request.robot_state.joint_state.name = ["panda_joint1"]
    req.ik_request.robot_state.joint_state.position[:] = []
    data = CODEC.encode("moveit_msgs/srv/GetPositionIK_Request", req)
    back = mcap_decode("moveit_msgs/srv/GetPositionIK_Request", data)
    assert plain(back) == plain(req)
    assert mcap_encode("moveit_msgs/srv/GetPositionIK_Request", back) == data
    resp = CODEC.new("moveit_msgs/srv/GetPositionIK_Response")
    resp.error_code.val, resp.error_code.message = -31, "no solution"
    data = CODEC.encode("moveit_msgs/srv/GetPositionIK_Response", resp)
    assert (
        mcap_encode(
            "moveit_msgs/srv/GetPositionIK_Response",
            mcap_decode("moveit_msgs/srv/GetPositionIK_Response", data),
        )
        == data
    )


# -- keys, tokens, attachments -------------------------------------------------------------------


def test_data_key_and_tokens_follow_rmw_zenoh() -> None:
    h = idl.type_hash("moveit_msgs/srv/GetPositionIK")
    dds = idl.dds_type_name("moveit_msgs/srv/GetPositionIK")
    assert dds == "moveit_msgs::srv::dds_::GetPositionIK_"
    assert rmw.data_key(0, "/ik_service/compute_ik", dds, h) == f"0/ik_service/compute_ik/{dds}/{h}"
    nn = rmw.node_token(0, "aa11", 0, "/", "ik_service")
    assert nn == "@ros2_lv/0/aa11/0/0/NN/%/%/ik_service"
    ss = rmw.entity_token(
        0, "aa11", 0, 1, "SS", "/", "ik_service", "/ik_service/compute_ik", dds, h, rmw.SERVICE_QOS
    )
    head = "@ros2_lv/0/aa11/0/1/SS/%/%/ik_service/%ik_service%compute_ik"
    assert ss == f"{head}/{dds}/{h}/::,10:,:,:,,"
    e = rmw.parse_token(ss)
    assert len(ss.split("/")) == 13
    assert (e.kind, e.name, e.dds_type, e.type_hash) == ("SS", "/ik_service/compute_ik", dds, h)
    assert e.qos == rmw.QoS(None, None, None, 10, (None, None), (None, None), (None, None, None))
    assert rmw.listing([nn, ss]) == [("/ik_service/compute_ik", "moveit_msgs/srv/GetPositionIK")]


@pytest.mark.parametrize(
    "bad",
    [
        "@ros2_lv/0/z/0/1/SS/%/%/n/%x/t/h",  # 12 components
        "@ros2_lv/0/z/0/1/SS/%/%/n/%x/t/h/::,10:,:,:",  # 5 QoS groups
        "@ros2_lv/0/z/0/1/SS/%/%/n/%x/t/h/::10:,:,:,,",  # history without depth field
        "@ros2_lv/0/z//1/SS/%/%/n/%x/t/h/::,10:,:,:,,",  # empty component
        "@ros2_lv/0/z/0/1/XX/%/%/n/%x/t/h/::,10:,:,:,,",  # unknown kind
        "ik/v1/alive/service/z",
    ],
)
def test_bad_tokens_do_not_parse(bad: str) -> None:
    with pytest.raises(ValueError):
        rmw.parse_token(bad)
    assert rmw.listing([bad]) == []


def test_resolve_names() -> None:
    assert rmw.resolve("~/compute_ik", "/", "ik_service") == "/ik_service/compute_ik"
    assert rmw.resolve("~/compute_ik", "/arm", "ik") == "/arm/ik/compute_ik"
    assert rmw.resolve("compute_ik", "/arm", "ik") == "/arm/compute_ik"
    assert rmw.resolve("/compute_ik", "/arm", "ik") == "/compute_ik"
    with pytest.raises(ValueError, match="not a ROS name"):
        rmw.resolve("/bad name", "/", "ik")


def test_attachment_golden_bytes() -> None:
    gid = bytes(range(16))
    a = rmw.encode_attachment(1, gid, 1_700_000_000_123_456_789)
    assert a == struct.pack("<qqB16s", 1, 1_700_000_000_123_456_789, 16, gid) and len(a) == 33
    assert rmw.decode_attachment(a) == (1, 1_700_000_000_123_456_789, gid, rmw.AttachmentForm.PLAIN)
    labelled = rmw.encode_attachment(7, gid, 5, rmw.AttachmentForm.LABELLED)
    assert labelled[:16] == b"\x0fsequence_number" and len(labelled) == 77
    assert rmw.decode_attachment(labelled) == (7, 5, gid, rmw.AttachmentForm.LABELLED)


@pytest.mark.parametrize("bad", [None, b"", bytes(32), struct.pack("<qqB16s", 1, 2, 15, bytes(16))])
def test_malformed_attachments_are_refused(bad: bytes | None) -> None:
    with pytest.raises(ValueError):
        rmw.decode_attachment(bad)


@given(
    st.integers(-(2**63), 2**63 - 1),
    st.integers(0, 2**63 - 1),
    st.binary(min_size=16, max_size=16),
    st.sampled_from(list(rmw.AttachmentForm)),
)
def test_attachment_round_trip(seq: int, ts: int, gid: bytes, form: rmw.AttachmentForm) -> None:
    assert rmw.decode_attachment(rmw.encode_attachment(seq, gid, ts, form)) == (seq, ts, gid, form)
