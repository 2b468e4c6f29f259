"""Dispatch bookkeeping as a pure state machine: stimuli in, instructions out.

The Zenoh shell (:mod:`stackcause.coordinator.service`) turns network events into the
stimuli below, feeds them to :meth:`Dispatcher.handle` one at a time from a
single thread, and carries out the instructions it gets back. Nothing here
touches the network, the clock or a plan: time comes in on every stimulus, and
plan work (building a plan, feeding it results) goes out as :class:`BuildPlan`
and :class:`FeedPlan` instructions that the shell runs on its plan threads and
answers with :class:`PlanStepped`. So the loop that owns this state never runs
plan code, and ``status`` is answered between any two plan steps.

Policy (the reasons are in docs/farm.md):

- **Membership and trust.** A worker is its liveliness token; ``zid`` names the
  Zenoh session that holds it, and the shell counts a job's reply only from that
  session. A token that names a worker already known under another token is
  ignored, and a worker leaves only when its own token drops.
- **Credits.** A worker announcing capacity c gets ``c * credits_per_slot``
  credits; an attempt holds one until its get finishes, so faster workers get
  more jobs.
- **Admission and fair share.** Every query arrives with its estimated cost
  (coordinator/admission.py). It is refused as ``busy`` (with ``retry_after_s``)
  only beyond ``max_active_queries``, ``max_queries_per_client`` or
  ``max_active_memory_mb``; admitted queries share the credits by weighted fair
  queuing across *clients* (coordinator/fairness.py), and one client's queries
  round-robin among themselves. Plan work is shared the same way: at most
  ``plan_slots`` plan steps run at once, at most one per client.
- **Verification.** A secret, seeded fraction ``verify_fraction`` of jobs is run
  again on a second worker and compared (coordinator/verification.py); on a
  mismatch a third decides by majority. The outvoted worker is *convicted*: it
  gets no more jobs, its results are dropped from every running query, and a
  query whose plan had used one of them is rebuilt from the remaining results
  (a fresh plan replayed from a memo of trusted results, so only the convicted
  worker's jobs run again). A query's answer is held until its checks are in,
  and checks never change an answer: the plan sees each job's first result
  only, and honest results are identical.
- **Faults.** A failed attempt is retried on another worker (no reply: after a
  short cooldown of the worker). ``fault_strikes`` failures in a row, or one
  malformed result, quarantine a worker for ``fault_quarantine_s`` (doubling on
  each repeat). A job fails its query only when every eligible worker has
  failed it (or after ``max_attempts``); an attempt slower than
  ``job_timeout_s`` is duplicated on another worker.
- A finished, failed, expired or abandoned query cancels its outstanding attempts.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Any, Iterable

from stackcause import defaults
from stackcause.errors import (
    Busy,
    FarmError,
    InvalidInput,
    NoWorkers,
    QueryTimeout,
    StackcauseError,
    UnknownBackend,
    from_wire,
)
from stackcause.physics import RolloutOutcomes

from . import verification
from .admission import QueryCost, job_body_seconds
from .fairness import FairShare
from .plans import RolloutJob, Step

IDENTITY_MODES = ("declared", "credential")
TRANSIENT_FAILURES = frozenset({"no_reply", "send_failed"})
MAX_FAULT_QUARANTINE_S = 86_400.0
ORACLE = "(certified)"  # whose result a job settled without a rollout is (never a worker: ids are name/pid-zid)


@dataclass(frozen=True)
class DispatchConfig:
    default_backend: str = defaults.BACKEND
    credits_per_slot: int = 2
    job_timeout_s: float = 20.0
    max_attempts: int = 6
    quarantine_s: float = 1.0  # cooldown of a worker after an attempt that ended with no reply
    fault_strikes: int = 3  # failures in a row that quarantine a worker
    fault_quarantine_s: float = 60.0  # first quarantine; doubles on each repeat
    query_timeout_s: float = 600.0
    no_worker_grace_s: float = 5.0
    max_active_queries: int = 64
    max_queries_per_client: int = 8
    max_active_memory_mb: float = 2048.0
    plan_slots: int = 2
    plan_batch: int = 16  # results fed to a plan per plan step
    verify_fraction: float = 0.05
    verify_seed: int | None = None  # the key of the job selection; None: the coordinator draws a secret one
    verify_compare: str = "exact"
    identities: str = "declared"  # "credential": worker and client names are bound to credentials (deploy/)
    ban_s: float = 3600.0  # with credential identities: how long a convicted worker's name is refused
    client_weights: dict[str, float] = field(default_factory=dict)
    recent_errors: int = 20

    def __post_init__(self) -> None:
        positive = ("credits_per_slot", "job_timeout_s", "max_attempts", "fault_strikes", "query_timeout_s",
                    "max_active_queries", "max_queries_per_client", "max_active_memory_mb", "plan_slots",
                    "plan_batch", "recent_errors")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
                raise InvalidInput(f"must be a positive number, got {value!r}", field=f"dispatch.{name}")
        for name in ("quarantine_s", "fault_quarantine_s", "no_worker_grace_s", "ban_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise InvalidInput(f"must be a number >= 0, got {value!r}", field=f"dispatch.{name}")
        if not isinstance(self.verify_fraction, (int, float)) or not 0.0 <= self.verify_fraction <= 1.0:
            raise InvalidInput(f"must be within [0, 1], got {self.verify_fraction!r}", field="dispatch.verify_fraction")
        if self.verify_compare not in verification.COMPARE_MODES:
            raise InvalidInput(f"must be one of {', '.join(verification.COMPARE_MODES)}, got {self.verify_compare!r}",
                               field="dispatch.verify_compare")
        if self.identities not in IDENTITY_MODES:
            raise InvalidInput(f"must be one of {', '.join(IDENTITY_MODES)}, got {self.identities!r}",
                               field="dispatch.identities")
        if self.verify_seed is not None and (not isinstance(self.verify_seed, int) or not 0 <= self.verify_seed < 2**128):
            raise InvalidInput("must be an integer in [0, 2^128)", field="dispatch.verify_seed")
        for client, weight in dict(self.client_weights).items():
            if isinstance(weight, bool) or not isinstance(weight, (int, float)) or weight <= 0:
                raise InvalidInput(f"must be a positive number, got {weight!r}", field=f"dispatch.client_weights.{client}")


# --- stimuli ---------------------------------------------------------------------


@dataclass(frozen=True)
class WorkerJoined:
    worker_id: str
    backend: str
    capacity: int
    now: float
    zid: str = ""  # the Zenoh session holding the token: only its replies count (the shell checks)


@dataclass(frozen=True)
class WorkerLeft:
    """A worker's token dropped. With ``backend``/``capacity``/``zid`` given, only if they are the ones it joined with
    (another session declaring and dropping a look-alike token must not evict it)."""

    worker_id: str
    now: float
    backend: str | None = None
    capacity: int | None = None
    zid: str | None = None


@dataclass(frozen=True)
class QueryArrived:
    """A validated request; ``request`` is opaque here and handed back in :class:`BuildPlan`."""

    query_id: str
    request: Any
    cost: QueryCost
    now: float
    client: str = "anonymous"
    backend: str | None = None


@dataclass(frozen=True)
class PlanStepped:
    """The shell ran a :class:`BuildPlan` or :class:`FeedPlan`: the plan's steps, or its error."""

    query_id: str
    generation: int
    now: float
    steps: tuple[Step, ...] = ()
    error: StackcauseError | None = None
    progress: tuple[int, int] | None = None


