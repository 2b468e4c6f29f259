"""The coordinator's Zenoh shell: the query API, worker membership, job traffic.

Threads, and the only work each does:

- Zenoh callback threads: classify an API request by its key, refuse it if its
  payload is over the size limit or its client's intake queue is full, and
  enqueue it; turn liveliness changes and job replies into stimuli (a job reply
  counts only if it comes from the session the worker's token names, and is
  size-checked before it is decoded). Nothing here decodes a request.
- Intake threads (``intake_threads``): decode, validate and cost each request
  (coordinator/requests.py, coordinator/admission.py), taking clients in turn
  and at most one request of a client at a time, so a client sending expensive
  or hostile requests delays only itself.
- Plan threads (``dispatch.plan_slots``): build plans and feed them results, as
  the dispatcher asks (at most one plan step per client at a time).
- One engine thread owns the :class:`~stackcause.coordinator.dispatch.Dispatcher`:
  it takes stimuli from a queue, one at a time, and carries out the
  instructions (sending jobs, replying). It never runs plan code or decodes a
  request, so ``status`` waits only for bookkeeping.

Queries are idempotent per client and ``?id=``: a request repeating a running
query's id and payload (a client retrying after a router restart) takes over
that query's reply instead of starting it again; one repeating a finished query
gets its answer again from a short cache.
"""

from __future__ import annotations

import collections
import hashlib
import itertools
import logging
import queue
import secrets
import threading
import time
import uuid
from dataclasses import dataclass, field, replace
from typing import Any, Callable

from stackcause import protocol
from stackcause.errors import (
    Busy,
    InvalidInput,
    LimitExceeded,
    QueryCancelled,
    StackcauseError,
    UnknownQuery,
)

from . import dispatch
from .admission import QueryCost, check_cost, estimate_cost
from .queries import BUILDERS, PARSERS
from .requests import Limits

log = logging.getLogger("stackcause.coordinator")

MAX_CLIENT_ID = 64
MAX_CANCEL_BYTES = 4096
MAX_ERROR_REPLY_BYTES = 64 * 1024
MAX_CACHED_ANSWER = 1 << 20


