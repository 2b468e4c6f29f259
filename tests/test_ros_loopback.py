"""ROS 2 clients on the farm: an independent rmw_zenoh client (zenoh-ros2-sdk) against the ROS shell.

Real parts only: an embedded farm (coordinator + a MuJoCo worker process), the ROS shell on the farm's
Zenoh session, and zenoh-ros2-sdk, a pure-Python rmw_zenoh client that knows nothing of stackcause: it is
handed the package's interface files (and the upstream ones they use, written from rosbags' store) in a
folder, discovers our services through liveliness tokens, computes the service type hashes itself, and
sends CDR with rmw_zenoh's attachments. Its own service-hash code names a service's parts ``pkg/srv/...``
even for an action's services (zenoh_ros2_sdk/utils.py, compute_service_type_hash), so for the three action
services it is given the hashes ROS's generator recorded (type_hashes.json), not ours.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path

import pytest

import zenoh_ros2_sdk as sdk  # noqa: E402  (the [ros-test] extra, installed by ./dev)

from stackcause.coordinator.embedded import EmbeddedFarm  # noqa: E402
from stackcause.ros import rmw  # noqa: E402
from stackcause.ros.frames import Frames, Transform  # noqa: E402
from stackcause.ros.interfaces import PACKAGE_DIR, UPSTREAM_TYPES, load_interfaces, read_package  # noqa: E402
from stackcause.ros.shell import RosConfig, RosShell  # noqa: E402

pytestmark = [pytest.mark.farm]

GOLDEN = json.loads((PACKAGE_DIR / "type_hashes.json").read_text())["hashes"]
NODE = "/stackcause"


def _msg_text(fields) -> str:
    from rosbags.typesys.base import Nodetype

    def name(desc):
        kind, rest = desc
        if kind == Nodetype.BASE:
            return rest[0]
        if kind == Nodetype.NAME:
            return rest
        inner, size = rest
        return f"{name(inner)}[{size}]" if kind == Nodetype.ARRAY else f"{name(inner)}[{'<=' + str(size) if size else ''}]"

    return "".join(f"{name(desc)} {field}\n" for field, desc in fields)


@pytest.fixture(scope="module")
def messages_dir(tmp_path_factory) -> Path:
    """The folder zenoh-ros2-sdk reads definitions from: <pkg>/<msg|srv|action>/<Name>.<msg|srv>."""
    from rosbags.typesys import Stores, get_typestore

    root = tmp_path_factory.mktemp("ros_messages")
    upstream = get_typestore(Stores.ROS2_JAZZY)
    for type_name in UPSTREAM_TYPES:
        path = root / f"{type_name}.msg"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(_msg_text(upstream.fielddefs[type_name][1]))
    cancel = root / "action_msgs" / "srv" / "CancelGoal.srv"
    cancel.parent.mkdir(parents=True, exist_ok=True)
    cancel.write_text("action_msgs/msg/GoalInfo goal_info\n---\nint8 return_code\naction_msgs/msg/GoalInfo[] goals_canceling\n")
    for folder in ("msg", "srv"):
        (root / "stackcause_interfaces" / folder).mkdir(parents=True, exist_ok=True)
    for path in (PACKAGE_DIR / "msg").glob("*.msg"):
        (root / "stackcause_interfaces" / "msg" / path.name).write_text(path.read_text())
    bodies, services, actions = read_package()
    # The .srv files with their type references written out (stackcause_interfaces/msg/Tower for Tower): the
    # SDK registers a service's parts in rosbags, which resolves a bare name in a service relative to
    # pkg/srv/msg/ rather than to the package's messages as ROS does. The definitions (and hashes) are the same.
    for service in services:
        name = service.rsplit("/", 1)[1]
        (root / "stackcause_interfaces" / "srv" / f"{name}.srv").write_text(
            bodies[f"{service}_Request"] + "---\n" + bodies[f"{service}_Response"])
    # an action's parts, as rosidl derives them, one file each
    for action in actions:
        for part in ("_Goal", "_Result", "_Feedback", "_FeedbackMessage"):
            path = root / f"{action}{part}.msg"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(bodies[action + part])
        for service in ("_SendGoal", "_GetResult"):
            text = bodies[f"{action}{service}_Request"] + "---\n" + bodies[f"{action}{service}_Response"]
            for kind in ("action", "srv"):  # the SDK registers a service's parts under srv/
                path = root / "stackcause_interfaces" / kind / f"{action.rsplit('/', 1)[1]}{service}.srv"
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(text)
    return root


@pytest.fixture(scope="module")
def farm():
    with EmbeddedFarm(workers=1, backend="mujoco", loopback_tcp=True) as f:  # the ROS 2 SDK speaks TCP only
        yield f


@pytest.fixture(scope="module")
def shell(farm):
    frames = Frames("table", {"base_link": Transform((0.2, -0.1, 0.0), (0.0, 0.0, 0.7071067811865476, 0.7071067811865476))})
    with RosShell(farm.session, RosConfig(domain_id=7, frames=frames)) as s:
        yield s


@pytest.fixture(scope="module")
def ros(farm, shell, messages_dir):
    """zenoh-ros2-sdk's session (a separate Zenoh peer, connected to the farm's endpoint) and its registry."""
    from zenoh_ros2_sdk import message_registry
    from zenoh_ros2_sdk.session import ZenohSession

    # The SDK clones interface repositories from the internet for a definition it is not handed: never here.
    fetch = message_registry.get_repository_for_package
    message_registry.get_repository_for_package = lambda package: None
    message_registry._registry = None
    message_registry.get_registry(str(messages_dir))
    port = int(farm.endpoint.rsplit(":", 1)[1])
    session = ZenohSession.get_instance("127.0.0.1", port)
    for action in ("Place", "Explain"):  # an action's goal and result, which its services' parts refer to
        for part in ("Goal", "Result"):
            assert message_registry.load_message_type(f"stackcause_interfaces/action/{action}_{part}")
    yield port
    session.close()
    message_registry._registry = None
    message_registry.get_repository_for_package = fetch


def _client(ros, name, srv_type, **kwargs):
    return sdk.ROS2ServiceClient(name, srv_type, domain_id=7, router_port=ros, timeout=60.0, **kwargs)


def _definitions(srv_file: Path) -> dict[str, str]:
    request, response = srv_file.read_text().split("---\n")
    return {"request_definition": request, "response_definition": response}


def _tower(frame="table"):
    return {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": frame},
            "blocks": [_block("base", 0.0, 0.025), _block("top", 0.004, 0.075)]}


def _block(name, x, z, mass=0.1):
    return {"name": name, "pose": {"position": {"x": x, "y": 0.0, "z": z},
                                   "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "size": {"x": 0.05, "y": 0.05, "z": 0.05}, "mass_kg": mass, "friction": 0.5}


def test_discovery_lists_the_node_services_and_actions(ros):
    from zenoh_ros2_sdk import get_service_names_and_types

    deadline = time.monotonic() + 10
    services: dict[str, list[str]] = {}
    while time.monotonic() < deadline:
        services = dict(get_service_names_and_types(domain_id=7, router_port=ros, timeout=1.0))
        if f"{NODE}/explain/_action/cancel_goal" in services:
            break
    assert services[f"{NODE}/stability"] == ["stackcause_interfaces/srv/Stability"]
    assert services[f"{NODE}/status"] == ["stackcause_interfaces/srv/Status"]
    for action, ros_type in (("place", "Place"), ("explain", "Explain")):
        base = f"{NODE}/{action}/_action"
        assert services[f"{base}/send_goal"] == [f"stackcause_interfaces/action/{ros_type}_SendGoal"]
        assert services[f"{base}/get_result"] == [f"stackcause_interfaces/action/{ros_type}_GetResult"]
        assert services[f"{base}/cancel_goal"] == ["action_msgs/srv/CancelGoal"]


def test_action_topics_and_node_are_announced(farm, shell):
    """ros2 action list needs all five entities; ros2 node list the node token."""
    tokens = [str(r.ok.key_expr) for r in farm.session.liveliness().get("@ros2_lv/7/**", timeout=2.0) if r.ok]
    ours = [rmw.parse_token(t) for t in tokens if f"/{shell._zid}/" in t]
    assert any(t.kind == rmw.NODE and t.node == "stackcause" for t in ours)
    by_name = {(t.kind, t.name): t for t in ours if t.name}
    for action in ("place", "explain"):
        feedback = by_name[(rmw.PUBLISHER, f"{NODE}/{action}/_action/feedback")]
        status = by_name[(rmw.PUBLISHER, f"{NODE}/{action}/_action/status")]
        assert status.dds_type == "action_msgs::msg::dds_::GoalStatusArray_" and status.qos == rmw.ACTION_STATUS_QOS
        assert feedback.type_hash == GOLDEN[f"stackcause_interfaces/action/{action.title()}_FeedbackMessage"]


def test_stability_call_from_a_ros_client(ros, messages_dir):
    client = _client(ros, f"{NODE}/stability", "stackcause_interfaces/srv/Stability")
    try:
        assert client.type_hash == GOLDEN["stackcause_interfaces/srv/Stability"]  # computed by the SDK itself
        request_cls = client.request_msg_class
        req = _build(client, request_cls, {"tower": _tower(), "sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002,
                                                                                "sigma_yaw_rad": 0.0},
                                           "samples": 40, "seed": 3, "backend": ""})
        response = client.call(**req)
        assert response is not None and response.success, response
        assert response.error.code == ""
        assert response.stands.samples == 40 and 0.0 <= response.stands.p <= 1.0
        assert response.stands.ci_low <= response.stands.p <= response.stands.ci_high
        assert [b.name for b in response.blocks] == ["base", "top"]
        assert response.backend == "mujoco" and response.rollouts == 40
    finally:
        client.close()


def test_status_call(ros):
    client = _client(ros, f"{NODE}/status", "stackcause_interfaces/srv/Status")
    try:
        response = client.call()
        assert response.success and response.default_backend == "mujoco"
        assert len(response.workers) == 1 and response.workers[0].backend == "mujoco"
    finally:
        client.close()


@pytest.mark.parametrize("change, code, field", [
    ({"frame_id": "camera_link"}, "unknown_frame", "tower.header.frame_id"),
    ({"mass_kg": 0.0}, "invalid_tower", "tower.blocks[1].mass_kg"),
    ({"samples": 10**9}, "limit_exceeded", "samples"),
    ({"backend": "nosuch"}, "unknown_backend", "backend"),  # what the API says (docs/api.md)
])
def test_bad_stability_requests_get_a_ros_level_error(ros, change, code, field):
    client = _client(ros, f"{NODE}/stability", "stackcause_interfaces/srv/Stability")
    try:
        tower = _tower(change.get("frame_id", "table"))
        if "mass_kg" in change:
            tower["blocks"][1]["mass_kg"] = change["mass_kg"]
        req = _build(client, client.request_msg_class, {
            "tower": tower, "sensor_noise": {"sigma_x_m": 0.0, "sigma_y_m": 0.0, "sigma_yaw_rad": 0.0},
            "samples": change.get("samples", 10), "seed": 0, "backend": change.get("backend", "")})
        started = time.monotonic()
        response = client.call(**req)
        assert response is not None and time.monotonic() - started < 30
        assert not response.success
        assert (response.error.code, response.error.field) == (code, field), response.error
        assert response.error.message
    finally:
        client.close()


def test_truncated_and_wrongly_typed_payloads_get_an_error_response(farm, shell):
    """Raw rmw_zenoh requests (as a client with another definition would send them): never a hang."""
    itf = load_interfaces()
    key = shell.endpoints[f"{NODE}/stability"]
    attachment = rmw.Attachment(1, time.time_ns(), bytes(range(16))).to_bytes()
    good = itf.serialize(itf.new("stackcause_interfaces/srv/Stability_Request", samples=5),
                         "stackcause_interfaces/srv/Stability_Request")
    for payload in (good[:9], b"\x00\x01\x00\x00" + b"\xff" * 3, b""):
        replies = list(farm.session.get(key, payload=payload, attachment=attachment, timeout=10.0))
        assert len(replies) == 1 and replies[0].ok is not None
        answer = itf.deserialize(replies[0].ok.payload.to_bytes(), "stackcause_interfaces/srv/Stability_Response")
        assert not answer.success and answer.error.code == "malformed"
        echoed = rmw.parse_attachment(replies[0].ok.attachment.to_bytes())
        assert echoed.sequence_number == 1 and echoed.gid == bytes(range(16))
    replies = list(farm.session.get(key, payload=good, timeout=10.0))  # no attachment: cannot be correlated
    assert len(replies) == 1 and replies[0].err is not None
    assert b"attachment" in replies[0].err.payload.to_bytes()


def test_labelled_attachment_is_answered_in_its_own_form(farm, shell):
    itf = load_interfaces()
    key = shell.endpoints[f"{NODE}/status"]
    request = itf.serialize(itf.new("stackcause_interfaces/srv/Status_Request"), "stackcause_interfaces/srv/Status_Request")
    sent = rmw.Attachment(41, time.time_ns(), bytes(range(16)), rmw.LABELLED)
    replies = list(farm.session.get(key, payload=request, attachment=sent.to_bytes(), timeout=10.0))
    assert len(replies) == 1 and replies[0].ok is not None
    echoed = rmw.parse_attachment(replies[0].ok.attachment.to_bytes())
    assert (echoed.form, echoed.sequence_number, echoed.gid) == (rmw.LABELLED, 41, sent.gid)
    assert echoed.source_timestamp_ns >= sent.source_timestamp_ns
    assert itf.deserialize(replies[0].ok.payload.to_bytes(), "stackcause_interfaces/srv/Status_Response").success


def test_a_client_with_another_hash_gets_told_and_we_log_it(farm, shell, caplog):
    wrong = rmw.data_key(7, f"{NODE}/stability", "stackcause_interfaces/srv/Stability", "RIHS01_" + "0" * 64)
    with caplog.at_level(logging.WARNING, logger="stackcause.ros"):
        replies = list(farm.session.get(wrong, payload=b"\x00\x01\x00\x00", timeout=10.0))
        token = rmw.Node(7, "0123456789abcdef0123456789abcdef", 0, "old_robot").entity_token(
            4, rmw.CLIENT, f"{NODE}/stability", "stackcause_interfaces/srv/Stability", "RIHS01_" + "1" * 64,
            rmw.SERVICE_QOS)
        with farm.session.liveliness().declare_token(token):
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and "old_robot" not in caplog.text:
                time.sleep(0.05)
    assert len(replies) == 1 and replies[0].err is not None
    text = replies[0].err.payload.to_bytes().decode()
    assert GOLDEN["stackcause_interfaces/srv/Stability"] in text and "RIHS01_" + "0" * 64 in text
    assert "RIHS01_" + "0" * 64 in caplog.text
    assert "old_robot" in caplog.text and "RIHS01_" + "1" * 64 in caplog.text


# -- actions -------------------------------------------------------------------------------------------------

def _action_clients(ros, messages_dir, action, ros_type):
    base = f"{NODE}/{action}/_action"
    folder = messages_dir / "stackcause_interfaces" / "action"
    send = _client(ros, f"{base}/send_goal", f"stackcause_interfaces/action/{ros_type}_SendGoal",
                   type_hash=GOLDEN[f"stackcause_interfaces/action/{ros_type}_SendGoal"],
                   **_definitions(folder / f"{ros_type}_SendGoal.srv"))
    result = _client(ros, f"{base}/get_result", f"stackcause_interfaces/action/{ros_type}_GetResult",
                     type_hash=GOLDEN[f"stackcause_interfaces/action/{ros_type}_GetResult"],
                     **_definitions(folder / f"{ros_type}_GetResult.srv"))
    cancel = _client(ros, f"{base}/cancel_goal", "action_msgs/srv/CancelGoal")
    return send, result, cancel


def _build(client, cls, values):
    """A request of the SDK's own (rosbags) classes from nested dicts."""
    store = client.session_mgr.store
    typename = client.request_store_type

    def make(type_name, data):
        fields = store.fielddefs[type_name][1]
        kwargs = {}
        for name, desc in fields:
            kwargs[name] = convert(desc, data.get(name))
        return store.types[type_name](**kwargs)

    def convert(desc, value):
        import numpy as np
        from rosbags.typesys.base import Nodetype

        kind, rest = desc
        if kind == Nodetype.NAME:
            return make(rest, value or {})
        if kind == Nodetype.BASE:
            if value is None:
                return "" if rest[0] == "string" else (False if rest[0] == "bool" else 0)
            return value
        inner, _ = rest
        if inner[0] == Nodetype.BASE and inner[1][0] != "string":
            return np.array(value if value is not None else [], dtype=inner[1][0] if inner[1][0] != "bool" else bool)
        return [convert(inner, v) for v in (value or [])]

    return {name: convert(desc, values.get(name)) for name, desc in store.fielddefs[typename][1]}


