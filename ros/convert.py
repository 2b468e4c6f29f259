"""Typed ROS messages to the query API's requests, and its answers back to typed ROS messages (pure).

The requests, plans and answers are the API's (docs/api.md); this module only renames and transforms:
poses from the request's frame to the table frame on the way in, the chosen pose back on the way out;
``mass_kg`` for the API's ``mass``; a ROS ``bool`` outcome for ``"fell"``/``"stood"``. Validation stays
with the coordinator, so a ROS request is refused for the same reasons, with the same codes, as any other;
:func:`ros_field` renames the API's field in an error to the ROS request's field.
"""

from __future__ import annotations

import math
import re
import time
from typing import Any


from stackcause.errors import InvalidInput, StackcauseError

from .frames import Frames, Transform, yaw_and_tilt
from .interfaces import Interfaces

MAX_COMMAND_TILT_RAD = math.radians(2.0)


def _xyz(v: Any) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def _xyzw(q: Any) -> list[float]:
    return [float(q.x), float(q.y), float(q.z), float(q.w)]


def noise(msg: Any) -> dict[str, float]:
    return {"sigma_x_m": float(msg.sigma_x_m), "sigma_y_m": float(msg.sigma_y_m),
            "sigma_yaw_rad": float(msg.sigma_yaw_rad)}


def block_spec(msg: Any) -> dict[str, Any]:
    return {"name": msg.name, "size": _xyz(msg.size), "mass": float(msg.mass_kg), "friction": float(msg.friction)}


def tower(msg: Any, frames: Frames, field: str = "tower") -> tuple[dict[str, Any], Transform]:
    """The API's tower in the table frame, and the transform of the request's frame to it."""
    transform = frames.to_table(msg.header.frame_id, f"{field}.header.frame_id")
    blocks = []
    for b in msg.blocks:
        position, orientation = transform.apply(_xyz(b.pose.position), _xyzw(b.pose.orientation))
        blocks.append({"name": b.name, "size": _xyz(b.size), "mass": float(b.mass_kg), "friction": float(b.friction),
                       "position": [float(v) for v in position], "orientation": [float(v) for v in orientation]})
    return {"blocks": blocks}, transform


def _backend(request: dict[str, Any], name: str) -> dict[str, Any]:
    if name:
        request["backend"] = name
    return request


def stability_request(req: Any, frames: Frames) -> dict[str, Any]:
    api_tower, _ = tower(req.tower, frames)
    return _backend({"tower": api_tower, "sensor_noise": noise(req.sensor_noise), "samples": int(req.samples),
                     "seed": int(req.seed)}, req.backend)


def placement_request(goal: Any, frames: Frames) -> tuple[dict[str, Any], Transform]:
    api_tower, transform = tower(goal.tower, frames)
    request: dict[str, Any] = {
        "tower": api_tower, "block": block_spec(goal.block), "sensor_noise": noise(goal.sensor_noise),
        "actuation_noise": noise(goal.actuation_noise), "grid": int(goal.grid), "threshold": float(goal.threshold),
        "samples_per_candidate": int(goal.samples_per_candidate), "strategy": goal.strategy,
        "exhaustive": bool(goal.exhaustive), "given_standing": bool(goal.given_standing), "seed": int(goal.seed),
    }
    if goal.support:
        request["support"] = goal.support
    if len(goal.yaws_rad):
        request["yaws"] = [float(y) for y in goal.yaws_rad]
    return _backend(request, goal.backend), transform


def _planar(pose: Any, transform: Transform, field: str) -> dict[str, float]:
    position, orientation = transform.apply(_xyz(pose.position), _xyzw(pose.orientation))
    yaw, tilt = yaw_and_tilt(orientation)
    if not all(math.isfinite(v) for v in [*position, yaw]):
        raise InvalidInput("must be finite", field=field)
    if tilt > MAX_COMMAND_TILT_RAD:
        raise InvalidInput(f"is tilted {math.degrees(tilt):.1f} degrees from the table's z axis; a placement is "
                           f"x, y and a yaw (at most {math.degrees(MAX_COMMAND_TILT_RAD):g} degrees of tilt)",
                           field=f"{field}.orientation", limit=MAX_COMMAND_TILT_RAD)
    return {"x": float(position[0]), "y": float(position[1]), "yaw": float(yaw)}