@dataclass(frozen=True)
class CoordinatorConfig:
    dispatch: dispatch.DispatchConfig = field(default_factory=dispatch.DispatchConfig)
    limits: Limits = field(default_factory=Limits)
    job_rollouts: int = 25
    tick_s: float = 0.1
    progress_interval_s: float = 0.5
    intake_threads: int = 2
    intake_queue_per_client: int = 16  # requests of one client waiting to be validated; beyond: busy
    answer_cache: int = 64  # finished answers kept for clients that retry (same client and id), each up to 1 MiB
    answer_cache_s: float = 300.0

    def __post_init__(self) -> None:
        for name in ("job_rollouts", "tick_s", "progress_interval_s", "intake_threads", "intake_queue_per_client"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
                raise InvalidInput(f"must be a positive number, got {value!r}", field=name)
        job_bytes = self.job_rollouts * (self.limits.max_blocks + 1) * 7 * 8
        if job_bytes > protocol.MAX_MESSAGE_BYTES // 2:
            raise InvalidInput(
                f"{self.job_rollouts} rollouts of {self.limits.max_blocks + 1} blocks make jobs of {job_bytes} bytes, "
                f"too close to the transport's {protocol.MAX_MESSAGE_BYTES}-byte message limit", field="job_rollouts")


@dataclass
class _OpenQuery:
    query: Any
    as_json: bool
    started: float
    want_progress: bool
    client: str
    client_id: str | None = None  # the client's own id for the query (selector parameter ``id``)
    digest: bytes = b""
    last_progress: float = 0.0


@dataclass
class _Incoming:
    """An API request waiting for the intake threads."""

    query: Any
    name: str
    as_json: bool
    encoding: str | None
    client: str
    client_id: str | None
    want_progress: bool


@dataclass
class _Admit:
    incoming: _Incoming
    request: Any
    cost: QueryCost
    digest: bytes


@dataclass
class _StatusRequest:
    query: Any
    as_json: bool


@dataclass
class _CancelRequest:
    query: Any
    as_json: bool
    client: str
    payload: bytes
    encoding: str | None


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


def client_identity(key_client: str | None, params: dict[str, str], identities: str) -> str:
    """Who a request counts against in the fair share.

    ``stackcause/api/v1/<name>/<client>``: ``<client>`` (in deploy/, the router's access control lets only the
    credential of that name use that key). Otherwise, with ``identities = "declared"``, the ``client`` selector
    parameter a client chooses (stackcause.Client sends its session's id), and ``anonymous`` without one."""
    if key_client:
        return key_client
    declared = params.get("client")
    if identities == "declared" and declared and protocol.valid_name(declared):
        return f"session:{declared}"
    return "anonymous"


class FairIntake:
    """Requests per client, served clients in turn and at most one request of a client at a time (thread-safe)."""

    def __init__(self, per_client: int):
        self.per_client = per_client
        self._queues: dict[str, collections.deque[Any]] = {}
        self._turn: collections.deque[str] = collections.deque()  # clients with requests waiting, in turn order
        self._busy: set[str] = set()
        self._cond = threading.Condition()
        self._closed = False

    def put(self, client: str, item: Any) -> bool:
        with self._cond:
            q = self._queues.setdefault(client, collections.deque())
            if len(q) >= self.per_client:
                return False
            q.append(item)
            if client not in self._turn:
                self._turn.append(client)
            self._cond.notify()
            return True

    def get(self) -> tuple[str, Any] | None:
        with self._cond:
            while True:
                if self._closed:
                    return None
                for _ in range(len(self._turn)):
                    client = self._turn.popleft()
                    if client in self._busy:
                        self._turn.append(client)
                        continue
                    item = self._queues[client].popleft()
                    if self._queues[client]:
                        self._turn.append(client)
                    else:
                        del self._queues[client]
                    self._busy.add(client)
                    return client, item
                self._cond.wait()

    def done(self, client: str) -> None:
        with self._cond:
            self._busy.discard(client)
            self._cond.notify_all()

    def waiting(self) -> int:
        with self._cond:
            return sum(len(q) for q in self._queues.values())

    def close(self) -> list[Any]:
        with self._cond:
            self._closed = True
            left = [item for q in self._queues.values() for item in q]
            self._queues.clear()
            self._cond.notify_all()
            return left


class CoordinatorService:
    """Serve ``stackcause/api/v1/*`` on an open Zenoh session until :meth:`close`."""

    def __init__(self, session: Any, config: CoordinatorConfig | None = None, clock: Callable[[], float] = time.monotonic):
        self.session = session
        self.config = config or CoordinatorConfig()
        if self.config.dispatch.verify_seed is None:  # secret, so no worker can tell which of its jobs are checked
            self.config = replace(self.config, dispatch=replace(self.config.dispatch, verify_seed=secrets.randbits(128)))
        self.clock = clock
        self.dispatcher = dispatch.Dispatcher(self.config.dispatch, known_backends=registered_backends())
        self._events: queue.Queue[object] = queue.Queue()
        self._intake = FairIntake(self.config.intake_queue_per_client)
        self._plan_tasks: queue.Queue[object] = queue.Queue()
        self._plans: dict[str, tuple[int, Any]] = {}  # query id -> (generation, plan)
        self._plans_lock = threading.Lock()
        self._open: dict[str, _OpenQuery] = {}
        self._by_client: dict[tuple[str, str], str] = {}  # (client, client's id) -> query id, while open
        self._answers: collections.OrderedDict[tuple[str, str], tuple[float, bytes, dict[str, Any]]] = (
            collections.OrderedDict())
        self._ids = itertools.count(1)
        self._prefix = uuid.uuid4().hex[:8]
        self._declared: list[Any] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._engine = threading.Thread(target=self._run, name="stackcause-coordinator", daemon=True)

    # -- lifecycle ----------------------------------------------------------------

    def start(self) -> "CoordinatorService":
        import zenoh

        self._zenoh = zenoh
        for k in range(self.config.intake_threads):
            self._threads.append(threading.Thread(target=self._intake_loop, name=f"stackcause-intake-{k}", daemon=True))
        for k in range(self.config.dispatch.plan_slots):
            self._threads.append(threading.Thread(target=self._plan_loop, name=f"stackcause-plan-{k}", daemon=True))
        for t in self._threads:
            t.start()
        self._engine.start()
        liveliness = self.session.liveliness()
        self._declared.append(
            liveliness.declare_subscriber(f"{protocol.WORKERS_PREFIX}/**", self._on_liveliness, history=True)
        )
        self._declared.append(self.session.declare_queryable(f"{protocol.API_PREFIX}/**", self._on_api_query))
        return self

    def close(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # already gone with the session
                pass
        self._declared.clear()
        self._stop.set()
        self._events.put(None)
        for item in self._intake.close():
            self._drop(item.query)
        for _ in range(self.config.dispatch.plan_slots):
            self._plan_tasks.put(None)
        if self._engine.is_alive():
            self._engine.join(timeout=5)
        for t in self._threads:
            t.join(timeout=5)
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
            try:
                workers = list(self.dispatcher.workers.values())
            except RuntimeError:  # changed while copied, by the engine thread
                continue
            if sum(1 for w in workers if backend is None or w.backend == backend) >= count:
                return True
            time.sleep(0.02)
        return False

    # -- Zenoh callbacks (only classify and enqueue) --------------------------------

    def _on_liveliness(self, sample: Any) -> None:
        key = str(sample.key_expr)
        token = protocol.parse_worker_token(key)
        if token is None:
            log.warning("ignoring liveliness token %s: not a stackcause worker token", key)
            return
        now = self.clock()
        if sample.kind == self._zenoh.SampleKind.PUT:
            self._events.put(dispatch.WorkerJoined(token.worker_id, token.backend, token.capacity, now, zid=token.zid))
        else:
            self._events.put(dispatch.WorkerLeft(token.worker_id, now, token.backend, token.capacity, token.zid))

    def _on_api_query(self, query: Any) -> None:
        key = str(query.key_expr)
        encoding = str(query.encoding) if query.encoding is not None else None
        as_json = protocol.is_json_encoding(encoding)
        rest = key[len(protocol.API_PREFIX) + 1:] if key.startswith(protocol.API_PREFIX + "/") else key
        name, _, key_client = rest.partition("/")
        try:
            if key_client and not protocol.valid_name(key_client):
                raise UnknownQuery(f"no query at {key!r}: the key is stackcause/api/v1/<query>[/<client>]",
                                   field="key_expr")
            params = selector_parameters(str(query.parameters) if query.parameters is not None else "")
            client = client_identity(key_client or None, params, self.config.dispatch.identities)
            size = len(query.payload) if query.payload is not None else 0
            if size > protocol.MAX_REQUEST_BYTES:
                raise LimitExceeded(f"the request is {size} bytes; the limit is {protocol.MAX_REQUEST_BYTES}",
                                    limit=protocol.MAX_REQUEST_BYTES)
            if name == "status":
                self._events.put(_StatusRequest(query, as_json))
                return
            if name == "cancel":
                if size > MAX_CANCEL_BYTES:
                    raise LimitExceeded(f"a cancel request is at most {MAX_CANCEL_BYTES} bytes", limit=MAX_CANCEL_BYTES)
                payload = query.payload.to_bytes() if query.payload is not None else b""
                self._events.put(_CancelRequest(query, as_json, client, payload, encoding))
                return
            if name not in PARSERS:
                raise UnknownQuery(
                    f"no query named {name!r}; this coordinator answers: status, cancel, {', '.join(sorted(PARSERS))}",
                    field="key_expr",
                )
            client_id = params.get("id") or None
            if client_id is not None and len(client_id) > MAX_CLIENT_ID:
                client_id = None  # not one this coordinator can be asked to cancel or retry; the query still runs
            incoming = _Incoming(query, name, as_json, encoding, client, client_id,
                                 params.get("progress", "false") == "true")
            if not self._intake.put(client, incoming):
                raise Busy(f"this client has {self.config.intake_queue_per_client} requests waiting to be checked; "
                           "retry in about 1 s", limit=self.config.intake_queue_per_client, retry_after_s=1.0)
        except StackcauseError as exc:
            self._reply_error(query, exc, as_json)

    # -- intake threads --------------------------------------------------------------

    def _intake_loop(self) -> None:
        while True:
            got = self._intake.get()
            if got is None:
                return
            client, item = got
            try:
                self._check(item)
            except Exception:  # a bug, not the client's fault: say so and keep serving
                log.exception("checking a %s request failed", item.name)
                self._reply_error(item.query, StackcauseError("internal error while checking the request"),
                                  item.as_json)
            finally:
                self._intake.done(client)

    def _check(self, item: _Incoming) -> None:
        try:
            payload = item.query.payload.to_bytes() if item.query.payload is not None else b""
            request = protocol.decode_request(payload, item.encoding)
            parsed = PARSERS[item.name](request, self.config.limits)
            cost = estimate_cost(item.name, parsed)
            check_cost(cost, self.config.limits)
        except StackcauseError as exc:
            self._reply_error(item.query, exc, item.as_json)
            return
        digest = hashlib.blake2b(item.name.encode() + b"\0" + payload, digest_size=16).digest()
        self._events.put(_Admit(item, (item.name, parsed), cost, digest))

    # -- plan threads ----------------------------------------------------------------

    def _plan_loop(self) -> None:
        while True:
            task = self._plan_tasks.get()
            if task is None:
                return
            self._events.put(self._run_plan_task(task))

    def _run_plan_task(self, task: dispatch.BuildPlan | dispatch.FeedPlan) -> dispatch.PlanStepped:
        steps: list[Any] = []
        error: StackcauseError | None = None
        plan = None
        try:
            if isinstance(task, dispatch.BuildPlan):
                name, parsed = task.request
                plan = BUILDERS[name](parsed, self.config.job_rollouts)
                steps.append(plan.start())
                with self._plans_lock:
                    self._plans[task.query_id] = (task.generation, plan)
            else:
                with self._plans_lock:
                    entry = self._plans.get(task.query_id)
                if entry is not None and entry[0] == task.generation:
                    plan = entry[1]
                    for job, outcomes in task.results:
                        step = plan.on_result(job, outcomes)
                        steps.append(step)
                        if step.answer is not None:
                            break
        except StackcauseError as exc:
            error = exc
        except Exception as exc:  # a plan bug must end its query, not leave it stuck
            log.exception("plan step of query %s failed", task.query_id)
            error = StackcauseError(f"internal error in the query's plan: {type(exc).__name__}: {exc}")
        progress = None
        if plan is not None and error is None and hasattr(plan, "progress"):
            try:
                progress = tuple(plan.progress())
            except Exception:
                progress = None
        return dispatch.PlanStepped(task.query_id, task.generation, self.clock(), tuple(steps), error, progress)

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
            status = self.dispatcher.status(self.clock())
            status["requests_waiting"] = self._intake.waiting()
            self._reply_ok(item.query, status, item.as_json)
            return
        if isinstance(item, _CancelRequest):
            self._cancel(item)
            return
        if isinstance(item, _Admit):
            item = self._admit(item)
            if item is None:
                return
        for instruction in self.dispatcher.handle(item):
            self._execute(instruction)

    def _admit(self, item: _Admit) -> dispatch.QueryArrived | None:
        inc = item.incoming
        key = (inc.client, inc.client_id) if inc.client_id else None
        if key is not None and key in self._by_client:
            open_query = self._open[self._by_client[key]]
            if open_query.digest != item.digest:
                self._reply_error(inc.query, InvalidInput(
                    f"id {inc.client_id!r} already names another running query of this client", field="id"),
                    inc.as_json)
                return None
            self._drop(open_query.query)  # a retry (the client lost the first reply path): it takes over the reply
            open_query.query, open_query.as_json, open_query.want_progress = inc.query, inc.as_json, inc.want_progress
            return None
        if key is not None:
            cached = self._cached_answer(key, item.digest)
            if cached is not None:
                self._reply_ok(inc.query, {**cached, "repeated": True}, inc.as_json)
                return None
        query_id = f"{self._prefix}-{next(self._ids)}"
        self._open[query_id] = _OpenQuery(inc.query, inc.as_json, time.monotonic(), inc.want_progress, inc.client,
                                          inc.client_id, item.digest)
        if key is not None:
            self._by_client[key] = query_id
        backend = getattr(item.request[1], "backend", None)
        return dispatch.QueryArrived(query_id, item.request, item.cost, self.clock(), client=inc.client, backend=backend)

    def _cached_answer(self, key: tuple[str, str], digest: bytes) -> dict[str, Any] | None:
        now = time.monotonic()
        while self._answers:
            oldest = next(iter(self._answers.values()))
            if now - oldest[0] <= self.config.answer_cache_s:
                break
            self._answers.popitem(last=False)
        entry = self._answers.get(key)
        return entry[2] if entry is not None and entry[1] == digest else None

    def _execute(self, ins: dispatch.Instruction) -> None:
        if isinstance(ins, dispatch.SendJob):
            self._send(ins)
        elif isinstance(ins, dispatch.CancelJobs):
            try:
                self.session.put(protocol.worker_cancel_key(ins.worker_id), protocol.encode_message(list(ins.job_ids)))
            except Exception:
                log.warning("could not send cancel to %s", ins.worker_id)
        elif isinstance(ins, (dispatch.BuildPlan, dispatch.FeedPlan)):
            self._plan_tasks.put(ins)
        elif isinstance(ins, dispatch.ReplyAnswer):
            open_query = self._open.get(ins.query_id)
            if open_query is not None:
                answer = dict(ins.answer)
                answer["query_id"] = ins.query_id
                answer["elapsed_s"] = time.monotonic() - open_query.started
                if open_query.client_id is not None and len(protocol.encode_message(answer)) <= MAX_CACHED_ANSWER:
                    self._answers[(open_query.client, open_query.client_id)] = (time.monotonic(), open_query.digest,
                                                                                answer)
                    while len(self._answers) > self.config.answer_cache:
                        self._answers.popitem(last=False)
                self._reply_ok(open_query.query, answer, open_query.as_json)
        elif isinstance(ins, dispatch.ReplyError):
            open_query = self._open.get(ins.query_id)
            if open_query is not None:
                self._reply_error(open_query.query, ins.error, open_query.as_json)
        elif isinstance(ins, dispatch.QueryEnded):
            self._pop_open(ins.query_id)
            with self._plans_lock:
                self._plans.pop(ins.query_id, None)
        elif isinstance(ins, dispatch.Progress):
            self._progress(ins)
        elif isinstance(ins, dispatch.Notice):
            log.warning("%s: %s", ins.code, ins.message)

    def _pop_open(self, query_id: str) -> _OpenQuery | None:
        open_query = self._open.pop(query_id, None)
        if open_query is not None and open_query.client_id is not None:
            key = (open_query.client, open_query.client_id)
            if self._by_client.get(key) == query_id:
                del self._by_client[key]
        return open_query

    def _cancel(self, request: _CancelRequest) -> None:
        """The client gave up on a query: stop its jobs on the workers, free its slot, say so to both."""
        try:
            body = protocol.decode_request(request.payload, request.encoding)
            client_id = body.get("id") if isinstance(body, dict) else None
            if not isinstance(client_id, str) or not 0 < len(client_id) <= MAX_CLIENT_ID:
                raise InvalidInput(f"must be the query's id, a string of 1..{MAX_CLIENT_ID} characters", field="id",
                                   limit=MAX_CLIENT_ID)
        except StackcauseError as exc:
            self._reply_error(request.query, exc, request.as_json)
            return
        query_id = self._by_client.get((request.client, client_id))
        if query_id is not None and query_id in self._open and self._stop_with_best_so_far(query_id):
            self._reply_ok(request.query, {"query": "cancel", "cancelled": True, "id": client_id, "query_id": query_id,
                                           "answer": "best_so_far"}, request.as_json)
            return
        open_query = self._pop_open(query_id) if query_id is not None else None
        if open_query is None:
            self._reply_ok(request.query, {"query": "cancel", "cancelled": False, "id": client_id}, request.as_json)
            return
        for instruction in self.dispatcher.handle(dispatch.QueryAbandoned(query_id, self.clock())):
            self._execute(instruction)
        self._reply_error(open_query.query, QueryCancelled("cancelled by the client"), open_query.as_json)
        self._reply_ok(request.query, {"query": "cancel", "cancelled": True, "id": client_id, "query_id": query_id},
                       request.as_json)

    def _stop_with_best_so_far(self, query_id: str) -> bool:
        """Cancel hook for anytime queries (the sequence query, docs/sequence.md): ask the query's plan to stop and
        answer with its best plan so far, marked partial, instead of ``cancelled``. True if it will (the query then
        ends as any other, through the plan's answer); False for every other plan, which is cancelled as before.
        Only sets a flag the plan reads when it is next fed, on its plan thread."""
        from .sequence import request_stop

        with self._plans_lock:
            entry = self._plans.get(query_id)
        return entry is not None and request_stop(entry[1], "cancelled")

    def _send(self, ins: dispatch.SendJob) -> None:
        job = ins.job
        payload = protocol.encode_job(ins.job_id, ins.backend, job.scene, job.poses, job.settings, job.parameters)
        bound = protocol.result_bytes_bound(job.rollouts, job.scene.n_blocks, job.settings.record_final_poses)
        box: dict[str, Any] = {"forged": 0}
        attempt_id = ins.attempt_id
        finished = {"done": False}  # the attempt ends at its worker's reply, not when every queryable is done
        lock = threading.Lock()

        def on_reply(reply: Any) -> None:
            rid = reply.replier_id
            zid = str(rid.zid) if rid is not None else None
            if zid is None:
                return  # Zenoh's own reply (its timeout): the same as no reply
            if ins.zid and zid != ins.zid:
                box["forged"] += 1  # not the session that holds this worker's token
                return
            if "outcomes" in box or "error" in box:
                return  # the worker's first reply counts
            try:
                if reply.ok is not None:
                    body = reply.ok.payload
                    if len(body) > bound:
                        raise ValueError(f"{len(body)} bytes, more than such a job's result can take ({bound})")
                    result = protocol.decode_result(body.to_bytes())
                    if result.job_id != ins.job_id or result.worker_id != ins.worker_id:
                        raise ValueError(f"it is for job {result.job_id} of {result.worker_id!r}")
                    box["outcomes"] = result.outcomes
                else:
                    body = reply.err.payload
                    raw = body.to_bytes()[:MAX_ERROR_REPLY_BYTES]
                    try:
                        err = protocol.decode_message(raw)
                    except Exception:
                        err = {"code": "error", "message": raw.decode("utf-8", "replace")[:500]}
                    box["error"] = err if isinstance(err, dict) and isinstance(err.get("code"), str) \
                        else {"code": "error", "message": str(err)[:500]}
            except Exception as exc:
                box["error"] = {"code": "bad_result", "message": f"{type(exc).__name__}: {exc}"}
            on_final()  # a session that also matches the key and holds its query open must not hold the job up

        def on_final() -> None:
            with lock:
                if finished["done"]:
                    return
                finished["done"] = True
            self._events.put(dispatch.AttemptFinished(attempt_id, self.clock(), outcomes=box.get("outcomes"),
                                                      error=box.get("error"), forged=box["forged"]))

        timeout = 3.0 * self.config.dispatch.job_timeout_s
        try:
            self.session.get(
                protocol.worker_jobs_key(ins.worker_id),
                # run on Zenoh's own thread: the default (indirect) starts a Python thread per get, that is per job
                self._zenoh.handlers.Callback(on_reply, on_final, indirect=False),
                payload=payload,
                consolidation=self._zenoh.ConsolidationMode.NONE,
                target=self._zenoh.QueryTarget.ALL,
                timeout=timeout,
            )
        except Exception as exc:
            box["error"] = {"code": "send_failed", "message": str(exc)}
            on_final()

    def _progress(self, ins: dispatch.Progress) -> None:
        open_query = self._open.get(ins.query_id)
        if open_query is None or not open_query.want_progress:
            return
        now = time.monotonic()
        if now - open_query.last_progress < self.config.progress_interval_s:
            return
        open_query.last_progress = now
        try:
            open_query.query.reply(
                open_query.query.key_expr,
                protocol.encode_message({"progress": {"rollouts_done": ins.done, "rollouts_planned": ins.total}},
                                        open_query.as_json),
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
