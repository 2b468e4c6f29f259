"""The coordinator's Zenoh shell: the query API, worker membership, job traffic.

Threads:
- Zenoh callback threads decode and validate API requests (errors are replied
  at once) and turn job replies and liveliness changes into stimuli.
- One engine thread owns the :class:`~stackcause.coordinator.dispatch.Dispatcher`: it
  takes stimuli from a queue, one at a time, and carries out the instructions.

Nothing blocks a Zenoh network thread; every callback only decodes and enqueues.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable

from stackcause import protocol
from stackcause.errors import InvalidInput, QueryCancelled, StackcauseError, UnknownQuery

from . import dispatch
from .plans import QueryPlan
from .requests import Limits
from .queries import PLANNERS

log = logging.getLogger("stackcause.coordinator")


@dataclass(frozen=True)
class CoordinatorConfig:
    dispatch: dispatch.DispatchConfig = field(default_factory=dispatch.DispatchConfig)
    limits: Limits = field(default_factory=Limits)
    job_rollouts: int = 25
    tick_s: float = 0.1
    progress_interval_s: float = 0.5


@dataclass
class _OpenQuery:
    query: Any
    as_json: bool
    started: float
    want_progress: bool
    plan: QueryPlan
    last_progress: float = 0.0
    client_id: str | None = None  # the client's own id for the query (selector parameter ``id``), for cancel


@dataclass
class _StatusRequest:
    query: Any
    as_json: bool


@dataclass
class _CancelRequest:
    query: Any
    as_json: bool
    client_id: str


MAX_CLIENT_ID = 64


def registered_backends() -> frozenset[str] | None:
    """The backend names this process's plugins register, so an unknown name is refused at once (None: unknown)."""
    try:
        from stackcause.backends import default_registry

        return frozenset(default_registry().names())
    except Exception:  # a broken third-party plugin must not stop the coordinator; names are then not checked
        log.exception("could not list the installed backend plugins")
        return None


def selector_parameters(text: str) -> dict[str, str]:
    """``a=1;b`` (Zenoh's separator) or ``a=1&b`` into a dict; a bare name maps to ``"true"``."""
    out: dict[str, str] = {}
    for part in text.replace("&", ";").split(";"):
        if part:
            name, _, value = part.partition("=")
            out[name] = value if _ else "true"
    return out