@dataclass(frozen=True)
class AttemptFinished:
    """The Zenoh get of one attempt finished: with outcomes, an error, or nothing.

    ``forged`` counts replies that came from a session other than the worker's own (ignored by the shell)."""

    attempt_id: str
    now: float
    outcomes: RolloutOutcomes | None = None
    error: dict[str, Any] | None = None
    forged: int = 0


@dataclass(frozen=True)
class QueryAbandoned:
    query_id: str
    now: float


@dataclass(frozen=True)
class Tick:
    now: float


# --- instructions ----------------------------------------------------------------


@dataclass(frozen=True)
class SendJob:
    attempt_id: str
    job_id: str
    worker_id: str
    backend: str
    job: RolloutJob
    zid: str = ""


@dataclass(frozen=True)
class CancelJobs:
    worker_id: str
    job_ids: tuple[str, ...]


@dataclass(frozen=True)
class BuildPlan:
    """Build the query's plan (generation g replaces any older one) and run its ``start()``."""

    query_id: str
    generation: int
    request: Any


@dataclass(frozen=True)
class FeedPlan:
    """Feed these results, in order, to generation g of the query's plan."""

    query_id: str
    generation: int
    results: tuple[tuple[RolloutJob, RolloutOutcomes], ...]


@dataclass(frozen=True)
class ReplyAnswer:
    query_id: str
    answer: dict[str, Any]


@dataclass(frozen=True)
class ReplyError:
    query_id: str
    error: StackcauseError


@dataclass(frozen=True)
class QueryEnded:
    """The query is over (after its reply, if any): the shell drops its plan."""

    query_id: str


@dataclass(frozen=True)
class Progress:
    query_id: str
    done: int
    total: int


@dataclass(frozen=True)
class Notice:
    """Something an operator should see in the log (a worker quarantined or convicted, a plan rebuilt)."""

    code: str
    message: str


Instruction = SendJob | CancelJobs | BuildPlan | FeedPlan | ReplyAnswer | ReplyError | QueryEnded | Progress | Notice


# --- state -----------------------------------------------------------------------


@dataclass
class WorkerState:
    worker_id: str
    backend: str
    capacity: int
    credits: int
    zid: str = ""
    attempts: set[str] = field(default_factory=set)
    cooldown_until: float = 0.0  # after an attempt with no reply: a short pause, still eligible
    fault_until: float = 0.0  # quarantined for faults: not eligible
    fault_count: int = 0
    failures: int = 0  # in a row
    convicted: bool = False
    reason: str = ""
    jobs_done: int = 0
    rollouts_done: int = 0
    jobs_verified: int = 0

    @property
    def name(self) -> str:
        return self.worker_id.split("/", 1)[0]


@dataclass
class Attempt:
    attempt_id: str
    job_id: str
    worker_id: str
    sent_at: float
    job: RolloutJob
    vote: bool = False  # a verification or deciding run of an accepted result
    duplicated: bool = False
    cancelled: bool = False  # a cancel was sent; it keeps its credit until its get finishes


@dataclass
class JobState:
    job_id: str
    job: RolloutJob
    generation: int
    results: dict[str, RolloutOutcomes] = field(default_factory=dict)  # worker id -> its result (for the vote)
    accepted_from: str | None = None  # whose result the plan gets
    votes_needed: int = 1
    queued: bool = False
    live: set[str] = field(default_factory=set)
    failed_on: dict[str, dict[str, Any]] = field(default_factory=dict)
    tries: int = 0
    fed: bool = False
    settled: bool = False
    cancelled: bool = False
    vote_wait_since: float | None = None


@dataclass
class QueryState:
    query_id: str
    request: Any
    cost: QueryCost
    client: str
    backend: str
    started_at: float
    generation: int = 0
    plan_ready: bool = False
    plan_busy: bool = False
    jobs: dict[str, JobState] = field(default_factory=dict)
    queue: collections.deque[str] = field(default_factory=collections.deque)  # first runs and retries
    votes: collections.deque[str] = field(default_factory=collections.deque)  # verification and deciding runs
    feed: collections.deque[str] = field(default_factory=collections.deque)  # accepted, not yet fed
    unsettled: set[str] = field(default_factory=set)
    fed_from: collections.Counter[str] = field(default_factory=collections.Counter)
    memo: dict[tuple, tuple[str, RolloutOutcomes]] = field(default_factory=dict)
    answer: dict[str, Any] | None = None
    no_workers_since: float | None = None
    rollouts: int = 0
    rebuilds: int = 0
    served: int = 0  # when the dispatcher last gave this query a job (round-robin within its client)
    plan_served: int = 0


