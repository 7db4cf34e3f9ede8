"""``ik-service --ros2`` against a client that speaks rmw_zenoh as rmw_zenoh_cpp does, on loopback.

Covers: the graph (NN + SS tokens, parsed with rmw_zenoh's grammar; a ``ros2 service list -t``
listing), compute_ik / compute_fk with correct solutions and MoveIt codes, the attachment echo in
both forms, the negative cases (no attachment; a wrong hash: listed but no matching queryable; a
queryable that is not complete: ALL_COMPLETE never reaches it), and a session streaming
Float64MultiArray and JointTrajectory messages, decoded by both codecs, with consecutive sequence
numbers, re-synchronised from JointState.
"""

from __future__ import annotations

import contextlib
import json
import struct
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap_ros2")

import zenoh
from ik_contract import keys
from tests.integration.conftest import Raw, Service, free_port, poll, zconf
from tests.integration.ros2_client import RmwClient, attachment
from tests.unit.ros2_support import mcap_decode, plain

from ik_client.session import open_session
from ik_service.ros2 import idl
from ik_service.ros2.cdr import Codec

pytestmark = pytest.mark.integration

IK, FK = "moveit_msgs/srv/GetPositionIK", "moveit_msgs/srv/GetPositionFK"
IK_DDS, FK_DDS = "moveit_msgs::srv::dds_::GetPositionIK_", "moveit_msgs::srv::dds_::GetPositionFK_"
IK_NAME, FK_NAME = "/ik_service/compute_ik", "/ik_service/compute_fk"
PANDA = [f"panda_joint{i}" for i in range(1, 8)]
Q0 = [0.1, -0.3, 0.2, -2.0, 0.1, 1.8, 0.7]
CODEC = Codec(
    [
        "geometry_msgs/msg/PoseStamped",
        f"{IK}_Request",
        f"{IK}_Response",
        f"{FK}_Request",
        f"{FK}_Response",
        "std_msgs/msg/Float64MultiArray",
        "trajectory_msgs/msg/JointTrajectory",
        "sensor_msgs/msg/JointState",
    ]
)

CONFIG = f"""
[ros2]
domain_id = 0
[ros2.groups.panda_arm]
model = "panda"
tip = "panda_hand_tcp"
[ros2.controllers.forward_position_controller]
kind = "forward"
joints = {list(reversed(PANDA))!r}
[ros2.controllers.joint_trajectory_controller]
kind = "jtc"
"""


@pytest.fixture(scope="module")
def ros_service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    tmp = tmp_path_factory.mktemp("ros2")
    cfg = tmp / "service.toml"
    cfg.write_text(CONFIG.replace("'", '"'))
    svc = Service(
        tmp,
        "--ros2",
        "--service-config",
        str(cfg),
        "--models",
        "panda",
        "--workers",
        "1",
        "--no-data-dir",
        "--max-timeout-ms",
        "10000",
    )
    try:
        yield svc.ready()
    finally:
        rc = svc.stop()
    assert rc == 0, svc.text()[-3000:]


@pytest.fixture(scope="module")
def z(ros_service: Service) -> Iterator[zenoh.Session]:
    with zenoh.open(zconf(ros_service.endpoint)) as session:
        yield session


@pytest.fixture(scope="module")
def ros(z: zenoh.Session) -> RmwClient:
    client = RmwClient(z)
    client.wait_for_service(IK_NAME, IK_DDS)
    client.wait_for_service(FK_NAME, FK_DDS)
    return client


def ik_key(ros: RmwClient) -> str:
    return ros.key(IK_NAME, IK_DDS, idl.type_hash(IK))


def fk_key(ros: RmwClient) -> str:
    return ros.key(FK_NAME, FK_DDS, idl.type_hash(FK))


def fk_request(q: list[float], link: str = "panda_hand_tcp", frame: str = "panda_link0") -> bytes:
    req = CODEC.new(f"{FK}_Request", fk_link_names=[link])
    req.header.frame_id = frame
    req.robot_state.joint_state.name = PANDA
    req.robot_state.joint_state.position = np.array(q)
    return CODEC.encode(f"{FK}_Request", req)