class CoordinatorService:
    """Serve ``stackcause/api/v1/*`` on an open Zenoh session until :meth:`close`."""

    def __init__(self, session: Any, config: CoordinatorConfig | None = None, clock: Callable[[], float] = time.monotonic):
        self.session = session
        self.config = config or CoordinatorConfig()
        self.clock = clock
        self.dispatcher = dispatch.Dispatcher(self.config.dispatch, known_backends=registered_backends())
        self._events: queue.Queue[object] = queue.Queue()
        self._open: dict[str, _OpenQuery] = {}
        self._ids = itertools.count(1)
        self._prefix = uuid.uuid4().hex[:8]
        self._declared: list[Any] = []
        self._stop = threading.Event()
        self._engine = threading.Thread(target=self._run, name="stackcause-coordinator", daemon=True)
        self._worker_keys: dict[str, str] = {}
        self._by_client: dict[str, str] = {}  # client id -> query id, while the query is open

    # -- lifecycle ----------------------------------------------------------------

    def start(self) -> "CoordinatorService":
        import zenoh

        self._zenoh = zenoh
        liveliness = self.session.liveliness()
        self._declared.append(
            liveliness.declare_subscriber(f"{protocol.WORKERS_PREFIX}/**", self._on_liveliness, history=True)
        )
        self._declared.append(self.session.declare_queryable(f"{protocol.API_PREFIX}/**", self._on_api_query))
        self._engine.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._events.put(None)
        if self._engine.is_alive():
            self._engine.join(timeout=5)
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # already gone with the session
                pass
        self._declared.clear()
        for open_query in list(self._open.values()):
            self._drop(open_query.query)
        self._open.clear()

    def __enter__(self) -> "CoordinatorService":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_for_workers(self, count: int, backend: str | None = None, timeout_s: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            workers = list(self.dispatcher.workers.values())
            if sum(1 for w in workers if backend is None or w.backend == backend) >= count:
                return True
            time.sleep(0.02)
        return False

    # -- Zenoh callbacks (never block) ---------------------------------------------

    def _on_liveliness(self, sample: Any) -> None:
        key = str(sample.key_expr)
        parsed = protocol.parse_worker_token(key)
        if parsed is None:
            log.warning("ignoring liveliness token %s: not a stackcause worker token", key)
            return
        worker_id, backend, capacity = parsed
        now = self.clock()
        if sample.kind == self._zenoh.SampleKind.PUT:
            self._events.put(dispatch.WorkerJoined(worker_id, backend, max(1, capacity), now))
        else:
            self._events.put(dispatch.WorkerLeft(worker_id, now))

    def _on_api_query(self, query: Any) -> None:
        key = str(query.key_expr)
        encoding = str(query.encoding) if query.encoding is not None else None
        as_json = protocol.is_json_encoding(encoding)
        name = key[len(protocol.API_PREFIX) + 1 :] if key.startswith(protocol.API_PREFIX + "/") else key
        try:
            if name == "status":
                self._events.put(_StatusRequest(query, as_json))
                return
            if name == "cancel":
                payload = query.payload.to_bytes() if query.payload is not None else b""
                body = protocol.decode_request(payload, encoding)
                client_id = body.get("id") if isinstance(body, dict) else None
                if not isinstance(client_id, str) or not 0 < len(client_id) <= MAX_CLIENT_ID:
                    raise InvalidInput(f"must be the query's id, a string of 1..{MAX_CLIENT_ID} characters", field="id",
                                       limit=MAX_CLIENT_ID)
                self._events.put(_CancelRequest(query, as_json, client_id))
                return
            planner = PLANNERS.get(name)
            if planner is None:
                raise UnknownQuery(
                    f"no query named {name!r}; this coordinator answers: status, cancel, {', '.join(sorted(PLANNERS))}",
                    field="key_expr",
                )
            payload = query.payload.to_bytes() if query.payload is not None else b""
            request = protocol.decode_request(payload, encoding)
            plan = planner(request, self.config.limits, self.config.job_rollouts)
        except StackcauseError as exc:
            self._reply_error(query, exc, as_json)
            return
        except Exception as exc:  # a bug, not the client's fault: say so and keep serving
            log.exception("request on %s failed", key)
            self._reply_error(query, StackcauseError(f"internal error: {type(exc).__name__}: {exc}"), as_json)
            return
        params = selector_parameters(str(query.parameters) if query.parameters is not None else "")
        want_progress = params.get("progress", "false") == "true"
        client_id = params.get("id") or None
        if client_id is not None and len(client_id) > MAX_CLIENT_ID:
            client_id = None  # not one this coordinator can be asked to cancel; the query still runs
        query_id = f"{self._prefix}-{next(self._ids)}"
        self._events.put((query_id, _OpenQuery(query, as_json, time.monotonic(), want_progress, plan,
                                               client_id=client_id)))

    # -- engine thread -------------------------------------------------------------

    def _run(self) -> None:
        next_tick = self.clock() + self.config.tick_s
        while not self._stop.is_set():
            timeout = max(0.0, next_tick - self.clock())
            try:
                item = self._events.get(timeout=timeout)
            except queue.Empty:
                item = dispatch.Tick(self.clock())
                next_tick = self.clock() + self.config.tick_s
            if item is None:
                break
            try:
                self._handle(item)
            except Exception:
                log.exception("coordinator engine error on %r", type(item).__name__)
            if self.clock() >= next_tick:
                next_tick = self.clock() + self.config.tick_s
                try:
                    self._handle(dispatch.Tick(self.clock()))
                except Exception:
                    log.exception("coordinator tick failed")

    def _handle(self, item: object) -> None:
        if isinstance(item, _StatusRequest):
            self._reply_ok(item.query, self.dispatcher.status(self.clock()), item.as_json)
            return
        if isinstance(item, _CancelRequest):
            self._cancel(item)
            return
        if isinstance(item, tuple):
            query_id, open_query = item
            self._open[query_id] = open_query
            if open_query.client_id is not None:
                self._by_client[open_query.client_id] = query_id
            item = dispatch.QuerySubmitted(query_id, open_query.plan, self.clock())
        for instruction in self.dispatcher.handle(item):
            self._execute(instruction)
        if isinstance(item, dispatch.AttemptFinished):
            self._maybe_progress(item.attempt_id)

    def _execute(self, ins: dispatch.Instruction) -> None:
        if isinstance(ins, dispatch.SendJob):
            self._send(ins)
        elif isinstance(ins, dispatch.CancelJobs):
            try:
                self.session.put(protocol.worker_cancel_key(ins.worker_id), protocol.encode_message(list(ins.job_ids)))
            except Exception:
                log.warning("could not send cancel to %s", ins.worker_id)
        elif isinstance(ins, dispatch.ReplyAnswer):
            open_query = self._pop_open(ins.query_id)
            if open_query is not None:
                answer = dict(ins.answer)
                answer["query_id"] = ins.query_id
                answer["elapsed_s"] = time.monotonic() - open_query.started
                self._reply_ok(open_query.query, answer, open_query.as_json)
        elif isinstance(ins, dispatch.ReplyError):
            open_query = self._pop_open(ins.query_id)
            if open_query is not None:
                self._reply_error(open_query.query, ins.error, open_query.as_json)

    def _pop_open(self, query_id: str) -> _OpenQuery | None:
        open_query = self._open.pop(query_id, None)
        if open_query is not None and open_query.client_id is not None:
            if self._by_client.get(open_query.client_id) == query_id:
                del self._by_client[open_query.client_id]
        return open_query

    def _cancel(self, request: _CancelRequest) -> None:
        """The client gave up on a query: stop its jobs on the workers, free its slot, say so to both."""
        query_id = self._by_client.get(request.client_id)
        open_query = self._pop_open(query_id) if query_id is not None else None
        if open_query is None:
            self._reply_ok(request.query, {"query": "cancel", "cancelled": False, "id": request.client_id},
                           request.as_json)
            return
        for instruction in self.dispatcher.handle(dispatch.QueryAbandoned(query_id, self.clock())):
            self._execute(instruction)
        self._reply_error(open_query.query, QueryCancelled("cancelled by the client"), open_query.as_json)
        self._reply_ok(request.query, {"query": "cancel", "cancelled": True, "id": request.client_id,
                                       "query_id": query_id}, request.as_json)

    def _send(self, ins: dispatch.SendJob) -> None:
        job = ins.job
        payload = protocol.encode_job(ins.job_id, ins.backend, job.scene, job.poses, job.settings)
        box: dict[str, Any] = {}
        attempt_id = ins.attempt_id

        def on_reply(reply: Any) -> None:
            try:
                if reply.ok is not None:
                    result = protocol.decode_result(reply.ok.payload.to_bytes())
                    if result.job_id == ins.job_id and result.worker_id == ins.worker_id:
                        box["outcomes"] = result.outcomes
                    elif "outcomes" not in box:
                        box["error"] = {"code": "bad_result", "message": f"result for job {result.job_id} from "
                                        f"{result.worker_id!r}, sent {ins.job_id} to {ins.worker_id!r}"}
                else:
                    body = reply.err.payload.to_bytes()
                    try:
                        err = protocol.decode_message(body)
                    except Exception:
                        err = {"code": "error", "message": body.decode("utf-8", "replace")}
                    box["error"] = err if isinstance(err, dict) else {"code": "error", "message": str(err)}
            except Exception as exc:
                box["error"] = {"code": "bad_result", "message": f"{type(exc).__name__}: {exc}"}

        def on_final() -> None:
            self._events.put(
                dispatch.AttemptFinished(attempt_id, self.clock(), outcomes=box.get("outcomes"), error=box.get("error"))
            )

        timeout = 3.0 * self.config.dispatch.job_timeout_s
        try:
            self.session.get(
                protocol.worker_jobs_key(ins.worker_id),
                self._zenoh.handlers.Callback(on_reply, on_final),
                payload=payload,
                consolidation=self._zenoh.ConsolidationMode.NONE,
                timeout=timeout,
            )
        except Exception as exc:
            box["error"] = {"code": "send_failed", "message": str(exc)}
            on_final()

    def _maybe_progress(self, attempt_id: str) -> None:
        query_id = attempt_id.split("#", 1)[0].rsplit(".", 1)[0]
        open_query = self._open.get(query_id)
        if open_query is None or not open_query.want_progress:
            return
        now = time.monotonic()
        if now - open_query.last_progress < self.config.progress_interval_s:
            return
        open_query.last_progress = now
        progress = getattr(open_query.plan, "progress", None)
        if progress is None:
            return
        done, total = progress()
        try:
            open_query.query.reply(
                open_query.query.key_expr,
                protocol.encode_message({"progress": {"rollouts_done": done, "rollouts_planned": total}}, open_query.as_json),
                encoding=self._encoding(open_query.as_json),
            )
        except Exception:
            pass

    # -- replies ---------------------------------------------------------------------

    def _encoding(self, as_json: bool) -> Any:
        return self._zenoh.Encoding.APPLICATION_JSON if as_json else self._zenoh.Encoding(protocol.MSGPACK_ENCODING)

    def _reply_ok(self, query: Any, body: dict[str, Any], as_json: bool) -> None:
        try:
            query.reply(query.key_expr, protocol.encode_message(body, as_json), encoding=self._encoding(as_json))
        except Exception:
            log.warning("could not reply on %s", query.key_expr)
        self._drop(query)

    def _reply_error(self, query: Any, error: StackcauseError, as_json: bool) -> None:
        try:
            query.reply_err(protocol.encode_message(error.to_wire(), as_json), encoding=self._encoding(as_json))
        except Exception:
            log.warning("could not send error reply")
        self._drop(query)

    @staticmethod
    def _drop(query: Any) -> None:
        try:
            query.drop()
        except Exception:
            pass
