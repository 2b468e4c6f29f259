"""``stackcause.Client``: the Python face of the query API.

    with stackcause.Client("tcp/127.0.0.1:7447") as client:
        answer = client.stability(load_tower("examples/tower5.json"), samples=500, seed=1)

Every call is one Zenoh get on ``stackcause/api/v1/<name>``; error replies come
back as the :mod:`stackcause.errors` class the coordinator raised.
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Sequence

from . import defaults, protocol
from .errors import (
    Busy,
    CoordinatorUnreachable,
    InvalidInput,
    LimitExceeded,
    QueryTimeout,
    StackcauseError,
    from_wire,
)
from .tower import Tower, load_tower

ProgressCallback = Callable[[int, int], None]


class Client:
    """A connection to a coordinator.

    ``connect`` is one endpoint or several (``tcp/host:port``); ``config_file``
    a zenoh JSON5 file for TLS, credentials and the like. ``session`` reuses an
    open Zenoh session instead (the client then does not close it).

    Every keyword default is :mod:`stackcause.defaults`, the same as the CLI's
    and the API's (docs/api.md): in particular no noise unless you give it.

    ``identity``: the name this client's queries count against in the farm's fair
    share, sent as the last chunk of the key (``stackcause/api/v1/<query>/<identity>``);
    with a deploy/ router only the credential of that name may use it. By default
    it is read from the config file's user name ``client-<identity>``, and a
    client without one is identified by its Zenoh session.
    ``reconnect_s``: how long to keep asking when no coordinator answers.
    ``retry_busy``: wait out ``busy`` refusals (for the time they name) instead of raising.
    """

    def __init__(
        self,
        connect: str | Sequence[str] | None = None,
        *,
        config_file: str | Path | None = None,
        session: Any = None,
        timeout_s: float = defaults.TIMEOUT_S,
        mode: str = "client",
        reconnect_s: float = 30.0,
        retry_busy: bool = False,
        identity: str | None = None,
    ):
        from .zenoh_config import make_config

        self.timeout_s = timeout_s
        self.reconnect_s = reconnect_s
        self.retry_busy = retry_busy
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
        self._session_id = str(session.zid())
        if identity is None and config_file is not None:
            identity = _credential_name(config_file)
        if identity is not None and not protocol.valid_name(identity):
            raise InvalidInput(f"a client identity is one plain key chunk, got {identity!r}", field="identity")
        self.identity = identity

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
        **options: Any,
    ) -> dict[str, Any]:
        """P(tower stands | observation, do(A = NULL)) with a 95% interval.

        Without sensor noise the answer is ``deterministic``: one rollout of the observed tower, ``ci`` [p, p].
        ``options`` are the other request fields (``physics_only``, ``conditioning``)."""
        request: dict[str, Any] = {
            "tower": _tower_dict(tower),
            "samples": samples,
            "seed": seed,
            "sensor_noise": _planar_noise(sensor_sigma_m, sensor_sigma_yaw_rad),
        }
        if backend is not None:
            request["backend"] = backend
        if settings:
            request["settings"] = settings
        request.update(options)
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

    def stability_ensemble(self, tower: Tower | dict[str, Any] | str | Path, backends: list[str],
                           **options: Any) -> dict[str, Any]:
        """The same stability query on each of ``backends`` (the same seed, so the same samples), compared
        sample by sample (:func:`stackcause.ensemble.compare`): per-backend estimates and where they disagree.
        ``options`` as :meth:`stability`; every outcome is simulated (``physics_only``)."""
        from stackcause.ensemble import compare

        answers = {b: self.stability(tower, backend=b, report_outcomes=True, physics_only=True, **options)
                   for b in backends}
        out = compare(answers)
        out["answers"] = {b: {k: v for k, v in a.items() if k != "fell_samples"} for b, a in answers.items()}
        return out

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
            "sensor_noise": _planar_noise(sensor_sigma_m, sensor_sigma_yaw_rad),
            "actuation_noise": _planar_noise(actuation_sigma_m, actuation_sigma_yaw_rad),
            "strategy": strategy,
            "seed": seed,
            "exhaustive": exhaustive,
            **options,
        }
        if backend is not None:
            request["backend"] = backend
        return self.query("placement", request, progress=progress)

    def sequence(
        self,
        tower: Tower | dict[str, Any] | str | Path,
        blocks: list[dict[str, Any] | str | Path],
        *,
        order: str = "fixed",
        horizon: int | None = None,
        objective: str | None = None,
        target_height: float | None = None,
        step_threshold: float = 0.0,
        budget: int | None = None,
        sensor_sigma_m: float = defaults.SENSOR_SIGMA_M,
        sensor_sigma_yaw_rad: float = defaults.SENSOR_SIGMA_YAW_RAD,
        actuation_sigma_m: float = defaults.ACTUATION_SIGMA_M,
        actuation_sigma_yaw_rad: float = defaults.ACTUATION_SIGMA_YAW_RAD,
        seed: int = defaults.SEED,
        backend: str | None = None,
        progress: ProgressCallback | None = None,
        **options: Any,
    ) -> dict[str, Any]:
        """Which block next and where, looking ahead over the whole sequence (docs/sequence.md).

        ``blocks`` are the blocks still to place (dicts or JSON files); ``order`` "fixed" (as listed) or "free";
        the answer's ``execute`` is the step to carry out now: observe again and ask again after it (receding
        horizon). ``options`` are the other request fields (``samples``, ``beam``, ``grid``, ``yaws``, ...)."""
        request: dict[str, Any] = {
            "tower": _tower_dict(tower),
            "blocks": [load_json_file(b, f"blocks[{k}]") if isinstance(b, (str, Path)) else b
                       for k, b in enumerate(blocks)],
            "order": order,
            "step_threshold": step_threshold,
            "sensor_noise": _planar_noise(sensor_sigma_m, sensor_sigma_yaw_rad),
            "actuation_noise": _planar_noise(actuation_sigma_m, actuation_sigma_yaw_rad),
            "seed": seed,
            **options,
        }
        for name, value in (("horizon", horizon), ("objective", objective), ("target_height", target_height),
                            ("budget", budget), ("backend", backend)):
            if value is not None:
                request[name] = value
        return self.query("sequence", request, progress=progress)

    def status(self) -> dict[str, Any]:
        return self.query("status", {})

    def query(self, name: str, request: dict[str, Any], *, progress: ProgressCallback | None = None,
              timeout_s: float | None = None, client_id: str | None = None) -> dict[str, Any]:
        """Send one request and wait for its answer (or raise its error).

        The request carries a random id. If no coordinator answers (it, or the router, is restarting), the same
        request with the same id is sent again, with back-off, for up to ``reconnect_s`` (within the timeout): the
        coordinator runs a query at most once per id and, once restarted, reruns it from its seed, so the answer
        is the same. With ``retry_busy`` a ``busy`` refusal is retried after the ``retry_after_s`` it names.
        If the answer does not come in time (``timeout_s``, default the client's) or the wait is interrupted,
        the query is cancelled on the coordinator, so the farm does not keep working for nobody. ``client_id``
        (default a random UUID) is the id another thread can :meth:`cancel` the query by."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        payload = protocol.encode_message(request)
        if len(payload) > protocol.MAX_REQUEST_BYTES:
            raise LimitExceeded(f"the request is {len(payload)} bytes; the limit is {protocol.MAX_REQUEST_BYTES}",
                                limit=protocol.MAX_REQUEST_BYTES)
        client_id = client_id or uuid.uuid4().hex  # the query's id: for cancelling it, and retrying it without a rerun
        deadline = time.monotonic() + timeout
        unanswered_since: float | None = None
        delay = 0.1
        while True:
            remaining = deadline - time.monotonic()
            box = self._get_once(name, payload, client_id, progress, max(0.05, remaining))
            if "error" in box:
                error = box["error"]
                wait = error.details.get("retry_after_s") if isinstance(error, Busy) else None
                if self.retry_busy and isinstance(wait, (int, float)) and time.monotonic() + wait < deadline:
                    time.sleep(float(wait))
                    continue
                raise error
            if "answer" in box:
                return box["answer"]
            now = time.monotonic()
            if box.get("timeout") or now >= deadline:
                if name not in ("status", "cancel"):
                    self.cancel(client_id)
                raise QueryTimeout(f"no answer to {name!r} within {timeout:g} s (cancelled on the coordinator)")
            # No reply at all: no coordinator is serving, or it or the router just restarted. Ask again, same id.
            unanswered_since = now if unanswered_since is None else unanswered_since
            if now - unanswered_since >= self.reconnect_s:
                raise CoordinatorUnreachable(f"no coordinator answered on {self._key(name)} "
                                             f"(tried for {now - unanswered_since:.1f} s)")
            time.sleep(min(delay, max(0.0, deadline - now)))
            delay = min(2.0, delay * 2)

    def _key(self, name: str) -> str:
        return protocol.api_key(name, self.identity)

    def _get_once(self, name: str, payload: bytes, client_id: str, progress: ProgressCallback | None,
                  timeout: float) -> dict[str, Any]:
        """One Zenoh get of the query: the box holds ``answer``, ``error``, ``timeout`` or nothing (no reply)."""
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

        selector = (self._key(name) + f"?id={client_id};client={self._session_id}"
                    + (";progress=true" if progress is not None else ""))
        self.session.get(
            selector,
            zenoh.handlers.Callback(on_reply, done.set),
            payload=payload,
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
        return box

    def cancel(self, client_id: str, timeout_s: float = 2.0) -> bool:
        """Ask the coordinator to stop the query this client sent with ``client_id``; True if it was running."""
        try:
            return bool(self.query("cancel", {"id": client_id}, timeout_s=timeout_s).get("cancelled"))
        except StackcauseError:
            return False


def load_json_file(path: str | Path, field: str) -> Any:
    """A JSON file's content; an unreadable or malformed file is an :class:`InvalidInput` naming it."""
    from .jsonfile import read_json

    return read_json(path, field=field)
def _credential_name(config_file: str | Path) -> str | None:
    """``NAME`` if the zenoh config file authenticates as user ``client-NAME`` (deploy/make-dev-ca.sh's naming)."""
    try:
        import zenoh

        user = json.loads(zenoh.Config.from_file(str(config_file)).get_json("transport/auth/usrpwd/user"))
    except Exception:
        return None
    if isinstance(user, str) and user.startswith("client-") and protocol.valid_name(user[len("client-"):]):
        return user[len("client-"):]
    return None


def _is_json(encoding: Any) -> bool:
    return protocol.is_json_encoding(str(encoding) if encoding is not None else None)


def _planar_noise(sigma_m: float, sigma_yaw_rad: float) -> dict[str, float]:
    """A request's sensor or actuation noise: the same sigma along x and y, and one in yaw."""
    return {"sigma_x_m": sigma_m, "sigma_y_m": sigma_m, "sigma_yaw_rad": sigma_yaw_rad}


def _tower_dict(tower: Tower | dict[str, Any] | str | Path) -> dict[str, Any]:
    if isinstance(tower, Tower):
        return tower.to_dict()
    if isinstance(tower, (str, Path)):
        return load_tower(tower, check_physics=False).to_dict()  # the coordinator conditions it and says how
    return tower
