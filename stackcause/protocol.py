"""The wire format: the one module that turns messages into bytes and back.

Two conversations cross Zenoh:

- the query API (clients <-> coordinator) on ``stackcause/api/v1/<name>``:
  requests and replies are MessagePack maps by default, JSON when the Zenoh
  encoding of the request says ``application/json`` (the reply then comes back
  as JSON too). Errors are Zenoh error replies with the body
  ``{"code", "message", "field", ...}``.
- rollout jobs (coordinator <-> workers) on ``stackcause/workers/<id>/jobs``:
  always MessagePack, with pose and outcome arrays as packed little-endian
  binaries, one message per batch of rollouts.

Key expressions are defined here too, so every role agrees on them.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from .errors import LimitExceeded, MalformedPayload
from .physics import POSE_WIDTH, BlockBody, RolloutOutcomes, Scene, SimSettings

API_VERSION = 1
API_PREFIX = f"stackcause/api/v{API_VERSION}"
QUERY_NAMES = ("stability", "placement", "explain", "status")
WORKERS_PREFIX = "stackcause/workers"

MAX_REQUEST_BYTES = 4 * 1024 * 1024
JSON_ENCODINGS = ("application/json", "text/json")
MSGPACK_ENCODING = "application/msgpack"


def api_key(name: str) -> str:
    return f"{API_PREFIX}/{name}"


def worker_token_key(worker_id: str, backend: str, capacity: int) -> str:
    """Liveliness token of a worker: its id, backend and capacity in the key."""
    return f"{WORKERS_PREFIX}/{worker_id}/{backend}/{capacity}"


MAX_WORKER_CAPACITY = 256
_NAME_CHUNK = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def parse_worker_token(key: str) -> tuple[str, str, int] | None:
    """``(id, backend, capacity)`` of a worker's token, or None for anything else.

    Zenoh's access control decides *who* may declare tokens under
    ``stackcause/workers/**`` but not what the chunks say, so this also refuses
    ids and backends that are not plain names (a ``*`` id would turn the job key
    into a wildcard reaching every worker) and capacities outside
    1..MAX_WORKER_CAPACITY (a huge one would draw every job to one token).
    """
    parts = key.split("/")
    if len(parts) != 5 or "/".join(parts[:2]) != WORKERS_PREFIX:
        return None
    worker_id, backend, capacity = parts[2], parts[3], parts[4]
    if not (_NAME_CHUNK.fullmatch(worker_id) and _NAME_CHUNK.fullmatch(backend) and capacity.isdigit()):
        return None
    if not 1 <= int(capacity) <= MAX_WORKER_CAPACITY:
        return None
    return worker_id, backend, int(capacity)


def worker_jobs_key(worker_id: str) -> str:
    return f"{WORKERS_PREFIX}/{worker_id}/jobs"


def worker_cancel_key(worker_id: str) -> str:
    return f"{WORKERS_PREFIX}/{worker_id}/cancel"


def is_json_encoding(encoding: str | None) -> bool:
    return bool(encoding) and str(encoding).split(";")[0].strip().lower() in JSON_ENCODINGS


# --- the query API -----------------------------------------------------------------


def decode_request(payload: bytes | None, encoding: str | None) -> Any:
    """Decode a request body; malformed bytes raise InvalidInput (code ``malformed``)."""
    if payload is None or len(payload) == 0:
        raise MalformedPayload("the request has no payload; send a MessagePack or JSON map")
    if len(payload) > MAX_REQUEST_BYTES:
        raise LimitExceeded(
            f"the request is {len(payload)} bytes; the limit is {MAX_REQUEST_BYTES}", field=None, limit=MAX_REQUEST_BYTES
        )
    if is_json_encoding(encoding):
        try:
            return json.loads(bytes(payload).decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise MalformedPayload(f"the request is not valid JSON: {exc}") from None
    try:
        return msgpack.unpackb(
            bytes(payload),
            raw=False,
            strict_map_key=False,
            max_str_len=1 << 20,
            max_bin_len=1 << 20,
            max_array_len=1 << 16,
            max_map_len=1 << 12,
            max_ext_len=0,
        )
    except (ValueError, msgpack.exceptions.ExtraData, msgpack.exceptions.UnpackException, RecursionError) as exc:
        kind = "truncated or has trailing bytes" if isinstance(exc, msgpack.exceptions.ExtraData) else "not valid MessagePack"
        raise MalformedPayload(f"the request is {kind} ({type(exc).__name__}); JSON needs encoding application/json") from None
    except Exception as exc:  # msgpack raises a few odd types (StackError, TypeError on unhashable keys)
        raise MalformedPayload(f"the request could not be decoded: {type(exc).__name__}: {exc}") from None


def encode_message(obj: Any, as_json: bool = False) -> bytes:
    if as_json:
        return json.dumps(_json_safe(obj), allow_nan=False).encode("utf-8")
    return msgpack.packb(obj, use_bin_type=True)


def decode_message(payload: bytes, as_json: bool = False) -> Any:
    if as_json:
        return json.loads(bytes(payload).decode("utf-8"))
    return msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False)


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, bytes):
        return obj.hex()
    return obj


# --- rollout jobs --------------------------------------------------------------------


@dataclass(frozen=True)
class JobMessage:
    job_id: str
    backend: str
    scene: Scene
    poses: np.ndarray
    settings: SimSettings


@dataclass
class ResultMessage:
    job_id: str
    worker_id: str
    outcomes: RolloutOutcomes
    compute_s: float


def encode_job(job_id: str, backend: str, scene: Scene, poses: np.ndarray, settings: SimSettings) -> bytes:
    poses = np.ascontiguousarray(poses, dtype="<f8")
    return msgpack.packb(
        {
            "v": API_VERSION,
            "job": job_id,
            "backend": backend,
            "scene": [[b.name, *b.size_m, b.mass_kg, b.friction] for b in scene.bodies],
            "rollouts": int(poses.shape[0]),
            "poses": poses.tobytes(),
            "settings": settings.to_dict(),
        },
        use_bin_type=True,
    )


def decode_job(payload: bytes) -> JobMessage:
    msg = msgpack.unpackb(bytes(payload), raw=False)
    bodies = tuple(BlockBody(str(r[0]), (float(r[1]), float(r[2]), float(r[3])), float(r[4]), float(r[5])) for r in msg["scene"])
    rollouts = int(msg["rollouts"])
    poses = np.frombuffer(msg["poses"], dtype="<f8").reshape(rollouts, len(bodies), POSE_WIDTH)
    return JobMessage(str(msg["job"]), str(msg["backend"]), Scene(bodies), poses, SimSettings.from_dict(msg["settings"]))


def encode_result(job_id: str, worker_id: str, outcomes: RolloutOutcomes, compute_s: float) -> bytes:
    return msgpack.packb(
        {
            "v": API_VERSION,
            "job": job_id,
            "worker": worker_id,
            "rollouts": len(outcomes),
            "blocks": int(outcomes.block_fell.shape[1]),
            "fell": np.ascontiguousarray(outcomes.fell, dtype=np.uint8).tobytes(),
            "block_fell": np.ascontiguousarray(outcomes.block_fell, dtype=np.uint8).tobytes(),
            "max_displacement_m": np.ascontiguousarray(outcomes.max_displacement_m, dtype="<f8").tobytes(),
            "max_tilt_deg": np.ascontiguousarray(outcomes.max_tilt_deg, dtype="<f8").tobytes(),
            "sim_time_s": np.ascontiguousarray(outcomes.sim_time_s, dtype="<f8").tobytes(),
            "final_poses": None
            if outcomes.final_poses is None
            else np.ascontiguousarray(outcomes.final_poses, dtype="<f8").tobytes(),
            "compute_s": float(compute_s),
        },
        use_bin_type=True,
    )


def decode_result(payload: bytes) -> ResultMessage:
    msg = msgpack.unpackb(bytes(payload), raw=False)
    r, n = int(msg["rollouts"]), int(msg["blocks"])
    final = msg.get("final_poses")
    outcomes = RolloutOutcomes(
        fell=np.frombuffer(msg["fell"], dtype=np.uint8).astype(bool),
        block_fell=np.frombuffer(msg["block_fell"], dtype=np.uint8).astype(bool).reshape(r, n),
        max_displacement_m=np.frombuffer(msg["max_displacement_m"], dtype="<f8").copy(),
        max_tilt_deg=np.frombuffer(msg["max_tilt_deg"], dtype="<f8").copy(),
        sim_time_s=np.frombuffer(msg["sim_time_s"], dtype="<f8").copy(),
        final_poses=None if final is None else np.frombuffer(final, dtype="<f8").reshape(r, n, POSE_WIDTH).copy(),
    )
    if len(outcomes) != r:
        raise ValueError(f"result for {msg['job']} has {len(outcomes)} rollouts, expected {r}")
    return ResultMessage(str(msg["job"]), str(msg["worker"]), outcomes, float(msg.get("compute_s", 0.0)))
