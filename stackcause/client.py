"""``stackcause.Client``: the Python face of the query API.

    with stackcause.Client("tcp/127.0.0.1:7447") as client:
        answer = client.stability(load_tower("examples/tower5.json"), samples=500, seed=1)

Every call is one Zenoh get on ``stackcause/api/v1/<name>``; error replies come
back as the :mod:`stackcause.errors` class the coordinator raised.
"""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Sequence

from . import defaults, protocol
from .errors import CoordinatorUnreachable, InvalidInput, QueryTimeout, StackcauseError, from_wire
from .tower import Tower, load_tower

ProgressCallback = Callable[[int, int], None]


class Client:
    """A connection to a coordinator.

    ``connect`` is one endpoint or several (``tcp/host:port``); ``config_file``
    a zenoh JSON5 file for TLS, credentials and the like. ``session`` reuses an
    open Zenoh session instead (the client then does not close it).

    Every keyword default is :mod:`stackcause.defaults`, the same as the CLI's
    and the API's (docs/api.md): in particular no noise unless you give it.
    """

    def __init__(
        self,
        connect: str | Sequence[str] | None = None,
        *,
        config_file: str | Path | None = None,
        session: Any = None,
        timeout_s: float = defaults.TIMEOUT_S,
        mode: str = "client",
    ):
        from .zenoh_config import make_config

        self.timeout_s = timeout_s
        self._owns_session = session is None
        if session is None:
            import zenoh

            from .zenoh_config import open_checked, zenoh_error_text

            endpoints = [connect] if isinstance(connect, str) else list(connect or [])
            try:
                session = open_checked(make_config(mode=mode, connect=endpoints, config_file=config_file), config_file)
            except zenoh.ZError as exc:
                raise CoordinatorUnreachable(
                    f"cannot reach a coordinator at {', '.join(endpoints) or 'the configured endpoints'}: "
                    f"{zenoh_error_text(exc)}",
                    field="connect",
                ) from None
        self.session = session

    def close(self) -> None:
        if self._owns_session and self.session is not None:
            self.session.close()
        self.session = None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- queries ------------------------------------------------------------------

    def stability(
        self,
        tower: Tower | dict[str, Any] | str | Path,
        *,
        samples: int = defaults.SAMPLES,
        seed: int = defaults.SEED,
        sensor_sigma_m: float = defaults.SENSOR_SIGMA_M,
        sensor_sigma_yaw_rad: float = defaults.SENSOR_SIGMA_YAW_RAD,
        backend: str | None = None,
        settings: dict[str, Any] | None = None,
        progress: ProgressCallback | None = None,
    ) -> dict[str, Any]:
        """P(tower stands | observation, do(A = NULL)) with a 95% interval.

        Without sensor noise the answer is ``deterministic``: one rollout of the observed tower, ``ci`` [p, p]."""
        request: dict[str, Any] = {
            "tower": _tower_dict(tower),
            "samples": samples,
            "seed": seed,
            "sensor_noise": {"sigma_x_m": sensor_sigma_m, "sigma_y_m": sensor_sigma_m, "sigma_yaw_rad": sensor_sigma_yaw_rad},
        }
        if backend is not None:
            request["backend"] = backend
        if settings:
            request["settings"] = settings
        return self.query("stability", request, progress=progress)

    def explain(
        self,
        episode: dict[str, Any] | str | Path,
        *,
        samples: int = defaults.EXPLAIN_SAMPLES,
        seed: int = defaults.SEED,
        backend: str | None = None,
        progress: ProgressCallback | None = None,
        **options: Any,
    ) -> dict[str, Any]:
        """Why did the tower fall (or stand)? PN, PS, PNS per explanation variable (docs/explain.md).

        ``episode`` is an episode object or the path of an episode file; ``options``
        are the other request fields (``contrast_samples``, ``variables``, ``grid``, ...).
        """
        if isinstance(episode, (str, Path)):
            episode = load_json_file(episode, "episode")
        request: dict[str, Any] = {"episode": episode, "samples": samples, "seed": seed, **options}
        if backend is not None:
            request["backend"] = backend
        return self.query("explain", request, progress=progress)

    def placement(
        self,
        tower: Tower | dict[str, Any] | str | Path,
        block: dict[str, Any] | str | Path,
        *,
        grid: int = defaults.GRID,
        threshold: float = defaults.THRESHOLD,
        samples_per_candidate: int = defaults.SAMPLES_PER_CANDIDATE,
        sensor_sigma_m: float = defaults.SENSOR_SIGMA_M,
        sensor_sigma_yaw_rad: float = defaults.SENSOR_SIGMA_YAW_RAD,
        actuation_sigma_m: float = defaults.ACTUATION_SIGMA_M,
        actuation_sigma_yaw_rad: float = defaults.ACTUATION_SIGMA_YAW_RAD,
        strategy: str = defaults.STRATEGY,
        seed: int = defaults.SEED,
        exhaustive: bool = False,
        backend: str | None = None,
        progress: ProgressCallback | None = None,
        **options: Any,
    ) -> dict[str, Any]:
        """Where should the next block go? argmax_a P(stands | z0, do(A = a)) over a grid (docs/placement.md).

        ``block`` is the next block (size, mass, friction; a dict or a JSON file);
        ``options`` are the other request fields (``support``, ``yaws``, ``alpha``, ``settings``).
        """
        if isinstance(block, (str, Path)):
            block = load_json_file(block, "block")
        request: dict[str, Any] = {
            "tower": _tower_dict(tower),
            "block": block,
            "grid": grid,
            "threshold": threshold,
            "samples_per_candidate": samples_per_candidate,
            "sensor_noise": {"sigma_x_m": sensor_sigma_m, "sigma_y_m": sensor_sigma_m, "sigma_yaw_rad": sensor_sigma_yaw_rad},
            "actuation_noise": {"sigma_x_m": actuation_sigma_m, "sigma_y_m": actuation_sigma_m,
                                "sigma_yaw_rad": actuation_sigma_yaw_rad},
            "strategy": strategy,
            "seed": seed,
            "exhaustive": exhaustive,
            **options,
        }
        if backend is not None:
            request["backend"] = backend
        return self.query("placement", request, progress=progress)

    def status(self) -> dict[str, Any]:
        return self.query("status", {})

    def query(self, name: str, request: dict[str, Any], *, progress: ProgressCallback | None = None,
              timeout_s: float | None = None, client_id: str | None = None) -> dict[str, Any]:
        """Send one request and wait for its answer (or raise its error).

        If the answer does not come in time (``timeout_s``, default the client's) or the wait is interrupted,
        the query is cancelled on the coordinator, so the farm does not keep working for nobody. ``client_id``
        (default a random UUID) is the id another thread can :meth:`cancel` the query by."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        import zenoh

        done = threading.Event()
        box: dict[str, Any] = {}

        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                body = protocol.decode_message(reply.ok.payload.to_bytes(), _is_json(reply.ok.encoding))
                if isinstance(body, dict) and set(body) == {"progress"}:
                    if progress is not None:
                        p = body["progress"]
                        progress(int(p.get("rollouts_done", 0)), int(p.get("rollouts_planned", 0)))
                    return
                box["answer"] = body
            else:
                raw = reply.err.payload.to_bytes()
                try:
                    box["error"] = from_wire(protocol.decode_message(raw, _is_json(reply.err.encoding)))
                except Exception:
                    text = raw.decode("utf-8", "replace")
                    if text == "Timeout":  # Zenoh's own reply when the get's timeout ran out
                        box["timeout"] = True
                    else:
                        box["error"] = StackcauseError(text)

        client_id = client_id or uuid.uuid4().hex  # lets this client cancel the query if it stops waiting
        selector = protocol.api_key(name) + f"?id={client_id}" + (";progress=true" if progress is not None else "")
        started = time.monotonic()
        self.session.get(
            selector,
            zenoh.handlers.Callback(on_reply, done.set),
            payload=protocol.encode_message(request),
            encoding=zenoh.Encoding(protocol.MSGPACK_ENCODING),
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
        try:
            done.wait(timeout + 5.0)
        except BaseException:  # interrupted (Ctrl-C): do not leave the farm working for nobody
            if name not in ("status", "cancel"):
                self.cancel(client_id)
            raise
        if "error" in box:
            raise box["error"]
        if "answer" in box:
            return box["answer"]
        if box.get("timeout") or time.monotonic() - started >= timeout:
            if name not in ("status", "cancel"):
                self.cancel(client_id)
            raise QueryTimeout(f"no answer to {name!r} within {timeout:g} s (cancelled on the coordinator)")
        raise CoordinatorUnreachable(f"no coordinator answered on {protocol.api_key(name)}")

    def cancel(self, client_id: str, timeout_s: float = 2.0) -> bool:
        """Ask the coordinator to stop the query this client sent with ``client_id``; True if it was running."""
        try:
            return bool(self.query("cancel", {"id": client_id}, timeout_s=timeout_s).get("cancelled"))
        except StackcauseError:
            return False


def load_json_file(path: str | Path, field: str) -> Any:
    """A JSON file's content; an unreadable or malformed file is an :class:`InvalidInput` naming it."""
    import json

    try:
        return json.loads(Path(path).read_text())
    except OSError as exc:
        raise InvalidInput(f"cannot read {path}: {exc.strerror}", field=field) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvalidInput(f"{path} is not valid JSON: {exc}", field=field) from None


def _is_json(encoding: Any) -> bool:
    return protocol.is_json_encoding(str(encoding) if encoding is not None else None)


def _tower_dict(tower: Tower | dict[str, Any] | str | Path) -> dict[str, Any]:
    if isinstance(tower, Tower):
        return tower.to_dict()
    if isinstance(tower, (str, Path)):
        return load_tower(tower, check_physics=False).to_dict()  # the coordinator conditions it and says how
    return tower