def _status_of(status_array, goal_id) -> int | None:
    for s in status_array.status_list:
        if bytes(s.goal_info.goal_id.uuid) == goal_id.tobytes():
            return int(s.status)
    return None


PLACE_GOAL = {
    "tower": _tower("base_link"),
    "block": {"name": "next", "size": {"x": 0.05, "y": 0.05, "z": 0.05}, "mass_kg": 0.1, "friction": 0.5},
    "sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002, "sigma_yaw_rad": 0.0},
    "actuation_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003, "sigma_yaw_rad": 0.0},
    "grid": 3, "threshold": 0.9, "samples_per_candidate": 20, "strategy": "centroid", "support": "",
    "exhaustive": False, "given_standing": True, "seed": 1, "backend": "",
}


def test_placement_goal_feedback_result_and_status(ros, messages_dir, shell):
    import numpy as np

    send, result, cancel = _action_clients(ros, messages_dir, "place", "Place")
    feedback, statuses = [], []
    feedback_sub = sdk.ROS2Subscriber(f"{NODE}/place/_action/feedback", "stackcause_interfaces/action/Place_FeedbackMessage",
                                      feedback.append, domain_id=7, router_port=ros)
    status_sub = sdk.ROS2Subscriber(f"{NODE}/place/_action/status", "action_msgs/msg/GoalStatusArray",
                                    statuses.append, domain_id=7, router_port=ros)
    try:
        assert feedback_sub.type_hash == GOLDEN["stackcause_interfaces/action/Place_FeedbackMessage"]
        time.sleep(0.5)  # the subscriber's declaration reaches the shell's publisher
        goal_id = np.frombuffer(os.urandom(16), dtype=np.uint8).copy()
        accepted = send.call(**_build(send, None, {"goal_id": {"uuid": goal_id}, "goal": PLACE_GOAL}))
        assert accepted.accepted
        outcome = result.call(**_build(result, None, {"goal_id": {"uuid": goal_id}}))
        assert outcome.status == 4, outcome  # SUCCEEDED
        res = outcome.result
        assert res.success, res.error
        assert res.pose.header.frame_id == "base_link"
        assert res.stands.samples == 20 and len(res.candidates) == 9 and res.support == "top"
        # the chosen pose is on the top block, in base_link: the block's centre 5 cm above the top block's centre
        assert res.pose.pose.position.z == pytest.approx(0.125, abs=2e-3)
        assert abs(res.pose.pose.position.x - 0.004) < 0.026 and abs(res.pose.pose.position.y) < 0.026
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not feedback:
            time.sleep(0.05)
        assert feedback, "no feedback message arrived"
        assert bytes(feedback[0].goal_id.uuid) == goal_id.tobytes()
        assert 0 < feedback[-1].feedback.rollouts_done <= feedback[-1].feedback.rollouts_planned
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not any(_status_of(a, goal_id) == 4 for a in statuses):
            time.sleep(0.05)
        seen = [_status_of(a, goal_id) for a in statuses]
        assert 2 in seen and seen[-1] == 4, seen  # EXECUTING, then SUCCEEDED
        # Transient local: the status publisher's cache answers a late subscriber's history query, the one
        # rmw_zenoh's advanced subscriber sends. (The SDK's own late-joiner query finds no publisher for a
        # name of several segments: it writes only the leading / of the topic as %.)
        key = shell._actions[f"{NODE}/place"].status_key
        cached = [r.ok for r in shell.session.get(f"{key}/@adv/pub/{shell._zid}/**?_anyke;_max=1", timeout=5.0) if r.ok]
        assert len(cached) == 1
        latest = load_interfaces().deserialize(cached[0].payload.to_bytes(), "action_msgs/msg/GoalStatusArray")
        assert _status_of(latest, goal_id) == 4
        # a finished goal cannot be cancelled any more
        answer = cancel.call(**_build(cancel, None, {"goal_info": {"goal_id": {"uuid": goal_id}}}))
        assert answer.return_code == 3  # ERROR_GOAL_TERMINATED
    finally:
        feedback_sub.close()
        status_sub.close()
        for c in (send, result, cancel):
            c.close()


