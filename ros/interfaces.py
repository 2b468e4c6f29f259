"""The ROS 2 interfaces of stackcause: a CDR typestore and RIHS01 type hashes, from the interface files.

The interface package ``ros/stackcause_interfaces`` (ament, .msg/.srv/.action) is the single source of truth.
At start the ROS shell reads those files into a rosbags typestore (rosbags does the CDR; nothing here
touches bytes) and computes every type's RIHS01 hash (REP-2011) from the same definitions, with the two
things rosidl does that rosbags does not:

- ``char`` is hashed as ``uint8``: rosidl's msg-to-IDL step maps msg ``char`` to IDL ``uint8`` before the
  hash is taken, while rosbags hashes it as type id 13 (``char``). Both are one byte on the wire, so the
  rewrite changes the hash only. ``service_msgs/msg/ServiceEventInfo`` (``char[16] client_gid``) is in
  every service's hash, so without this every service hash is wrong.
- Services and actions get rosidl's synthetic types: ``<srv>`` = {request_message, response_message,
  event_message}, ``<srv>_Event`` = {info, request[<=1], response[<=1]}, and for an action the goal,
  result and feedback messages, the ``_SendGoal`` and ``_GetResult`` services and ``_FeedbackMessage``.

rosbags names service parts ``pkg/srv/msg/Name_Request``; ROS names them ``pkg/srv/Name_Request``. The
definitions are parsed under rosbags' names and renamed to ROS's before they are registered.

``tests/test_ros_interfaces.py`` holds these hashes to ``stackcause_interfaces/type_hashes.json``, which
ROS's own generator produced (``ros/tools/record_type_hashes.sh``), and to upstream values.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

PACKAGE = "stackcause_interfaces"
PACKAGE_DIR = Path(__file__).resolve().parent / PACKAGE

# The upstream types our interfaces use, with the ROS 2 Jazzy definitions from rosbags' store
# (Jazzy, Kilted and Rolling agree on all of them: their generated type hashes are identical).
UPSTREAM_TYPES = (
    "builtin_interfaces/msg/Time",
    "std_msgs/msg/Header",
    "std_msgs/msg/String",  # not used; hashed as a check against the upstream value
    "geometry_msgs/msg/Point",
    "geometry_msgs/msg/Quaternion",
    "geometry_msgs/msg/Pose",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/Vector3",
    "unique_identifier_msgs/msg/UUID",
    "action_msgs/msg/GoalInfo",
    "action_msgs/msg/GoalStatus",
    "action_msgs/msg/GoalStatusArray",
    "service_msgs/msg/ServiceEventInfo",
)

# action_msgs/srv/CancelGoal is not in rosbags' store (it carries messages, not services).
CANCEL_GOAL = "action_msgs/srv/CancelGoal"
CANCEL_GOAL_REQUEST = "action_msgs/msg/GoalInfo goal_info\n"
CANCEL_GOAL_RESPONSE = "int8 return_code\naction_msgs/msg/GoalInfo[] goals_canceling\n"

PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
                        "uint32", "int64", "uint64", "string", "wstring"})


@dataclass(frozen=True)
class Interfaces:
    """A typestore with every type the ROS shell speaks, and their RIHS01 hashes."""

    typestore: Any
    hashes: dict[str, str]
    services: tuple[str, ...]  # ROS service types, e.g. stackcause_interfaces/srv/Stability
    actions: tuple[str, ...]   # ROS action types, e.g. stackcause_interfaces/action/Place

    def hash(self, type_name: str) -> str:
        return self.hashes[type_name]

    def new(self, type_name: str, **values: Any) -> Any:
        """A message of ``type_name`` with ``values``; every other field zero, empty or false, recursively."""
        cls = self.typestore.types[type_name]
        fields = self.typestore.fielddefs[type_name][1]
        kwargs = {}
        for name, desc in fields:
            kwargs[name] = values.pop(name) if name in values else self._zero(desc)
        if values:
            raise TypeError(f"{type_name} has no field {sorted(values)[0]!r}")
        return cls(**kwargs)

    def _zero(self, desc: Any) -> Any:
        import numpy as np
        from rosbags.typesys.base import Nodetype

        kind, rest = desc
        if kind == Nodetype.BASE:
            return _zero_base(rest[0])
        if kind == Nodetype.NAME:
            return self.new(rest)
        inner, size = rest
        if kind == Nodetype.ARRAY:
            if inner[0] == Nodetype.BASE and inner[1][0] != "string":
                return np.zeros(size, dtype=_numpy_dtype(inner[1][0]))
            return [self._zero(inner) for _ in range(size)]
        if inner[0] == Nodetype.BASE and inner[1][0] != "string":
            return np.zeros(0, dtype=_numpy_dtype(inner[1][0]))
        return []

    def serialize(self, message: Any, type_name: str) -> bytes:
        """CDR (little-endian, with the 4-byte encapsulation header), as rmw_zenoh sends it."""
        return bytes(self.typestore.serialize_cdr(message, type_name))

    def deserialize(self, payload: bytes, type_name: str) -> Any:
        return self.typestore.deserialize_cdr(payload, type_name)


def _zero_base(name: str) -> Any:
    if name == "string":
        return ""
    if name == "bool":
        return False
    if name.startswith("float"):
        return 0.0
    return 0


def _numpy_dtype(name: str) -> str:
    return {"bool": "bool", "byte": "uint8", "char": "uint8"}.get(name, name)


# -- reading the interface files ------------------------------------------------------------------


def _qualify(text: str, package: str, kind: str, siblings: set[str]) -> str:
    """Write every type reference of a .msg body as ``pkg/<kind>/Name`` (rosidl's resolution, made explicit).

    A bare name is a message of this package, unless it names a part of the same interface (``siblings``,
    e.g. ``Place_Goal`` inside an action), which lives under ``kind`` (srv or action)."""
    out = []
    for line in text.splitlines():
        body, hash_, comment = line.partition("#")
        stripped = body.strip()
        if not stripped:
            out.append(line)
            continue
        type_token, rest = stripped.split(None, 1) if " " in stripped else (stripped, "")
        base, bracket, suffix = type_token.partition("[")
        base_name = base.split("<=")[0]
        if base_name in PRIMITIVES or _is_constant(rest):
            out.append(line)
            continue
        parts = base.split("/")
        if len(parts) == 1:
            qualified = f"{package}/{kind}/{base}" if base in siblings else f"{package}/msg/{base}"
        elif len(parts) == 2:
            qualified = f"{parts[0]}/msg/{parts[1]}"
        else:
            qualified = base
        out.append(f"{qualified}{bracket}{suffix} {rest}" + (f" {hash_}{comment}" if hash_ else ""))
    return "\n".join(out) + "\n"


def _is_constant(rest: str) -> bool:
    """``NAME=value`` after the type: a constant, not a field (constants are never nested types)."""
    head = rest.split("#", 1)[0]
    return "=" in head.split(None, 1)[0] if head.strip() else False


def _parse(text: str, ros_name: str) -> dict[str, Any]:
    """Parse one message body into rosbags' typesdict under the ROS name (see the module docstring)."""
    from rosbags.typesys import get_types_from_msg

    placeholder = ros_name.replace("/srv/", "/msg/").replace("/action/", "/msg/") if "/msg/" not in ros_name \
        else ros_name
    parsed = get_types_from_msg(text, placeholder)
    (consts, fields), = parsed.values()
    return {ros_name: (consts, _rename_fields(fields))}


def _rename_fields(fields: list[Any]) -> list[Any]:
    return [(name, _rename_desc(desc)) for name, desc in fields]


def _rename_desc(desc: Any) -> Any:
    """rosbags' ``pkg/srv/msg/X`` back to ``pkg/srv/X``, and ``char`` to ``uint8`` (see the module docstring)."""
    from rosbags.typesys.base import Nodetype

    kind, rest = desc
    if kind == Nodetype.BASE:
        return (kind, ("uint8", rest[1])) if rest[0] == "char" else desc
    if kind == Nodetype.NAME:
        return (kind, rest.replace("/srv/msg/", "/srv/").replace("/action/msg/", "/action/"))
    inner, size = rest
    return (kind, (_rename_desc(inner), size))


def _split(text: str, parts: int, where: Path) -> list[str]:
    sections = re.split(r"^---\s*$", text, flags=re.MULTILINE)
    if len(sections) != parts:
        raise ValueError(f"{where}: expected {parts} sections separated by ---, found {len(sections)}")
    return sections


def _service_types(package: str, kind: str, name: str, request: str, response: str) -> dict[str, str]:
    """Message bodies of a service and rosidl's synthetic types around it (all references qualified)."""
    full = f"{package}/{kind}/{name}"
    return {
        f"{full}_Request": request,
        f"{full}_Response": response,
        f"{full}_Event": (f"service_msgs/msg/ServiceEventInfo info\n{full}_Request[<=1] request\n"
                          f"{full}_Response[<=1] response\n"),
        full: (f"{full}_Request request_message\n{full}_Response response_message\n"
               f"{full}_Event event_message\n"),
    }


def _action_types(package: str, name: str, goal: str, result: str, feedback: str) -> dict[str, str]:
    full = f"{package}/action/{name}"
    types = {f"{full}_Goal": goal, f"{full}_Result": result, f"{full}_Feedback": feedback}
    types.update(_service_types(package, "action", f"{name}_SendGoal",
                                f"unique_identifier_msgs/msg/UUID goal_id\n{full}_Goal goal\n",
                                "bool accepted\nbuiltin_interfaces/msg/Time stamp\n"))
    types.update(_service_types(package, "action", f"{name}_GetResult",
                                "unique_identifier_msgs/msg/UUID goal_id\n",
                                f"int8 status\n{full}_Result result\n"))
    types[f"{full}_FeedbackMessage"] = f"unique_identifier_msgs/msg/UUID goal_id\n{full}_Feedback feedback\n"
    types[full] = (f"{full}_Goal goal\n{full}_Result result\n{full}_Feedback feedback\n"
                   f"{full}_SendGoal send_goal_service\n{full}_GetResult get_result_service\n"
                   f"{full}_FeedbackMessage feedback_message\n")
    return types


def read_package(package_dir: Path = PACKAGE_DIR) -> tuple[dict[str, str], tuple[str, ...], tuple[str, ...]]:
    """Every message body of the interface package, qualified, keyed by ROS type name; its services; its actions."""
    package = package_dir.name
    bodies: dict[str, str] = {}
    services, actions = [], []
    for path in sorted((package_dir / "msg").glob("*.msg")):
        bodies[f"{package}/msg/{path.stem}"] = _qualify(path.read_text(), package, "msg", set())
    for path in sorted((package_dir / "srv").glob("*.srv")):
        name = path.stem
        request, response = (_qualify(s, package, "srv", set()) for s in _split(path.read_text(), 2, path))
        bodies.update(_service_types(package, "srv", name, request, response))
        services.append(f"{package}/srv/{name}")
    for path in sorted((package_dir / "action").glob("*.action")):
        name = path.stem
        goal, result, feedback = (_qualify(s, package, "action", set()) for s in _split(path.read_text(), 3, path))
        bodies.update(_action_types(package, name, goal, result, feedback))
        actions.append(f"{package}/action/{name}")
    return bodies, tuple(services), tuple(actions)


@lru_cache(maxsize=4)
def load_interfaces(package_dir: Path = PACKAGE_DIR) -> Interfaces:
    """The typestore and hashes of the interface package (and of action_msgs/srv/CancelGoal)."""
    from rosbags.typesys import Stores, get_typestore

    upstream = get_typestore(Stores.ROS2_JAZZY)
    typestore = get_typestore(Stores.EMPTY)
    types: dict[str, Any] = {}
    for name in UPSTREAM_TYPES:
        consts, fields = upstream.fielddefs[name]
        types[name] = (consts, _rename_fields(fields))
    bodies, services, actions = read_package(package_dir)
    bodies.update(_service_types("action_msgs", "srv", "CancelGoal", CANCEL_GOAL_REQUEST, CANCEL_GOAL_RESPONSE))
    for name, body in bodies.items():
        types.update(_parse(body, name))
    typestore.register(types)
    hashes = {name: typestore.hash_rihs01(name) for name in sorted(types)}
    return Interfaces(typestore=typestore, hashes=hashes, services=services, actions=actions)