def ik_request(
    pose: Any, group: str = "panda_arm", seed: list[float] | None = None, **fields: Any
) -> Any:
    req = CODEC.new(f"{IK}_Request")
    r = req.ik_request
    r.group_name = group
    r.pose_stamped = pose
    r.timeout.sec = 2
    if seed is not None:
        r.robot_state.joint_state.name = PANDA
        r.robot_state.joint_state.position = np.array(seed)
    for k, v in fields.items():
        setattr(r, k, v)
    return req


def one_reply(replies: list[Any], name: str) -> tuple[Any, Any]:
    assert len(replies) == 1, f"expected one reply, got {len(replies)}"
    assert replies[0].ok is not None
    sample = replies[0].ok
    return CODEC.decode(name, sample.payload.to_bytes()), sample


def fk_pose(ros: RmwClient, q: list[float]) -> Any:
    resp, _ = one_reply(ros.call(fk_key(ros), fk_request(q))[0], f"{FK}_Response")
    assert resp.error_code.val == 1, resp.error_code.message
    return resp.pose_stamped[0]


def test_graph_tokens_parse_and_list_both_services(ros: RmwClient) -> None:
    graph = ros.graph()  # every token parses with rmw_zenoh's grammar, or this raises
    nodes = [t for t in graph if t.kind == "NN"]
    assert [(t.namespace, t.node) for t in nodes] == [("/", "ik_service")]
    servers = {t.name: t for t in graph if t.kind == "SS"}
    assert servers[IK_NAME].type_hash == idl.type_hash(IK)
    assert servers[FK_NAME].type_hash == idl.type_hash(FK)
    assert all(t.zid == nodes[0].zid and t.nid == nodes[0].nid for t in servers.values())
    assert ros.service_list() == [(FK_NAME, FK), (IK_NAME, IK)]


def test_compute_fk_matches_the_service_fk(ros: RmwClient, z: zenoh.Session) -> None:
    replies, seq = ros.call(fk_key(ros), fk_request(Q0))
    resp, sample = one_reply(replies, f"{FK}_Response")
    assert str(sample.key_expr) == fk_key(ros)
    att = sample.attachment.to_bytes()
    assert len(att) == 33 and struct.unpack_from("<q", att)[0] == seq and att[17:] == ros.gid
    assert resp.error_code.val == 1 and resp.fk_link_names == ["panda_hand_tcp"]
    ps = resp.pose_stamped[0]
    assert ps.header.frame_id == "panda_link0"
    own = Raw(z).ask(
        keys.svc("panda", "fk"),
        {"v": 1, "joints": {"name": PANDA, "position": Q0}, "tip": "panda_hand_tcp"},
    )
    p, o = ps.pose.position, ps.pose.orientation
    assert [p.x, p.y, p.z] == pytest.approx(own["pose"]["position"], abs=1e-12)
    assert [o.x, o.y, o.z, o.w] == pytest.approx(own["pose"]["orientation"], abs=1e-12)


@pytest.mark.parametrize(
    ("payload", "code"),
    [
        (lambda: fk_request(Q0, link="no_such_link"), -18),  # INVALID_LINK_NAME
        (lambda: fk_request(Q0, frame="elsewhere"), -21),  # FRAME_TRANSFORM_FAILURE
        (lambda: fk_request(Q0[:3]), -17),  # INVALID_ROBOT_STATE: names and positions differ
        (lambda: fk_request([*Q0[:6], 9.0]), -17),  # outside the joint's limits
    ],
)
def test_compute_fk_errors_use_moveit_codes(ros: RmwClient, payload: Any, code: int) -> None:
    resp, _ = one_reply(ros.call(fk_key(ros), payload())[0], f"{FK}_Response")
    assert resp.error_code.val == code, resp.error_code.message
    assert resp.error_code.message and resp.pose_stamped == []