def test_cancelling_a_goal_cancels_its_query_on_the_farm(ros, messages_dir, shell):
    import numpy as np

    send, result, cancel = _action_clients(ros, messages_dir, "place", "Place")
    try:
        goal = dict(PLACE_GOAL, grid=9, samples_per_candidate=200, exhaustive=True, seed=2)  # long: 16 200 rollouts
        goal_id = np.frombuffer(os.urandom(16), dtype=np.uint8).copy()
        assert send.call(**_build(send, None, {"goal_id": {"uuid": goal_id}, "goal": goal})).accepted
        box = {}
        waiter = threading.Thread(target=lambda: box.update(r=result.call(**_build(result, None, {
            "goal_id": {"uuid": goal_id}}))))
        waiter.start()
        time.sleep(1.0)
        answer = cancel.call(**_build(cancel, None, {"goal_info": {"goal_id": {"uuid": goal_id}}}))
        assert answer.return_code == 0 and [bytes(g.goal_id.uuid) for g in answer.goals_canceling] == [goal_id.tobytes()]
        waiter.join(30)
        outcome = box["r"]
        assert outcome.status == 5, outcome  # CANCELED
        assert not outcome.result.success and outcome.result.error.code == "cancelled"
        status = shell.client.status()
        assert status["queries_cancelled"] >= 1 and status["queries_active"] == 0
        unknown = cancel.call(**_build(cancel, None, {"goal_info": {"goal_id": {"uuid": np.ones(16, np.uint8)}}}))
        assert unknown.return_code == 2  # ERROR_UNKNOWN_GOAL_ID
        missing = result.call(**_build(result, None, {"goal_id": {"uuid": np.ones(16, np.uint8)}}))
        assert missing.status == 0  # STATUS_UNKNOWN
    finally:
        for c in (send, result, cancel):
            c.close()


