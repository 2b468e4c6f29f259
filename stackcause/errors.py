"""Every error a stackcause user can get is a named class here.

    StackcauseError                  base; carries a stable ``code``
    ├── InvalidInput                 a request, tower or episode broke a rule
    │   │                            (``field`` names where, ``limit`` the rule)
    │   ├── MalformedPayload         the bytes are not MessagePack/JSON at all
    │   ├── InvalidTower             a tower file is malformed or physically impossible
    │   ├── UnknownFrame             a ROS pose is in a frame with no transform to the table frame
    │   ├── InvalidCatalog           a block catalogue (perception) is malformed or inconsistent
    │   ├── InvalidCamera            a camera file has impossible intrinsics or extrinsics
    │   ├── PerceptionError          an image or marker list cannot be turned into a tower
    │   │   ├── UnknownMarker        a marker seen is on no catalogue block and not on the table board
    │   │   ├── BlockNotSeen         no marker of a catalogue block is seen (occluded, out of view)
    │   │   ├── MarkersDisagree      two markers of one block put it in different places
    │   │   └── NoTableBoard         no table board in view and no camera-to-table transform given
    │   └── LimitExceeded            a sample count, grid or payload is over a configured limit
    ├── UnknownQuery                 no such query name on the API
    ├── BackendError
    │   ├── UnknownBackend           no plugin registers that backend name
    │   ├── BackendUnavailable       the plugin is registered but its engine is not installed
    │   └── SimulationFailed         the engine raised or diverged during a rollout
    ├── FarmError
    │   ├── NoWorkers                no live worker serves the requested backend
    │   ├── Busy                     the coordinator's bounded queues are full; retry later
    │   ├── QueryTimeout             the query did not finish within its deadline
    │   ├── QueryCancelled           the client that asked cancelled the query
    │   └── CoordinatorUnreachable   the client found no coordinator on the API key
    └── ContradictoryEvidence        the evidence has zero probability under the model

Each error turns into the wire body ``{"code", "message", "field", ...}`` with
:meth:`StackcauseError.to_wire` and back with :func:`from_wire`, so the client
raises the same class the coordinator raised.
"""

from __future__ import annotations

from typing import Any


class StackcauseError(Exception):
    code = "error"

    def __init__(self, message: str, *, field: str | None = None, **details: Any):
        super().__init__(message)
        self.message = message
        self.field = field
        self.details = details

    def to_wire(self) -> dict[str, Any]:
        body: dict[str, Any] = {"code": self.code, "message": self.message, "field": self.field}
        for key, value in self.details.items():
            body[key] = _plain(value)
        return body

    def __str__(self) -> str:
        """``file: field: message`` (a ``file`` detail names the file the input came from)."""
        where = [str(part) for part in (self.details.get("file"), self.field) if part]
        return ": ".join([*where, self.message])


class InvalidInput(StackcauseError):
    code = "invalid_input"


class MalformedPayload(InvalidInput):
    code = "malformed"


class InvalidTower(InvalidInput):
    code = "invalid_tower"


class UnknownFrame(InvalidInput):
    code = "unknown_frame"


class LimitExceeded(InvalidInput):
    code = "limit_exceeded"


class InvalidCatalog(InvalidInput):
    code = "invalid_catalog"


class InvalidCamera(InvalidInput):
    code = "invalid_camera"


class PerceptionError(InvalidInput):
    code = "perception_failed"


class UnknownMarker(PerceptionError):
    code = "unknown_marker"


class BlockNotSeen(PerceptionError):
    code = "block_not_seen"


class MarkersDisagree(PerceptionError):
    code = "markers_disagree"


class NoTableBoard(PerceptionError):
    code = "no_table_board"


class UnknownQuery(StackcauseError):
    code = "unknown_query"


class BackendError(StackcauseError):
    code = "backend_error"


class UnknownBackend(BackendError):
    code = "unknown_backend"


class BackendUnavailable(BackendError):
    code = "backend_unavailable"


class SimulationFailed(BackendError):
    code = "simulation_failed"


class FarmError(StackcauseError):
    code = "farm_error"


class NoWorkers(FarmError):
    code = "no_workers"


class Busy(FarmError):
    code = "busy"


class QueryTimeout(FarmError):
    code = "timeout"


class QueryCancelled(FarmError):
    code = "cancelled"


class CoordinatorUnreachable(FarmError):
    code = "unreachable"


class ContradictoryEvidence(StackcauseError):
    code = "contradictory_evidence"


_BY_CODE: dict[str, type[StackcauseError]] = {}


def _collect(cls: type[StackcauseError]) -> None:
    _BY_CODE.setdefault(cls.code, cls)
    for sub in cls.__subclasses__():
        _collect(sub)


_collect(StackcauseError)


def from_wire(body: Any) -> StackcauseError:
    """Rebuild the error a coordinator sent; unknown codes become the base class."""
    if not isinstance(body, dict):
        return StackcauseError(f"malformed error reply: {body!r}")
    cls = _BY_CODE.get(str(body.get("code")), StackcauseError)
    details = {k: v for k, v in body.items() if k not in ("code", "message", "field")}
    err = cls(str(body.get("message", "")), field=body.get("field"), **details)
    if cls is StackcauseError and body.get("code"):
        err.code = str(body["code"])
    return err


def _plain(value: Any) -> Any:
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return str(value)
