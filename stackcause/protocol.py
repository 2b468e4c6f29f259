"""The wire format: the one module that turns messages into bytes and back.

Two conversations cross Zenoh:

- the query API (clients <-> coordinator) on ``stackcause/api/v1/<name>``:
  requests and replies are MessagePack maps by default, JSON when the Zenoh
  encoding of the request says ``application/json`` (the reply then comes back
  as JSON too). Errors are Zenoh error replies with the body
  ``{"code", "message", "field", ...}``.
- rollout jobs (coordinator <-> workers) on ``stackcause/workers/<id>/jobs``,
  where ``<id>`` is ``<name>/<pid>-<zid>``: always MessagePack, with pose and
  outcome arrays as packed little-endian binaries, one message per batch of
  rollouts. Every size is checked before a message is decoded.

Key expressions are defined here too, so every role agrees on them.
"""

from __future__ import annotations

import functools
import json
import math
import re
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from .errors import LimitExceeded, MalformedPayload
from .physics import POSE_WIDTH, BlockBody, RolloutOutcomes, RolloutParameters, Scene, SimSettings

API_VERSION = 1
API_PREFIX = f"stackcause/api/v{API_VERSION}"
QUERY_NAMES = ("stability", "placement", "explain", "sequence", "status")
WORKERS_PREFIX = "stackcause/workers"

MAX_REQUEST_BYTES = 256 * 1024
MAX_MESSAGE_BYTES = 8 * 1024 * 1024
"""The transport's ``max_message_size`` in every shipped configuration: Zenoh drops a larger message while
reassembling it, before it is ever held whole (a request is at most MAX_REQUEST_BYTES; a job of 25 rollouts of
a 32-block tower is about 45 KB)."""
JSON_ENCODINGS = ("application/json", "text/json")
MSGPACK_ENCODING = "application/msgpack"


def api_key(name: str, client: str | None = None) -> str:
    """The key of query ``name``; with ``client``, the form the router's access control binds to that credential."""
    return f"{API_PREFIX}/{name}" + (f"/{client}" if client else "")


MAX_WORKER_CAPACITY = 256
_NAME_CHUNK = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_INCARNATION = re.compile(r"([0-9]{1,10})-([0-9a-f]{1,32})")


def valid_name(name: str) -> bool:
    """A worker or client name: one plain key chunk (no wildcard, no separator)."""
    return isinstance(name, str) and bool(_NAME_CHUNK.fullmatch(name))


def worker_id_for(name: str, pid: int, zid: str) -> str:
    """``<name>/<pid>-<zid>``: the machine's name (its credential, in deploy/) and this process's Zenoh session."""
    return f"{name}/{pid}-{zid}"


def worker_token_key(worker_id: str, backend: str, capacity: int) -> str:
    """Liveliness token of a worker: its id (name and incarnation), backend and capacity in the key."""
    return f"{WORKERS_PREFIX}/{worker_id}/{backend}/{capacity}"


@dataclass(frozen=True)
class WorkerToken:
    worker_id: str  # "<name>/<pid>-<zid>"
    name: str
    pid: int
    zid: str  # the Zenoh session that must hold the token and answer the worker's jobs
    backend: str
    capacity: int


def parse_worker_token(key: str) -> WorkerToken | None:
    """The worker a liveliness token announces, or None for anything else.

    Zenoh's access control decides *who* may declare tokens (in deploy/, each
    worker machine only under its own name) but not what the chunks say, so
    this also refuses names and backends that are not plain names (a ``*``
    would turn the job key into a wildcard reaching every worker), an
    incarnation that is not ``<pid>-<zid>`` and capacities outside
    1..MAX_WORKER_CAPACITY (a huge one would draw every job to one token).
    """
    parts = key.split("/")
    if len(parts) != 6 or "/".join(parts[:2]) != WORKERS_PREFIX:
        return None
    name, incarnation, backend, capacity = parts[2:]
    match = _INCARNATION.fullmatch(incarnation)
    if not (valid_name(name) and match and valid_name(backend) and capacity.isdigit()):
        return None
    if not 1 <= int(capacity) <= MAX_WORKER_CAPACITY:
        return None
    return WorkerToken(f"{name}/{incarnation}", name, int(match.group(1)), match.group(2), backend, int(capacity))