def test_an_invalid_goal_is_aborted_with_the_reason(ros, messages_dir):
    import numpy as np

    send, result, cancel = _action_clients(ros, messages_dir, "place", "Place")
    try:
        goal = dict(PLACE_GOAL, strategy="bogus")
        goal_id = np.frombuffer(os.urandom(16), dtype=np.uint8).copy()
        assert send.call(**_build(send, None, {"goal_id": {"uuid": goal_id}, "goal": goal})).accepted
        outcome = result.call(**_build(result, None, {"goal_id": {"uuid": goal_id}}))
        assert outcome.status == 6  # ABORTED
        assert (outcome.result.error.code, outcome.result.error.field) == ("invalid_input", "strategy")
    finally:
        for c in (send, result, cancel):
            c.close()


def test_explanation_goal(ros, messages_dir):
    """design.md's 1-D toy (examples/episode_toy.json) as a typed goal: the release error is the top cause."""
    import numpy as np

    send, result, cancel = _action_clients(ros, messages_dir, "explain", "Explain")
    try:
        goal = {
            "tower": {"header": {"frame_id": "table"},
                      "blocks": [dict(_block("base", 0.0, 0.02), size={"x": 0.04, "y": 0.04, "z": 0.04})]},
            "sensor_noise": {"sigma_x_m": 0.003}, "actuation_noise": {"sigma_x_m": 0.006},
            "block": {"name": "placed", "size": {"x": 0.04, "y": 0.04, "z": 0.04}, "mass_kg": 0.1, "friction": 0.5},
            "command": {"position": {"x": 0.008}, "orientation": {"w": 1.0}}, "fell": True,
            "has_release_pose": True, "release_pose": {"position": {"x": 0.03}, "orientation": {"w": 1.0}},
            "release_sigma_m": 0.0005, "final_tolerance_m": 0.01, "samples": 40, "grid": 0, "given_standing": True,
            "seed": 0, "backend": "",
        }
        goal_id = np.frombuffer(os.urandom(16), dtype=np.uint8).copy()
        assert send.call(**_build(send, None, {"goal_id": {"uuid": goal_id}, "goal": goal})).accepted
        outcome = result.call(**_build(result, None, {"goal_id": {"uuid": goal_id}}))
        assert outcome.status == 4, outcome
        res = outcome.result
        assert res.success, res.error
        assert res.top_cause == "actuation" and res.causes[0].variable == "actuation"
        assert res.causes[0].pn.p > 0.9 and res.causes[0].pns.samples > 0
        assert "released" in res.summary and res.accepted == 40
    finally:
        for c in (send, result, cancel):
            c.close()