def test_compute_ik_solves_and_echoes_the_attachment(ros: RmwClient) -> None:
    target = fk_pose(ros, Q0)
    req = ik_request(target, seed=[0.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0])
    replies, seq = ros.call(ik_key(ros), CODEC.encode(f"{IK}_Request", req))
    resp, sample = one_reply(replies, f"{IK}_Response")
    assert str(sample.key_expr) == ik_key(ros)
    att = sample.attachment.to_bytes()
    assert len(att) == 33 and struct.unpack_from("<q", att)[0] == seq and att[17:] == ros.gid
    assert resp.error_code.val == 1, resp.error_code.message
    assert resp.error_code.source == "ik_service"
    js = resp.solution.joint_state
    assert list(js.name) == PANDA
    reached = fk_pose(ros, list(js.position))
    want, got = target.pose.position, reached.pose.position
    assert [got.x, got.y, got.z] == pytest.approx([want.x, want.y, want.z], abs=1e-4)
    # The same request encoded by the independent codec decodes to the same fields.
    assert plain(mcap_decode(f"{IK}_Request", CODEC.encode(f"{IK}_Request", req))) == plain(req)


def test_labelled_attachment_gets_a_labelled_reply(ros: RmwClient) -> None:
    gid = bytes(range(16))
    labelled = (
        b"\x0fsequence_number"
        + struct.pack("<q", 41)
        + b"\x10source_timestamp"
        + struct.pack("<q", 5)
        + b"\x0asource_gid\x10"
        + gid
    )
    replies, _ = ros.call(fk_key(ros), fk_request(Q0), attach=labelled)
    resp, sample = one_reply(replies, f"{FK}_Response")
    att = sample.attachment.to_bytes()
    assert resp.error_code.val == 1
    assert len(att) == 77 and att[:16] == labelled[:16]
    assert struct.unpack_from("<q", att, 16)[0] == 41 and att[-16:] == gid


@pytest.mark.parametrize(
    ("change", "code"),
    [
        ({"group": "no_such_group"}, -15),  # INVALID_GROUP_NAME
        ({"ik_link_name": "no_such_link"}, -18),  # INVALID_LINK_NAME
        ({"frame": "somewhere_else"}, -21),  # FRAME_TRANSFORM_FAILURE
        ({"avoid_collisions": True}, -22),  # COLLISION_CHECKING_UNAVAILABLE
        ({"constraints": True}, -16),  # INVALID_GOAL_CONSTRAINTS
        ({"far": True}, -31),  # NO_IK_SOLUTION
    ],
)
def test_compute_ik_refusals_use_moveit_codes(ros: RmwClient, change: dict, code: int) -> None:
    target = fk_pose(ros, Q0)
    if "frame" in change:
        target.header.frame_id = change["frame"]
    if "far" in change:
        target.pose.position.x = 5.0  # out of reach
    fields: dict[str, Any] = {}
    if "ik_link_name" in change:
        fields["ik_link_name"] = change["ik_link_name"]
    if "avoid_collisions" in change:
        fields["avoid_collisions"] = True
    req = ik_request(target, group=change.get("group", "panda_arm"), **fields)
    if "constraints" in change:
        jc = CODEC.new("moveit_msgs/msg/JointConstraint", joint_name="panda_joint1")
        req.ik_request.constraints.joint_constraints = [jc]
    if "far" in change:
        req.ik_request.timeout.sec, req.ik_request.timeout.nanosec = 0, 30_000_000
    resp, _ = one_reply(
        ros.call(ik_key(ros), CODEC.encode(f"{IK}_Request", req))[0], f"{IK}_Response"
    )
    assert resp.error_code.val == code, resp.error_code.message
    assert resp.error_code.message
    if "far" in change:  # an unsolved search answers with its best approximation
        assert list(resp.solution.joint_state.name) == PANDA


def test_missing_attachment_gets_no_reply(ros: RmwClient) -> None:
    assert ros.reaches(fk_key(ros))  # the queryable is there ...
    replies, _ = ros.call(fk_key(ros), fk_request(Q0), attach=None)
    assert replies == []  # ... and drops a request no ROS client could match a reply to
    replies, _ = ros.call(fk_key(ros), fk_request(Q0), attach=bytes(32))
    assert replies == []