def worker_jobs_key(worker_id: str) -> str:
    return f"{WORKERS_PREFIX}/{worker_id}/jobs"


def worker_cancel_key(worker_id: str) -> str:
    return f"{WORKERS_PREFIX}/{worker_id}/cancel"


def is_json_encoding(encoding: str | None) -> bool:
    return bool(encoding) and str(encoding).split(";")[0].strip().lower() in JSON_ENCODINGS


# --- the query API -----------------------------------------------------------------


MAX_REQUEST_ITEMS = 20_000
"""Values (numbers, strings, list and map entries) a JSON request may hold, counted before it is parsed."""
MAX_REQUEST_ARRAY = 4096
MAX_REQUEST_MAP = 1024
MAX_REQUEST_STRING = 64 * 1024


def decode_request(payload: bytes | None, encoding: str | None) -> Any:
    """Decode a request body; malformed bytes raise InvalidInput (code ``malformed``).

    Size limits come first and are cheap, so that no request holds a decoding thread (and the GIL) for long: at most
    MAX_REQUEST_BYTES, and no MessagePack list, map or string longer than MAX_REQUEST_ARRAY, MAX_REQUEST_MAP and
    MAX_REQUEST_STRING; a JSON body's separators are counted (MAX_REQUEST_ITEMS) before it is parsed. The largest
    request the API has use for (a 64-block tower, 256 candidates) is a few tens of KB."""
    if payload is None or len(payload) == 0:
        raise MalformedPayload("the request has no payload; send a MessagePack or JSON map")
    if len(payload) > MAX_REQUEST_BYTES:
        raise LimitExceeded(
            f"the request is {len(payload)} bytes; the limit is {MAX_REQUEST_BYTES}", field=None, limit=MAX_REQUEST_BYTES
        )
    raw = bytes(payload)
    if is_json_encoding(encoding):
        items = raw.count(b",") + raw.count(b":") + 1
        if items > MAX_REQUEST_ITEMS:
            raise LimitExceeded(f"the request holds about {items} values; the limit is {MAX_REQUEST_ITEMS}",
                                limit=MAX_REQUEST_ITEMS)
        try:
            return json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise MalformedPayload(f"the request is not valid JSON: {exc}") from None
    try:
        return msgpack.unpackb(
            raw,
            raw=False,
            strict_map_key=False,
            max_str_len=MAX_REQUEST_STRING,
            max_bin_len=MAX_REQUEST_STRING,
            max_array_len=MAX_REQUEST_ARRAY,
            max_map_len=MAX_REQUEST_MAP,
            max_ext_len=0,
        )
    except ValueError as exc:
        if "exceeds max" in str(exc):
            raise LimitExceeded(f"the request has a list, map or string over the size limits ({exc}); lists hold at "
                                f"most {MAX_REQUEST_ARRAY} items, maps {MAX_REQUEST_MAP}, strings "
                                f"{MAX_REQUEST_STRING} bytes") from None
        raise MalformedPayload(f"the request is not valid MessagePack ({type(exc).__name__}); JSON needs encoding "
                               "application/json") from None
    except (msgpack.exceptions.ExtraData, msgpack.exceptions.UnpackException, RecursionError) as exc:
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
    parameters: RolloutParameters | None = None


@dataclass
class ResultMessage:
    job_id: str
    worker_id: str
    outcomes: RolloutOutcomes
    compute_s: float


def encode_job(job_id: str, backend: str, scene: Scene, poses: np.ndarray, settings: SimSettings,
               parameters: RolloutParameters | None = None) -> bytes:
    poses = np.ascontiguousarray(poses, dtype="<f8")
    extra = {}
    if parameters is not None:  # per-rollout physical parameters: little-endian float64 arrays by field
        extra["parameters"] = {name: np.ascontiguousarray(getattr(parameters, name), dtype="<f8").tobytes()
                               for name in parameters.FIELDS if getattr(parameters, name) is not None}
    return msgpack.packb(
        {
            **extra,
            "v": API_VERSION,
            "job": job_id,
            "backend": backend,
            "scene": _scene_wire(scene),
            "rollouts": int(poses.shape[0]),
            "poses": poses.tobytes(),
            "settings": _settings_wire(settings),
        },
        use_bin_type=True,
    )