def test_domain_node_name_and_namespace_are_configurable(farm):
    config = RosConfig(domain_id=3, node_name="planner", namespace="/robot1")
    with RosShell(farm.session, config) as other:
        keys = other.endpoints
        assert keys["/robot1/planner/stability"].startswith("3/robot1/planner/stability/stackcause_interfaces::srv::dds_::Stability_/RIHS01_")
        assert "/robot1/planner/place/_action/send_goal" in keys
        tokens = [str(r.ok.key_expr) for r in farm.session.liveliness().get("@ros2_lv/3/**", timeout=2.0) if r.ok]
        assert f"@ros2_lv/3/{other._zid}/0/0/NN/%/%robot1/planner" in tokens


def test_closing_the_shell_cancels_its_running_goals_on_the_farm(farm):
    """A shell that stops leaves no query running for nobody (raw rmw_zenoh requests, no SDK)."""
    import numpy as np

    itf = load_interfaces()
    shell = RosShell(farm.session, RosConfig(domain_id=9)).start()
    try:
        key = shell.endpoints["/stackcause/place/_action/send_goal"]
        goal = itf.deserialize(itf.serialize(itf.new("stackcause_interfaces/action/Place_Goal"),
                                             "stackcause_interfaces/action/Place_Goal"), "stackcause_interfaces/action/Place_Goal")
        goal.tower.header.frame_id = "table"
        block = itf.new("stackcause_interfaces/msg/Block", name="base", mass_kg=0.1, friction=0.5)
        block.size.x = block.size.y = block.size.z = 0.05
        block.pose.position.z, block.pose.orientation.w = 0.025, 1.0
        goal.tower.blocks = [block]
        goal.block.size.x = goal.block.size.y = goal.block.size.z = 0.05
        goal.block.mass_kg, goal.block.friction, goal.block.name = 0.1, 0.5, "placed"
        goal.sensor_noise.sigma_x_m = goal.actuation_noise.sigma_x_m = 0.003
        goal.grid, goal.threshold, goal.samples_per_candidate, goal.strategy = 9, 0.9, 500, "centroid"
        goal.exhaustive, goal.given_standing = True, True
        request = itf.new("stackcause_interfaces/action/Place_SendGoal_Request",
                          goal_id=itf.new("unique_identifier_msgs/msg/UUID", uuid=np.arange(16, dtype=np.uint8)),
                          goal=goal)
        payload = itf.serialize(request, "stackcause_interfaces/action/Place_SendGoal_Request")
        attachment = rmw.Attachment(1, time.time_ns(), bytes(16)).to_bytes()
        replies = list(farm.session.get(key, payload=payload, attachment=attachment, timeout=10.0))
        answer = itf.deserialize(replies[0].ok.payload.to_bytes(), "stackcause_interfaces/action/Place_SendGoal_Response")
        assert answer.accepted
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and shell.client.status()["queries_active"] == 0:
            time.sleep(0.05)
        assert shell.client.status()["queries_active"] == 1
    finally:
        shell.close()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and shell.client.status()["queries_active"]:
        time.sleep(0.1)
    assert shell.client.status()["queries_active"] == 0