class Dispatcher:
    """``known_backends``: the backend names the coordinator's plugins register (None: not checked). A query for a
    name that is neither known nor run by a live worker is an ``unknown_backend`` error, not ``no_workers``."""

    def __init__(self, config: DispatchConfig | None = None, known_backends: frozenset[str] | None = None):
        self.config = config or DispatchConfig()
        self.known_backends = known_backends
        self.workers: dict[str, WorkerState] = {}
        self.queries: dict[str, QueryState] = {}
        self.attempts: dict[str, Attempt] = {}
        self.fair = FairShare(self.config.client_weights)
        self.convicted: set[str] = set()
        self.banned: dict[str, tuple[float, str]] = {}  # worker name -> (until, reason), credential identities only
        self._tokens: dict[str, tuple[str, int, str]] = {}  # worker id -> (backend, capacity, zid) it joined with
        self._plan_outstanding: dict[str, str] = {}  # query id -> client, one plan step each
        self._plan_clients_served: dict[str, int] = {}
        self._seq = 0
        self._attempt_seq = 0
        self._active_memory = 0
        self.errors: collections.deque[dict[str, Any]] = collections.deque(maxlen=self.config.recent_errors)
        self.completed_rollouts = 0
        self.checked_rollouts = 0  # verification and deciding runs
        self.completed_queries = 0
        self.abandoned_queries = 0
        self.refused_busy = 0
        self.jobs_verified = 0
        self.jobs_unverified = 0  # selected, but no other eligible worker could check it
        self.mismatches = 0
        self.rebuilds = 0
        self.forged_replies = 0
        self._rate_window: collections.deque[tuple[float, int]] = collections.deque()

    # -- entry point --------------------------------------------------------------

    def handle(self, event: object) -> list[Instruction]:
        out: list[Instruction] = []
        if isinstance(event, WorkerJoined):
            self._on_joined(event, out)
        elif isinstance(event, WorkerLeft):
            self._on_left(event, out)
        elif isinstance(event, QueryArrived):
            self._on_arrived(event, out)
        elif isinstance(event, PlanStepped):
            self._on_plan(event, out)
        elif isinstance(event, AttemptFinished):
            self._on_attempt(event, out)
        elif isinstance(event, QueryAbandoned):
            state = self.queries.get(event.query_id)
            if state is not None:
                self.abandoned_queries += 1
                self._finish(state, out, None)
        elif isinstance(event, Tick):
            self._on_tick(event, out)
        else:
            raise TypeError(f"unknown stimulus {event!r}")
        now = getattr(event, "now", 0.0)
        self._assign(now, out)
        self._plan_work(out)
        return out

    # -- membership ---------------------------------------------------------------

    def _on_joined(self, ev: WorkerJoined, out: list[Instruction]) -> None:
        token = (ev.backend, ev.capacity, ev.zid)
        known = self._tokens.get(ev.worker_id)
        if known is not None:
            if known != token:
                self._note("token_ignored", f"a second token for worker {ev.worker_id} ({ev.backend}/{ev.capacity}, "
                           f"session {ev.zid or '?'}) is ignored; it joined as {known[0]}/{known[1]}", out)
            return
        credits = max(1, ev.capacity) * self.config.credits_per_slot
        worker = WorkerState(ev.worker_id, ev.backend, ev.capacity, credits, zid=ev.zid)
        if ev.worker_id in self.convicted:
            worker.convicted, worker.reason = True, "convicted earlier"
        ban = self.banned.get(worker.name)
        if ban is not None and ban[0] > ev.now:
            worker.convicted, worker.reason = True, ban[1]
            self._note("banned", f"worker {ev.worker_id} joined, but its name {worker.name!r} is refused: {ban[1]}", out)
        self._tokens[ev.worker_id] = token
        self.workers[ev.worker_id] = worker

    def _on_left(self, ev: WorkerLeft, out: list[Instruction]) -> None:
        known = self._tokens.get(ev.worker_id)
        if known is None:
            return
        if ev.backend is not None and known != (ev.backend, ev.capacity, ev.zid):
            self._note("token_ignored", f"a look-alike token of worker {ev.worker_id} dropped; the worker stays", out)
            return
        worker = self.workers.pop(ev.worker_id, None)
        del self._tokens[ev.worker_id]
        if worker is None:
            return
        for attempt_id in sorted(worker.attempts):
            attempt = self.attempts.pop(attempt_id, None)
            if attempt is not None:
                self._attempt_failed(attempt, None, None, ev.now, out, reason=f"worker {ev.worker_id} left")

    def live_workers(self, backend: str, now: float | None = None) -> list[WorkerState]:
        return [w for w in self.workers.values() if w.backend == backend]

    def _eligible(self, worker: WorkerState, now: float) -> bool:
        """May get jobs (perhaps after a short cooldown): not convicted, not quarantined for faults."""
        return not worker.convicted and worker.fault_until <= now

    def _eligible_workers(self, backend: str, now: float) -> list[WorkerState]:
        return [w for w in self.workers.values() if w.backend == backend and self._eligible(w, now)]

    # -- admission ------------------------------------------------------------------

    def _on_arrived(self, ev: QueryArrived, out: list[Instruction]) -> None:
        backend = ev.backend or self.config.default_backend
        cfg = self.config
        mine = self.fair.clients.get(ev.client)
        memory_mb = (self._active_memory + ev.cost.memory_bytes) / 2**20
        refusal = None
        if len(self.queries) >= cfg.max_active_queries:
            refusal = (f"the coordinator is running {len(self.queries)} queries, its limit", cfg.max_active_queries,
                       "max_active_queries", list(self.queries.values()))
        elif mine is not None and mine.queries >= cfg.max_queries_per_client:
            refusal = (f"this client already runs {mine.queries} queries, the limit per client",
                       cfg.max_queries_per_client, "max_queries_per_client",
                       [q for q in self.queries.values() if q.client == ev.client])
        elif self.queries and memory_mb > cfg.max_active_memory_mb:
            refusal = (f"the running queries and this one would hold about {memory_mb:.0f} MB, over the limit",
                       cfg.max_active_memory_mb, "max_active_memory_mb", list(self.queries.values()))
        if refusal is not None:
            message, limit, limit_name, ahead = refusal
            retry = self._retry_after(ahead, ev.now)
            self.refused_busy += 1
            out.append(ReplyError(ev.query_id, Busy(f"{message}; retry in about {retry:g} s", limit=limit,
                                                    limit_name=limit_name, retry_after_s=retry)))
            out.append(QueryEnded(ev.query_id))
            return
        if not self.live_workers(backend):
            alive = sorted({w.backend for w in self.workers.values()})
            if self.known_backends is not None and backend not in self.known_backends:
                known = sorted(self.known_backends | set(alive))
                out.append(ReplyError(ev.query_id, UnknownBackend(
                    f"no backend named {backend!r}; known backends: {', '.join(known) or 'none'}", field="backend")))
                out.append(QueryEnded(ev.query_id))
                return
            out.append(ReplyError(ev.query_id, NoWorkers(
                f"no live worker runs backend {backend!r}"
                + (f" (live backends: {', '.join(alive)})" if alive else " (no workers are connected)"),
                field="backend")))
            out.append(QueryEnded(ev.query_id))
            return
        state = QueryState(ev.query_id, ev.request, ev.cost, ev.client, backend, ev.now)
        self.queries[ev.query_id] = state
        self.fair.join(ev.client)
        self._active_memory += ev.cost.memory_bytes

    def _retry_after(self, ahead: list[QueryState], now: float) -> float:
        """When a refused query should come back: the soonest one of ``ahead`` could end, at the recent rate."""
        rate = self._rate(now)
        if rate <= 0.0:
            capacity = sum(w.capacity for w in self.workers.values()) or 1
            rate = 100.0 * capacity  # before anything ran: a modest guess per worker slot
        remaining = [max(0, q.cost.rollouts - q.rollouts) for q in ahead] or [0]
        return float(min(60.0, max(0.5, round(min(remaining) / rate, 1))))

    # -- plan work (run by the shell; results come back as PlanStepped) --------------------

    def _plan_work(self, out: list[Instruction]) -> None:
        """Hand out plan steps: at most ``plan_slots`` at once, one per client, clients in turn."""
        while len(self._plan_outstanding) < self.config.plan_slots:
            busy_clients = set(self._plan_outstanding.values())
            wanting: dict[str, list[QueryState]] = collections.defaultdict(list)
            for q in self.queries.values():
                if q.client in busy_clients or q.plan_busy:
                    continue
                if not q.plan_ready or (q.feed and q.answer is None):
                    wanting[q.client].append(q)
            if not wanting:
                return
            client = min(wanting, key=lambda c: (self._plan_clients_served.get(c, 0), c))
            q = min(wanting[client], key=lambda s: (s.plan_served, s.started_at, s.query_id))
            self._seq += 1
            self._plan_clients_served[client] = self._seq
            q.plan_served = self._seq
            q.plan_busy = True
            self._plan_outstanding[q.query_id] = client
            if not q.plan_ready:
                out.append(BuildPlan(q.query_id, q.generation, q.request))
                continue
            batch = []
            while q.feed and len(batch) < self.config.plan_batch:
                job_id = q.feed.popleft()
                js = q.jobs.get(job_id)
                if js is None or js.accepted_from is None or js.fed:
                    continue
                js.fed = True
                q.fed_from[js.accepted_from] += 1
                batch.append((js.job, js.results[js.accepted_from]))
                self._maybe_forget(q, js)
            if batch:
                out.append(FeedPlan(q.query_id, q.generation, tuple(batch)))
            else:
                q.plan_busy = False
                del self._plan_outstanding[q.query_id]

    def _on_plan(self, ev: PlanStepped, out: list[Instruction]) -> None:
        self._plan_outstanding.pop(ev.query_id, None)
        state = self.queries.get(ev.query_id)
        if state is None:
            return
        state.plan_busy = False
        if ev.generation != state.generation:
            return  # a step of a plan that was since rebuilt
        if ev.error is not None:
            self._finish(state, out, ev.error)
            return
        state.plan_ready = True
        if ev.progress is not None and ev.progress[0] > 0:  # from the first results on: before them there is none
            out.append(Progress(state.query_id, int(ev.progress[0]), int(ev.progress[1])))
        for step in ev.steps:
            self._apply(state, step, ev.now, out)
        self._maybe_answer(state, out)

    def _apply(self, state: QueryState, step: Step, now: float, out: list[Instruction]) -> None:
        for job in step.jobs:
            job_id = f"{state.query_id}.{state.generation}.{job.key}"
            js = JobState(job_id, job, state.generation)
            state.jobs[job_id] = js
            hit = state.memo.get(verification.content_key(job)) if state.memo else None
            if hit is not None:  # a rebuilt plan asks again for a job a trusted worker already ran
                js.results[hit[0]] = hit[1]
                js.accepted_from = hit[0]
                js.settled = True
                state.feed.append(job_id)
            else:
                js.queued = True
                state.queue.append(job_id)
        for job, outcomes in step.settled:  # certified: known without a rollout, fed back in turn
            job_id = f"{state.query_id}.{state.generation}.{job.key}"
            js = JobState(job_id, job, state.generation)
            js.results[ORACLE] = outcomes
            js.accepted_from = ORACLE
            js.settled = True
            state.jobs[job_id] = js
            state.feed.append(job_id)
        for key in step.cancel:
            js = state.jobs.get(f"{state.query_id}.{state.generation}.{key}")
            if js is not None and js.accepted_from is None:
                js.cancelled = True
                self._cancel_attempts(js, out)
                self._maybe_forget(state, js)
        if step.answer is not None:
            answer = dict(step.answer)
            answer.setdefault("backend", state.backend)
            state.answer = answer

    def _maybe_answer(self, state: QueryState, out: list[Instruction]) -> None:
        """Reply once the plan answered and every check of a result it used is in."""
        if state.answer is None or state.query_id not in self.queries:
            return
        if state.unsettled:
            for js in list(state.jobs.values()):  # the plan needs nothing more but the checks
                if js.accepted_from is None and not js.cancelled:
                    js.cancelled = True
                    self._cancel_attempts(js, out)
                    self._maybe_forget(state, js)
            return
        self._finish(state, out, None, state.answer)

    def _finish(self, state: QueryState, out: list[Instruction], error: StackcauseError | None,
                answer: dict[str, Any] | None = None) -> None:
        if self.queries.pop(state.query_id, None) is None:
            return
        self.fair.leave(state.client)
        self._active_memory -= state.cost.memory_bytes
        for js in state.jobs.values():
            self._cancel_attempts(js, out)
        if answer is not None:
            self.completed_queries += 1
            out.append(ReplyAnswer(state.query_id, answer))
        elif error is not None:
            self._note(error.code, str(error))
            out.append(ReplyError(state.query_id, error))
        out.append(QueryEnded(state.query_id))

    def _cancel_attempts(self, js: JobState, out: list[Instruction]) -> None:
        by_worker: dict[str, list[str]] = collections.defaultdict(list)
        for attempt_id in js.live:
            attempt = self.attempts.get(attempt_id)
            if attempt is not None and not attempt.cancelled:
                attempt.cancelled = True
                by_worker[attempt.worker_id].append(js.job_id)  # it keeps its credit until its get finishes
        for worker_id, job_ids in sorted(by_worker.items()):
            out.append(CancelJobs(worker_id, tuple(sorted(set(job_ids)))))

    def _maybe_forget(self, state: QueryState, js: JobState) -> None:
        """Drop a job that needs nothing more (its poses are the bulk of a query's memory)."""
        if js.live or js.queued:
            return
        if js.cancelled or js.generation < state.generation or (js.settled and js.fed):
            state.jobs.pop(js.job_id, None)

    # -- attempts -----------------------------------------------------------------

    def _query_of(self, job_id: str) -> QueryState | None:
        return self.queries.get(job_id.split(".", 1)[0])

    def _on_attempt(self, ev: AttemptFinished, out: list[Instruction]) -> None:
        attempt = self.attempts.pop(ev.attempt_id, None)
        if attempt is None:
            return
        worker = self.workers.get(attempt.worker_id)
        if worker is not None:
            worker.attempts.discard(attempt.attempt_id)
            worker.credits += 1
        if ev.forged:
            self.forged_replies += ev.forged
            self._note("forged_reply", f"{ev.forged} reply(ies) to job {attempt.job_id} came from a session other "
                       f"than worker {attempt.worker_id}'s own; ignored", out)
        if ev.outcomes is not None:
            problem = verification.malformed(ev.outcomes, attempt.job)
            if problem is None:
                self._attempt_succeeded(attempt, worker, ev.outcomes, ev.now, out)
                return
            error = {"code": "bad_result", "message": f"malformed result for job {attempt.job_id}: {problem}"}
            self._attempt_failed(attempt, worker, error, ev.now, out, malformed=True)
            return
        self._attempt_failed(attempt, worker, ev.error, ev.now, out)

    def _attempt_succeeded(self, attempt: Attempt, worker: WorkerState | None, outcomes: RolloutOutcomes,
                           now: float, out: list[Instruction]) -> None:
        if attempt.worker_id in self.convicted:
            return  # a convicted worker's results never count
        rollouts = attempt.job.rollouts
        if worker is not None:
            worker.failures = 0
            worker.jobs_done += 1
            worker.rollouts_done += rollouts
        state = self._query_of(attempt.job_id)
        js = state.jobs.get(attempt.job_id) if state is not None else None
        if js is not None:
            js.live.discard(attempt.attempt_id)
        if state is None or js is None or attempt.worker_id in js.results:
            return
        if js.generation < state.generation or (js.cancelled and js.accepted_from is None):
            self._remember(state, js.job, attempt.worker_id, outcomes)  # a rebuilt plan may ask for it again
            self._maybe_forget(state, js)
            return
        js.results[attempt.worker_id] = outcomes
        if js.accepted_from is None:
            js.accepted_from = attempt.worker_id
            state.feed.append(js.job_id)
            state.rollouts += rollouts
            self.completed_rollouts += rollouts
            self._rate_window.append((now, rollouts))
            self._remember(state, js.job, attempt.worker_id, outcomes)
            if verification.selected(self.config.verify_seed or 0, js.job_id, self.config.verify_fraction):
                if self._voters(state, js, now):
                    js.votes_needed = 2
                else:
                    self.jobs_unverified += 1
        else:
            self.checked_rollouts += rollouts
        self._judge(state, js, now, out)

    def _judge(self, state: QueryState, js: JobState, now: float, out: list[Instruction]) -> None:
        """Compare a job's results: settle it, ask for another vote, or convict the outvoted."""
        groups = verification.groups(js.results, self.config.verify_compare)
        if len(groups) == 1:
            if len(js.results) < js.votes_needed:
                self._want_vote(state, js, now)
                return
            if len(js.results) >= 2 and not js.settled:
                self.jobs_verified += 1
                for worker_id in js.results:
                    if worker_id in self.workers:
                        self.workers[worker_id].jobs_verified += 1
            self._settle(state, js, out)
            return
        if js.votes_needed < 3 or len(js.results) == 2:
            self.mismatches += 1
            self._note("mismatch", f"workers {' and '.join(sorted(js.results))} returned different results for job "
                       f"{js.job_id}; a third worker decides", out)
        if len(groups[0]) >= 2 and len(groups[0]) > len(groups[1]):
            losers = [w for g in groups[1:] for w in g]
            for loser in losers:
                self._convict(loser, f"its result for job {js.job_id} disagreed with those of "
                              f"{', '.join(sorted(groups[0]))}", now, out)
            return
        if len(js.results) >= 3:
            self._finish(state, out, FarmError(
                f"workers {', '.join(sorted(js.results))} returned {len(groups)} different results for job "
                f"{js.job_id}: the backend is not reproducible across them (with different engine builds or CPUs "
                "set dispatch.verify_compare = \"labels\")"))
            return
        js.votes_needed = len(js.results) + 1
        self._want_vote(state, js, now)

    def _want_vote(self, state: QueryState, js: JobState, now: float) -> None:
        state.unsettled.add(js.job_id)
        js.settled = False
        if js.vote_wait_since is None:
            js.vote_wait_since = now
        if not js.queued:
            js.queued = True
            state.votes.append(js.job_id)

    def _settle(self, state: QueryState, js: JobState, out: list[Instruction]) -> None:
        js.settled = True
        js.vote_wait_since = None
        state.unsettled.discard(js.job_id)
        if js.live:  # a slow copy still running: no longer needed
            self._cancel_attempts(js, out)
        self._maybe_forget(state, js)
        self._maybe_answer(state, out)

    def _voters(self, state: QueryState, js: JobState, now: float) -> list[WorkerState]:
        """Eligible workers that could check this job: of its backend, none of those that already ran it."""
        taken = set(js.results) | set(js.failed_on)
        names = {self.workers[w].name for w in js.results if w in self.workers}
        by_name = self.config.identities == "credential"  # then a second process of one machine is no check
        return [w for w in self._eligible_workers(state.backend, now)
                if w.worker_id not in taken and not (by_name and w.name in names)]

    def _remember(self, state: QueryState, job: RolloutJob, worker_id: str, outcomes: RolloutOutcomes) -> None:
        if self.config.verify_fraction <= 0.0:
            return  # without checks a rebuild is rare (only a slow job's copy can disagree): not worth the memory
        state.memo.setdefault(verification.content_key(job), (worker_id, outcomes))

    def _attempt_failed(self, attempt: Attempt, worker: WorkerState | None, error: dict[str, Any] | None,
                        now: float, out: list[Instruction], *, malformed: bool = False, reason: str | None = None) -> None:
        code = str(error.get("code", "error")) if error else "no_reply"
        text = reason or (f"{code}: {error.get('message', '')}" if error else "no reply (worker gone or timed out)")
        self._note("attempt_failed", f"worker {attempt.worker_id}: {text}")
        if worker is not None and reason is None:
            worker.failures += 1
            if error is None:
                worker.cooldown_until = now + self.config.quarantine_s
            if malformed or worker.failures >= self.config.fault_strikes:
                why = text if malformed else f"{worker.failures} failed attempts in a row; last: {text}"
                self._quarantine(worker, now, why, out)
        state = self._query_of(attempt.job_id)
        js = state.jobs.get(attempt.job_id) if state is not None else None
        if js is None or state is None:
            return
        js.live.discard(attempt.attempt_id)
        if js.generation < state.generation or js.settled or (js.cancelled and js.accepted_from is None):
            self._maybe_forget(state, js)
            return
        if error is not None and code not in TRANSIENT_FAILURES:
            js.failed_on[attempt.worker_id] = error
        if js.live or js.queued:
            return  # another attempt runs it, or it is waiting for one
        js.tries += 1
        if js.tries >= self.config.max_attempts:
            self._finish(state, out, FarmError(f"job {js.job_id} failed {js.tries} times; last: {text}"))
            return
        eligible = self._eligible_workers(state.backend, now)
        untried = [w for w in eligible if w.worker_id not in js.failed_on and w.worker_id not in js.results]
        if eligible and not untried:
            if js.accepted_from is not None:
                self._give_up_vote(state, js, out, f"every other worker failed to check it (last: {text})")
                return
            failures = "; ".join(f"{w}: {e.get('code')}" for w, e in sorted(js.failed_on.items()))
            last = error or {}
            cause = from_wire(last) if last.get("code") not in (None, "bad_result", "error") else None
            message = f"job {js.job_id} failed on every eligible worker ({failures}); last: {text}"
            err = type(cause)(message, field=cause.field) if cause is not None and type(cause) is not StackcauseError \
                else FarmError(message)
            self._finish(state, out, err)
            return
        js.queued = True
        (state.votes if js.accepted_from is not None else state.queue).appendleft(js.job_id)

    def _give_up_vote(self, state: QueryState, js: JobState, out: list[Instruction], why: str) -> None:
        """A check cannot be had: keep an undisputed result unverified; a disputed one fails the query."""
        if len(verification.groups(js.results, self.config.verify_compare)) == 1:
            self.jobs_unverified += 1
            self._note("unverified", f"job {js.job_id} stays unverified: {why}")
            js.votes_needed = len(js.results)
            self._settle(state, js, out)
            return
        self._finish(state, out, FarmError(
            f"workers {' and '.join(sorted(js.results))} disagree on job {js.job_id} and no other worker can "
            f"decide ({why})"))

    def _quarantine(self, worker: WorkerState, now: float, why: str, out: list[Instruction]) -> None:
        worker.fault_count += 1
        span = min(MAX_FAULT_QUARANTINE_S, self.config.fault_quarantine_s * 2 ** (worker.fault_count - 1))
        worker.fault_until = now + span
        worker.failures = 0
        worker.reason = why
        self._note("quarantined", f"worker {worker.worker_id} quarantined for {span:g} s: {why}", out)

    def _convict(self, worker_id: str, why: str, now: float, out: list[Instruction]) -> None:
        """A worker outvoted on a result: no more jobs, its results dropped everywhere, tainted plans rebuilt."""
        if worker_id in self.convicted:
            return
        self.convicted.add(worker_id)
        worker = self.workers.get(worker_id)
        name = worker_id.split("/", 1)[0]
        if worker is not None:
            worker.convicted, worker.reason = True, why
        banned = ""
        if self.config.identities == "credential":
            self.banned[name] = (now + self.config.ban_s, f"worker {worker_id} of that name was convicted: {why}")
            banned = f"; its name {name!r} is refused for {self.config.ban_s:g} s"
        self._note("convicted", f"worker {worker_id} is quarantined as unreliable: {why}{banned}", out)
        live = [self.attempts[a] for a in sorted(worker.attempts) if a in self.attempts] if worker else []
        if live:
            out.append(CancelJobs(worker_id, tuple(sorted({a.job_id for a in live}))))
        for state in list(self.queries.values()):
            tainted = state.fed_from.get(worker_id, 0) > 0
            state.memo = {k: v for k, v in state.memo.items() if v[0] != worker_id}
            touched = []
            for js in list(state.jobs.values()):
                if worker_id not in js.results:
                    continue
                del js.results[worker_id]
                js.votes_needed = min(js.votes_needed, max(1, len(js.results)))
                if js.accepted_from == worker_id:
                    tainted = tainted or js.fed
                    js.accepted_from = next(iter(js.results), None)
                    js.fed = False
                if js.accepted_from is not None:
                    self._remember(state, js.job, js.accepted_from, js.results[js.accepted_from])
                touched.append(js)
            if tainted:
                self._rebuild(state, out)
                continue
            for js in touched:
                if js.generation < state.generation:
                    continue
                if js.accepted_from is None:
                    state.unsettled.discard(js.job_id)
                    js.settled = False
                    if not js.queued and not js.live and not js.cancelled:
                        js.queued = True
                        state.queue.appendleft(js.job_id)
                else:
                    if js.job_id not in state.feed:
                        state.feed.append(js.job_id)
                    self._judge(state, js, now, out)
                if state.query_id not in self.queries:
                    break

    def _rebuild(self, state: QueryState, out: list[Instruction]) -> None:
        """The plan used a convicted worker's result: build it afresh and replay the trusted results."""
        state.generation += 1
        state.rebuilds += 1
        self.rebuilds += 1
        state.plan_ready = False
        state.answer = None
        state.queue.clear()
        state.votes.clear()
        state.feed.clear()
        state.unsettled.clear()
        state.fed_from.clear()
        for js in list(state.jobs.values()):
            js.queued = False
            self._maybe_forget(state, js)  # old-generation jobs still running stay, to fill the memo
        self._note("rebuilt", f"query {state.query_id}: its plan is rebuilt without the convicted worker's results "
                   f"({len(state.memo)} trusted job results reused)", out)

    # -- time ---------------------------------------------------------------------

    def _on_tick(self, ev: Tick, out: list[Instruction]) -> None:
        now = ev.now
        for state in list(self.queries.values()):
            if now - state.started_at > self.config.query_timeout_s:
                self._finish(state, out, QueryTimeout(f"the query ran past its {self.config.query_timeout_s:g} s limit"))
                continue
            if self._eligible_workers(state.backend, now):
                state.no_workers_since = None
            else:
                state.no_workers_since = state.no_workers_since if state.no_workers_since is not None else now
                if now - state.no_workers_since > self.config.no_worker_grace_s:
                    self._finish(state, out, NoWorkers(f"no eligible worker of backend {state.backend!r} is left",
                                                       field="backend"))
                    continue
            for job_id in list(state.unsettled):
                js = state.jobs.get(job_id)
                if js is None or js.live or js.vote_wait_since is None:
                    continue
                if now - js.vote_wait_since > self.config.no_worker_grace_s and not self._voters(state, js, now):
                    self._give_up_vote(state, js, out, "no other eligible worker of its backend")
                    if state.query_id not in self.queries:
                        break
        for attempt in list(self.attempts.values()):
            if attempt.duplicated or now - attempt.sent_at < self.config.job_timeout_s:
                continue
            state = self._query_of(attempt.job_id)
            js = state.jobs.get(attempt.job_id) if state is not None else None
            if state is None or js is None or js.settled or js.queued or js.generation < state.generation:
                continue
            if js.accepted_from is None and js.cancelled:
                continue
            attempt.duplicated = True
            self._note("slow_job", f"job {attempt.job_id} on {attempt.worker_id} exceeded {self.config.job_timeout_s:g} s")
            js.queued = True  # a copy elsewhere; the original keeps running and may still win
            (state.votes if js.accepted_from is not None else state.queue).appendleft(js.job_id)
        while self._rate_window and now - self._rate_window[0][0] > 10.0:
            self._rate_window.popleft()

    # -- assignment ---------------------------------------------------------------

    def _assign(self, now: float, out: list[Instruction]) -> None:
        """Hand out free credits: checks first, then clients by fair share, a client's queries in turn.

        The workers with a free credit are listed once per call, by backend, and a worker leaves the list when its
        last credit goes, so a first run looks only at free workers of its backend (not every worker), and a call
        with no free credit returns after one pass over the workers."""
        available: dict[str, list[WorkerState]] = {}
        for w in self.workers.values():
            if w.credits > 0 and self._available(w, now):
                available.setdefault(w.backend, []).append(w)
        while True:
            free = {b for b, ws in available.items() if ws}
            if not free:
                return
            if self._assign_votes(free, now, out):
                self._drop_spent(available)
                continue
            waiting: dict[str, list[QueryState]] = collections.defaultdict(list)
            for q in self.queries.values():
                if q.queue and q.backend in free and q.answer is None:
                    waiting[q.client].append(q)
            progressed = False
            for client in self.fair.order(waiting):
                for q in sorted(waiting[client], key=lambda s: (s.served, s.started_at, s.query_id)):
                    if self._assign_from(q, q.queue, now, out, vote=False, available=available.get(q.backend, ())):
                        progressed = True
                        break
                if progressed:
                    break
            if not progressed:
                return
            self._drop_spent(available)

    @staticmethod
    def _drop_spent(available: dict[str, list[WorkerState]]) -> None:
        for backend, workers in available.items():
            if any(w.credits <= 0 for w in workers):
                available[backend] = [w for w in workers if w.credits > 0]

    def _assign_votes(self, free: set[str], now: float, out: list[Instruction]) -> bool:
        for q in sorted((q for q in self.queries.values() if q.votes), key=lambda s: s.started_at):
            if q.backend in free and self._assign_from(q, q.votes, now, out, vote=True):
                return True
        return False

    def _available(self, worker: WorkerState, now: float) -> bool:
        return worker.credits > 0 and self._eligible(worker, now) and worker.cooldown_until <= now

    def _assign_from(self, q: QueryState, jobs: collections.deque[str], now: float, out: list[Instruction],
                     *, vote: bool, available: Iterable[WorkerState] | None = None) -> bool:
        """Give the first job of ``jobs`` that a free worker may run to one; False if none could go."""
        for _ in range(len(jobs)):
            job_id = jobs.popleft()
            js = q.jobs.get(job_id)
            if js is None or js.generation < q.generation:
                continue
            if js.settled:
                js.queued = False
                self._maybe_forget(q, js)
                continue
            if js.cancelled and js.accepted_from is None:
                js.queued = False
                self._maybe_forget(q, js)
                continue
            worker = self._pick_worker(q, js, now, available)
            if worker is None:
                jobs.append(job_id)  # none free for this one now; look at the next
                continue
            js.queued = False
            self._attempt_seq += 1
            attempt_id = f"{job_id}#{self._attempt_seq}"
            self.attempts[attempt_id] = Attempt(attempt_id, job_id, worker.worker_id, now, js.job, vote=vote)
            worker.attempts.add(attempt_id)
            worker.credits -= 1
            js.live.add(attempt_id)
            if not vote:
                self.fair.charge(q.client, job_body_seconds(js.job.rollouts, js.job.scene.n_blocks, js.job.settings),
                                 js.job.rollouts)
            self._seq += 1
            q.served = self._seq
            out.append(SendJob(attempt_id, job_id, worker.worker_id, q.backend, js.job, zid=worker.zid))
            return True
        return False

    def _pick_worker(self, q: QueryState, js: JobState, now: float,
                     available: Iterable[WorkerState] | None = None) -> WorkerState | None:
        """The free worker with the most credits per slot (ties: the larger id) among those that may run ``js``;
        ``available``: the free workers of the query's backend, if the caller has them listed."""
        running = {self.attempts[a].worker_id for a in js.live if a in self.attempts}
        avoid = set(js.results) | set(js.failed_on) | running
        if js.accepted_from is not None:
            candidates = [w for w in self._voters(q, js, now) if w.worker_id not in running]
        elif available is not None:  # listed free by the caller in this call, at this ``now``
            free = [w for w in available if w.credits > 0 and w.worker_id not in avoid]
            return max(free, key=lambda w: (w.credits / w.capacity, w.worker_id)) if free else None
        else:
            candidates = [w for w in self.workers.values() if w.backend == q.backend and w.worker_id not in avoid]
        best: WorkerState | None = None
        for worker in candidates:
            if not self._available(worker, now):
                continue
            if best is None or (worker.credits / worker.capacity, worker.worker_id) > (best.credits / best.capacity,
                                                                                         best.worker_id):
                best = worker
        return best

    # -- status -------------------------------------------------------------------

    def _note(self, code: str, message: str, out: list[Instruction] | None = None) -> None:
        self.errors.append({"code": code, "message": message})
        if out is not None:
            out.append(Notice(code, message))

    def _rate(self, now: float) -> float:
        window = [r for t, r in self._rate_window if now - t <= 10.0]
        if not window:
            return 0.0
        span = min(10.0, max(1.0, now - self._rate_window[0][0]))
        return sum(window) / span

    def status(self, now: float) -> dict[str, Any]:
        backends: dict[str, dict[str, int]] = {}
        for w in self.workers.values():
            b = backends.setdefault(w.backend, {"workers": 0, "capacity": 0})
            b["workers"] += 1
            b["capacity"] += w.capacity
        clients = collections.Counter(q.client for q in self.queries.values())
        return {
            "query": "status",
            "workers": [
                {
                    "id": w.worker_id,
                    "backend": w.backend,
                    "capacity": w.capacity,
                    "jobs_in_flight": len(w.attempts),
                    "jobs_done": w.jobs_done,
                    "rollouts_done": w.rollouts_done,
                    "jobs_verified": w.jobs_verified,
                    "quarantined": w.convicted or w.fault_until > now or w.cooldown_until > now,
                    "convicted": w.convicted,
                    "quarantined_for_s": (None if w.convicted else round(max(0.0, w.fault_until - now), 1)),
                    "reason": w.reason if (w.convicted or w.fault_until > now) else "",
                }
                for w in sorted(self.workers.values(), key=lambda w: w.worker_id)
            ],
            "backends": backends,
            "default_backend": self.config.default_backend,
            "jobs_in_flight": len(self.attempts),
            "queries_active": len(self.queries),
            "queries_limit": self.config.max_active_queries,
            "queries_per_client_limit": self.config.max_queries_per_client,
            "queries_completed": self.completed_queries,
            "queries_cancelled": self.abandoned_queries,
            "queries_refused_busy": self.refused_busy,
            "clients": [
                {"client": c, "queries_active": n,
                 "rollouts_given": self.fair.clients[c].rollouts if c in self.fair.clients else 0}
                for c, n in sorted(clients.items())
            ],
            "rollouts_completed": self.completed_rollouts,
            "rollouts_checked": self.checked_rollouts,
            "rollouts_per_s": self._rate(now),
            "verification": {
                "fraction": self.config.verify_fraction,
                "compare": self.config.verify_compare,
                "jobs_verified": self.jobs_verified,
                "jobs_unverified": self.jobs_unverified,
                "mismatches": self.mismatches,
                "workers_convicted": len(self.convicted),
                "plans_rebuilt": self.rebuilds,
            },
            "forged_replies": self.forged_replies,
            "banned_names": sorted(n for n, (until, _) in self.banned.items() if until > now),
            "recent_errors": list(self.errors),
        }