def explain_request(goal: Any, frames: Frames) -> dict[str, Any]:
    api_tower, transform = tower(goal.tower, frames)
    episode: dict[str, Any] = {
        "tower": api_tower, "sensor_noise": noise(goal.sensor_noise), "actuation_noise": noise(goal.actuation_noise),
        "block": block_spec(goal.block), "action": _planar(goal.command, transform, "command"),
        "outcome": "fell" if goal.fell else "stood",
    }
    evidence: dict[str, Any] = {}
    if goal.has_release_pose:
        evidence["release_pose"] = {**_planar(goal.release_pose, transform, "release_pose"),
                                    "sigma_m": float(goal.release_sigma_m),
                                    "sigma_yaw_rad": float(goal.release_sigma_yaw_rad)}
    if len(goal.final_positions):
        blocks = {}
        for p in goal.final_positions:
            position, _ = transform.apply(_xyz(p.position), [0.0, 0.0, 0.0, 1.0])
            blocks[p.name] = [float(v) for v in position]
        evidence["final_poses"] = {"blocks": blocks, "tolerance_m": float(goal.final_tolerance_m)}
    if evidence:
        episode["evidence"] = evidence
    request: dict[str, Any] = {"episode": episode, "samples": int(goal.samples), "grid": int(goal.grid),
                               "given_standing": bool(goal.given_standing), "seed": int(goal.seed)}
    if goal.min_accepted:
        request["min_accepted"] = int(goal.min_accepted)
        if goal.max_samples:
            request["max_samples"] = int(goal.max_samples)
    elif goal.max_samples:
        request["max_samples"] = int(goal.max_samples)  # the API says why that alone is refused
    return _backend(request, goal.backend)


# -- answers ------------------------------------------------------------------------------------------

_FIELD_RENAMES = [
    (r"^episode\.action", "command"), (r"^episode\.evidence\.release_pose", "release_pose"),
    (r"^episode\.evidence\.final_poses(\.blocks)?", "final_positions"), (r"^episode\.outcome", "fell"),
    (r"^episode\.", ""), (r"^yaws", "yaws_rad"), (r"\.mass$", ".mass_kg"),
    (r"\.position(\[\d\])?$", r".pose.position"), (r"\.orientation(\[\d\])?$", r".pose.orientation"),
]


def ros_field(api_field: str | None) -> str:
    """The API's name of a request field, as the ROS request calls it (e.g. ``tower.blocks[1].mass_kg``)."""
    if not api_field:
        return ""
    out = api_field
    for pattern, replacement in _FIELD_RENAMES:
        out = re.sub(pattern, replacement, out)
    return out


def error_msg(itf: Interfaces, exc: StackcauseError | None) -> Any:
    if exc is None:
        return itf.new("stackcause_interfaces/msg/Error")
    return itf.new("stackcause_interfaces/msg/Error", code=exc.code, message=exc.message, field=ros_field(exc.field))


def failure(itf: Interfaces, type_name: str, exc: StackcauseError, **values: Any) -> Any:
    """A response or result of ``type_name`` that says what went wrong: success false, the error filled in."""
    return itf.new(type_name, success=False, error=error_msg(itf, exc), **values)


def probability(itf: Interfaces, p: Any, ci: Any, samples: Any) -> Any:
    lo, hi = ci if ci is not None else (float("nan"), float("nan"))
    return itf.new("stackcause_interfaces/msg/Probability", p=float("nan") if p is None else float(p),
                   ci_low=float(lo), ci_high=float(hi), samples=int(samples or 0))


def stability_response(itf: Interfaces, answer: dict[str, Any]) -> Any:
    blocks = [itf.new("stackcause_interfaces/msg/BlockFall", name=b["name"], p_fell=float(b["p_fell"]))
              for b in answer["blocks"]]
    return itf.new("stackcause_interfaces/srv/Stability_Response", success=True, error=error_msg(itf, None),
                   stands=probability(itf, answer["p_stable"], answer["ci"], answer["samples"]),
                   stood=int(answer["stood"]), blocks=blocks, rollouts=int(answer["rollouts"]),
                   backend=answer.get("backend", ""), elapsed_s=float(answer.get("elapsed_s", 0.0)))