def test_wrong_hash_is_listed_but_never_answered(ros: RmwClient) -> None:
    # rmw_zenoh's availability check compares name and type only: the server looks available.
    assert ros.server(IK_NAME, IK_DDS) is not None
    wrong = ros.key(IK_NAME, IK_DDS, "RIHS01_" + "0" * 64)
    assert not ros.reaches(wrong)  # why: no queryable matches the key with the other hash
    req = CODEC.encode(f"{IK}_Request", ik_request(fk_pose(ros, Q0)))
    replies, _ = ros.call(wrong, req, timeout=2.0)
    assert replies == []


def test_a_queryable_that_is_not_complete_is_never_reached() -> None:
    trigger = "std_srvs/srv/Trigger"
    answered = threading.Event()

    def on_query(query: zenoh.Query) -> None:
        answered.set()
        query.reply(
            query.key_expr, b"\x00\x01\x00\x00\x01\x00\x00\x00\x00", attachment=query.attachment
        )

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server_conf = zconf(endpoint)
    server_conf.insert_json5("connect/endpoints", "[]")
    server_conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with zenoh.open(server_conf) as server, zenoh.open(zconf(endpoint)) as client:
        ros = RmwClient(client)
        key = ros.key("/incomplete/demo", idl.dds_type_name(trigger), idl.type_hash(trigger))
        server.declare_queryable(key, on_query, complete=False)
        poll(
            lambda: bool(list(client.get(key, target=zenoh.QueryTarget.ALL, timeout=10.0))),
            10.0,
            "the incomplete queryable to answer a query with target ALL",
        )
        answered.clear()
        assert not ros.reaches(key)  # why: ALL_COMPLETE matches complete queryables only
        replies, _ = ros.call(key, b"\x00\x01\x00\x00\x00", timeout=2.0)
        assert replies == [] and not answered.is_set()


FWD = "std_msgs/msg/Float64MultiArray"
JTC = "trajectory_msgs/msg/JointTrajectory"
Q1 = [-0.2, 0.1, -0.1, -1.7, 0.2, 1.6, 0.4]


def topic_key(name: str, ros_type: str) -> str:
    return f"0/{name.strip('/')}/{idl.dds_type_name(ros_type)}/{idl.type_hash(ros_type)}"


class Recorder:
    """Every sample on one key: (payload, attachment) pairs."""

    def __init__(self, z: zenoh.Session, key: str) -> None:
        self.items: list[tuple[bytes, bytes]] = []
        self.ticks: list[int] = []  # seq of each ref this process received (DROP may lose some)
        self._lock = threading.Lock()
        self.sub = z.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        att = b"" if sample.attachment is None else sample.attachment.to_bytes()
        with self._lock:
            self.items.append((sample.payload.to_bytes(), att))

    def snapshot(self) -> list[tuple[bytes, bytes]]:
        with self._lock:
            return list(self.items)


def check_attachments(items: list[tuple[bytes, bytes]]) -> None:
    seqs = []
    for _, att in items:
        assert len(att) == 33 and att[16] == 16
        seqs.append(struct.unpack_from("<q", att)[0])
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))) and seqs[0] >= 1
    assert len({att[17:] for _, att in items}) == 1  # one publisher GID


@contextlib.contextmanager
def streamed(
    z: zenoh.Session, topic: str, ros_type: str, ros2: dict[str, Any]
) -> Iterator[tuple[Recorder, list[list[float]]]]:
    """A 100 Hz panda session with ``ros2`` options; what its topic carried, and its refs."""
    rec = Recorder(z, topic_key(topic, ros_type))
    refs: list[list[float]] = []
    try:
        with open_session(
            z,
            "panda",
            rate_hz=100,
            initial={"name": PANDA, "position": Q0},
            on_ref=lambda r: (refs.append(list(r["position"])), rec.ticks.append(r["seq"])),
            ros2=ros2,
        ):
            yield rec, refs
    finally:
        rec.sub.undeclare()