@functools.lru_cache(maxsize=64)
def _scene_wire(scene: Scene) -> list[list[Any]]:
    """A scene as sent in a job (cached: a query sends the same scene in every job; never mutated)."""
    return [[b.name, *b.size_m, b.mass_kg, b.friction] for b in scene.bodies]


@functools.lru_cache(maxsize=64)
def _settings_wire(settings: SimSettings) -> dict[str, Any]:
    """Settings as sent in a job (cached: ``dataclasses.asdict`` per job was most of a job's encoding)."""
    return settings.to_dict()


def decode_job(payload: bytes) -> JobMessage:
    msg = msgpack.unpackb(bytes(payload), raw=False, max_bin_len=MAX_MESSAGE_BYTES, max_array_len=1 << 12,
                          max_map_len=64, max_str_len=1 << 12, max_ext_len=0)
    bodies = tuple(BlockBody(str(r[0]), (float(r[1]), float(r[2]), float(r[3])), float(r[4]), float(r[5])) for r in msg["scene"])
    rollouts = int(msg["rollouts"])
    poses = np.frombuffer(msg["poses"], dtype="<f8").reshape(rollouts, len(bodies), POSE_WIDTH)
    parameters = None
    if msg.get("parameters") is not None:
        template = RolloutParameters()
        fields = {}
        for name, raw in msg["parameters"].items():
            if name not in RolloutParameters.FIELDS:
                raise ValueError(f"unknown physical parameter {name!r}")
            fields[name] = np.frombuffer(raw, dtype="<f8").reshape(template.shape_of(name, rollouts, len(bodies)))
        parameters = RolloutParameters(**fields)
    return JobMessage(str(msg["job"]), str(msg["backend"]), Scene(bodies), poses, SimSettings.from_dict(msg["settings"]),
                      parameters)


def result_bytes_bound(rollouts: int, blocks: int, final_poses: bool) -> int:
    """The most bytes an honest result of such a job can take (checked before decoding a reply)."""
    per_rollout = 1 + blocks + 3 * 8 + 8 + (blocks * POSE_WIDTH * 8 if final_poses else 0)
    return 4096 + rollouts * per_rollout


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
    """Decode a worker's result, checking every array against the rollout and block counts it states.

    Raises ValueError for anything malformed; whether the counts fit the job sent is the dispatcher's check."""
    msg = msgpack.unpackb(bytes(payload), raw=False, max_bin_len=MAX_MESSAGE_BYTES, max_array_len=16,
                          max_map_len=32, max_str_len=1 << 10, max_ext_len=0)
    if not isinstance(msg, dict):
        raise ValueError(f"a result must be a map, got {type(msg).__name__}")
    r, n = int(msg["rollouts"]), int(msg["blocks"])
    if not (0 <= r <= 1 << 20 and 0 <= n <= 1 << 10):
        raise ValueError(f"implausible counts: {r} rollouts of {n} blocks")

    def array(name: str, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
        raw = msg[name]
        if not isinstance(raw, (bytes, bytearray)):
            raise ValueError(f"{name} must be binary, got {type(raw).__name__}")
        width = np.dtype(dtype).itemsize
        if len(raw) != width * math.prod(shape):
            raise ValueError(f"{name} has {len(raw) // width} values, expected {math.prod(shape)} for shape {shape}")
        return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()

    final = msg.get("final_poses")
    outcomes = RolloutOutcomes(
        fell=array("fell", "u1", (r,)).astype(bool),
        block_fell=array("block_fell", "u1", (r, n)).astype(bool),
        max_displacement_m=array("max_displacement_m", "<f8", (r,)),
        max_tilt_deg=array("max_tilt_deg", "<f8", (r,)),
        sim_time_s=array("sim_time_s", "<f8", (r,)),
        final_poses=None if final is None else array("final_poses", "<f8", (r, n, POSE_WIDTH)),
    )
    return ResultMessage(str(msg["job"]), str(msg["worker"]), outcomes, float(msg.get("compute_s", 0.0)))