def status_response(itf: Interfaces, answer: dict[str, Any]) -> Any:
    workers = [itf.new("stackcause_interfaces/msg/WorkerStatus", id=w["id"], backend=w["backend"],
                       capacity=int(w["capacity"]), jobs_in_flight=int(w["jobs_in_flight"]),
                       jobs_done=int(w["jobs_done"]), rollouts_done=int(w["rollouts_done"]),
                       quarantined=bool(w["quarantined"])) for w in answer["workers"]]
    return itf.new("stackcause_interfaces/srv/Status_Response", success=True, error=error_msg(itf, None),
                   default_backend=answer["default_backend"], workers=workers,
                   jobs_in_flight=int(answer["jobs_in_flight"]), queries_active=int(answer["queries_active"]),
                   queries_limit=int(answer["queries_limit"]), queries_completed=int(answer["queries_completed"]),
                   queries_cancelled=int(answer.get("queries_cancelled", 0)),
                   rollouts_completed=int(answer["rollouts_completed"]),
                   rollouts_per_s=float(answer["rollouts_per_s"]))


def stamp_now(itf: Interfaces) -> Any:
    ns = time.time_ns()
    return itf.new("builtin_interfaces/msg/Time", sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def placement_result(itf: Interfaces, answer: dict[str, Any], transform: Transform, frame_id: str) -> Any:
    chosen = answer["chosen"]
    back = transform.inverse()
    position, orientation = back.apply([chosen["x"], chosen["y"], chosen["z"]], chosen["orientation"])
    pose = itf.new("geometry_msgs/msg/PoseStamped",
                   header=itf.new("std_msgs/msg/Header", stamp=stamp_now(itf), frame_id=frame_id),
                   pose=itf.new("geometry_msgs/msg/Pose",
                                position=itf.new("geometry_msgs/msg/Point", **dict(zip("xyz", map(float, position)))),
                                orientation=itf.new("geometry_msgs/msg/Quaternion",
                                                    **dict(zip("xyzw", map(float, orientation))))))
    grid = answer["grid"]
    candidates = [itf.new("stackcause_interfaces/msg/Candidate", u_m=float(c["u"]), v_m=float(c["v"]),
                          yaw_rad=float(c.get("yaw_rel", 0.0)),
                          stands=probability(itf, c["p"], c["ci"], c["samples"]), cleared=bool(c["cleared"]))
                  for c in grid["candidates"]]
    return itf.new("stackcause_interfaces/action/Place_Result", success=True, error=error_msg(itf, None), pose=pose,
                   stands=probability(itf, chosen["p_stable"], chosen["ci"], chosen["samples"]),
                   cleared=len(answer["cleared"]), reason=answer.get("reason", ""), note=answer.get("note", ""),
                   support=grid.get("support", ""), candidates=candidates, rollouts=int(answer["rollouts"]),
                   rollouts_simulated=int(answer.get("rollouts_simulated", answer["rollouts"])),
                   backend=answer.get("backend", ""), elapsed_s=float(answer.get("elapsed_s", 0.0)))


def explain_result(itf: Interfaces, answer: dict[str, Any]) -> Any:
    causes = []
    for c in answer["causes"]:
        causes.append(itf.new(
            "stackcause_interfaces/msg/Cause", variable=c["variable"], label=c.get("label", ""),
            magnitude_m=float(c["value"]["magnitude_m"]["mean"]) if c.get("value") else 0.0,
            pn=probability(itf, c["pn"]["value"], c["pn"]["ci"], c["pn"]["samples"]),
            ps=probability(itf, c["ps"]["value"], c["ps"]["ci"], c["ps"]["samples"]),
            pns=probability(itf, c["pns"]["value"], c["pns"]["ci"], c["pns"]["samples"]),
            trivial=bool(c.get("trivial", False))))
    return itf.new("stackcause_interfaces/action/Explain_Result", success=True, error=error_msg(itf, None),
                   summary=answer.get("summary", ""), causes=causes, top_cause=answer.get("top_cause") or "",
                   top_separated=bool(answer.get("top_separated", False)), accepted=int(answer.get("accepted", 0)),
                   acceptance_rate=float(answer.get("acceptance_rate", 0.0)), rollouts=int(answer["rollouts"]),
                   backend=answer.get("backend", ""), elapsed_s=float(answer.get("elapsed_s", 0.0)))