def test_session_streams_float64_multi_array_and_resyncs_from_joint_state(
    ros: RmwClient, z: zenoh.Session
) -> None:
    ros2 = {"controller": "forward_position_controller", "decimation": 2}
    with streamed(z, "/forward_position_controller/commands", FWD, ros2) as (rec, refs):
        poll(lambda: len(rec.snapshot()) >= 4, 10.0, "forward controller commands")
        listed = {(t.kind, t.name) for t in ros.graph()}
        assert ("MP", "/forward_position_controller/commands") in listed
        assert ("MS", "/joint_states") in listed
        # A driver's JointState (with a joint the model does not have) re-syncs the session.
        js = CODEC.new(
            "sensor_msgs/msg/JointState",
            name=[*PANDA, "panda_finger_joint1"],
            position=np.array([*Q1, 0.02]),
        )
        with z.declare_publisher(topic_key("/joint_states", "sensor_msgs/msg/JointState")) as pub:

            def resynced() -> bool:
                pub.put(
                    CODEC.encode("sensor_msgs/msg/JointState", js),
                    attachment=attachment(1, bytes(16)),
                )
                last = CODEC.decode(FWD, rec.snapshot()[-1][0])
                return bool(np.allclose(last.data, Q1[::-1], atol=1e-9))

            poll(resynced, 10.0, "the reference to follow the measured joints", 0.05)
    items = rec.snapshot()
    check_attachments(items)
    known = {tuple(r[::-1]) for r in refs}
    for payload, _ in items:
        ours, theirs = CODEC.decode(FWD, payload), mcap_decode(FWD, payload)
        assert plain(ours) == plain(theirs)
        assert ours.layout.dim == [] and ours.layout.data_offset == 0
        assert tuple(ours.data.tolist()) in known  # a reference, in the controller's joint order
    span = max(rec.ticks) - min(rec.ticks) + 1  # ticks run while refs were received
    assert len(items) <= span // 2 + 2  # decimated by 2


def test_session_streams_one_point_joint_trajectories(z: zenoh.Session) -> None:
    ros2 = {"controller": "joint_trajectory_controller", "joint_states": False}
    with streamed(z, "/joint_trajectory_controller/joint_trajectory", JTC, ros2) as (rec, refs):
        poll(lambda: len(rec.snapshot()) >= 3, 10.0, "joint trajectory messages")
    items = rec.snapshot()
    check_attachments(items)
    known = {tuple(r) for r in refs}
    for payload, _ in items:
        ours, theirs = CODEC.decode(JTC, payload), mcap_decode(JTC, payload)
        assert plain(ours) == plain(theirs)
        assert ours.header.stamp.sec == ours.header.stamp.nanosec == 0  # start now
        assert list(ours.joint_names) == PANDA and len(ours.points) == 1
        point = ours.points[0]
        assert tuple(point.positions.tolist()) in known
        assert len(point.velocities) == 0
        assert (point.time_from_start.sec, point.time_from_start.nanosec) == (0, 10_000_000)


def test_session_takes_target_poses_from_a_pose_stamped_topic(
    ros: RmwClient, z: zenoh.Session
) -> None:
    goal = fk_pose(ros, Q1)  # a reachable pose, in panda_link0
    states: list[tuple[str, float]] = []
    ros2 = {"joint_states": False, "pose_topic": "/ik_service/target_pose"}
    with open_session(
        z,
        "panda",
        rate_hz=100,
        initial={"name": PANDA, "position": Q0},
        on_ref=lambda r: states.append((r["state"], r["pos_err"])),
        ros2=ros2,
    ):
        key = topic_key("/ik_service/target_pose", "geometry_msgs/msg/PoseStamped")
        with z.declare_publisher(key) as pub:
            payload = CODEC.encode("geometry_msgs/msg/PoseStamped", goal)

            def converged() -> bool:
                pub.put(payload, attachment=attachment(1, bytes(16)))
                return bool(states) and states[-1][0] == "tracking" and states[-1][1] < 1e-3

            poll(converged, 10.0, "the session to track the PoseStamped target", 0.05)


def test_ros2_session_option_names_unknown_controllers(z: zenoh.Session) -> None:
    from ik_client.errors import ServiceError

    with pytest.raises(ServiceError, match="unknown ros2 controller 'nope'"):
        open_session(
            z, "panda", initial={"name": PANDA, "position": Q0}, ros2={"controller": "nope"}
        )
