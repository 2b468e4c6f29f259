"""Dispatch bookkeeping as a pure state machine: stimuli in, instructions out.

The Zenoh shell (:mod:`stackcause.coordinator.service`) turns network events into the
stimuli below, feeds them to :meth:`Dispatcher.handle` one at a time from a
single thread, and carries out the instructions it gets back. Nothing here
touches the network or the clock: time comes in on every stimulus.

Policy (see docs/farm.md for the reasons):

- Credit-based push. A worker announces a capacity c and gets ``c * depth``
  credits; a job attempt takes one credit until its Zenoh get finishes. Faster
  workers return credits sooner, so unequal machines balance themselves.
- Jobs of all active queries are served round-robin (least recently served
  first), so a small query is not stuck behind a large one.
- A failed attempt (worker died, error reply, no reply) re-queues the job at the
  front and quarantines the worker briefly; a worker whose liveliness token
  drops loses all its attempts at once. An attempt slower than ``job_timeout_s``
  is duplicated on another worker; whichever result arrives first counts, and
  results are counted at most once per job.
- A finished, failed or expired query cancels its outstanding attempts.
- Bounded: at most ``max_active_queries`` queries are admitted (the next gets
  :class:`~stackcause.errors.Busy`), and jobs in flight never exceed the credits.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from typing import Any

from stackcause import defaults
from stackcause.errors import (
    Busy,
    FarmError,
    InvalidInput,
    InvalidTower,
    LimitExceeded,
    NoWorkers,
    QueryTimeout,
    SimulationFailed,
    StackcauseError,
    UnknownBackend,
    from_wire,
)
from stackcause.physics import RolloutOutcomes

from .plans import QueryPlan, RolloutJob, Step


@dataclass(frozen=True)
class DispatchConfig:
    default_backend: str = defaults.BACKEND
    credits_per_slot: int = 2
    job_timeout_s: float = 20.0
    max_attempts: int = 6
    quarantine_s: float = 1.0
    query_timeout_s: float = 600.0
    no_worker_grace_s: float = 5.0
    max_active_queries: int = 16
    recent_errors: int = 20


DETERMINISTIC_ERRORS = frozenset(c.code for c in (SimulationFailed, InvalidInput, InvalidTower, LimitExceeded))


# --- stimuli ---------------------------------------------------------------------


@dataclass(frozen=True)
class WorkerJoined:
    worker_id: str
    backend: str
    capacity: int
    now: float


@dataclass(frozen=True)
class WorkerLeft:
    worker_id: str
    now: float


@dataclass(frozen=True)
class QuerySubmitted:
    query_id: str
    plan: QueryPlan
    now: float


@dataclass(frozen=True)
class AttemptFinished:
    """The Zenoh get of one attempt finished: with outcomes, an error, or nothing."""

    attempt_id: str
    now: float
    outcomes: RolloutOutcomes | None = None
    error: dict[str, Any] | None = None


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


@dataclass(frozen=True)
class CancelJobs:
    worker_id: str
    job_ids: tuple[str, ...]


@dataclass(frozen=True)
class ReplyAnswer:
    query_id: str
    answer: dict[str, Any]


@dataclass(frozen=True)
class ReplyError:
    query_id: str
    error: StackcauseError


Instruction = SendJob | CancelJobs | ReplyAnswer | ReplyError


# --- state -----------------------------------------------------------------------


@dataclass
class WorkerState:
    worker_id: str
    backend: str
    capacity: int
    credits: int
    attempts: set[str] = field(default_factory=set)
    quarantined_until: float = 0.0
    jobs_done: int = 0
    rollouts_done: int = 0


@dataclass
class Attempt:
    attempt_id: str
    job_id: str
    worker_id: str
    sent_at: float
    duplicated: bool = False


@dataclass
class QueryState:
    query_id: str
    plan: QueryPlan
    backend: str
    started_at: float
    jobs: dict[str, RolloutJob] = field(default_factory=dict)
    queue: collections.deque[str] = field(default_factory=collections.deque)
    live_attempts: dict[str, set[str]] = field(default_factory=dict)  # job id -> attempt ids
    done: set[str] = field(default_factory=set)
    tries: collections.Counter[str] = field(default_factory=collections.Counter)
    no_workers_since: float | None = None
    rollouts: int = 0


class Dispatcher:
    """``known_backends``: the backend names the coordinator's plugins register (None: not checked). A query for a
    name that is neither known nor run by a live worker is an ``unknown_backend`` error, not ``no_workers``."""

    def __init__(self, config: DispatchConfig | None = None, known_backends: frozenset[str] | None = None):
        self.config = config or DispatchConfig()
        self.known_backends = known_backends
        self.workers: dict[str, WorkerState] = {}
        self.queries: dict[str, QueryState] = {}
        self.attempts: dict[str, Attempt] = {}
        self._order: collections.deque[str] = collections.deque()  # round-robin over queries
        self._attempt_seq = 0
        self.errors: collections.deque[dict[str, Any]] = collections.deque(maxlen=self.config.recent_errors)
        self.completed_rollouts = 0
        self.completed_queries = 0
        self.abandoned_queries = 0  # cancelled by their client (QueryAbandoned)
        self._rate_window: collections.deque[tuple[float, int]] = collections.deque()

    # -- entry point --------------------------------------------------------------

    def handle(self, event: object) -> list[Instruction]:
        out: list[Instruction] = []
        if isinstance(event, WorkerJoined):
            self._on_joined(event)
        elif isinstance(event, WorkerLeft):
            self._on_left(event, out)
        elif isinstance(event, QuerySubmitted):
            self._on_submitted(event, out)
        elif isinstance(event, AttemptFinished):
            self._on_attempt(event, out)
        elif isinstance(event, QueryAbandoned):
            if event.query_id in self.queries:
                self.abandoned_queries += 1
                self._finish(self.queries[event.query_id], out, None)
        elif isinstance(event, Tick):
            self._on_tick(event, out)
        else:
            raise TypeError(f"unknown stimulus {event!r}")
        now = getattr(event, "now", 0.0)
        self._assign(now, out)
        return out

    # -- membership ---------------------------------------------------------------

    def _on_joined(self, ev: WorkerJoined) -> None:
        if ev.worker_id in self.workers:
            return
        credits = max(1, ev.capacity) * self.config.credits_per_slot
        self.workers[ev.worker_id] = WorkerState(ev.worker_id, ev.backend, ev.capacity, credits)

    def _on_left(self, ev: WorkerLeft, out: list[Instruction]) -> None:
        worker = self.workers.pop(ev.worker_id, None)
        if worker is None:
            return
        for attempt_id in sorted(worker.attempts):
            attempt = self.attempts.pop(attempt_id, None)
            if attempt is not None:
                self._attempt_failed(attempt, ev.now, f"worker {ev.worker_id} left", out, requeue_front=True)

    def live_workers(self, backend: str, now: float | None = None) -> list[WorkerState]:
        return [w for w in self.workers.values() if w.backend == backend]

    # -- queries ------------------------------------------------------------------

    def _on_submitted(self, ev: QuerySubmitted, out: list[Instruction]) -> None:
        backend = ev.plan.backend or self.config.default_backend
        if len(self.queries) >= self.config.max_active_queries:
            out.append(
                ReplyError(
                    ev.query_id,
                    Busy(
                        f"the coordinator is running {len(self.queries)} queries, its limit; retry shortly",
                        limit=self.config.max_active_queries,
                    ),
                )
            )
            return
        if not self.live_workers(backend):
            alive = sorted({w.backend for w in self.workers.values()})
            if self.known_backends is not None and backend not in self.known_backends:
                known = sorted(self.known_backends | set(alive))
                out.append(ReplyError(ev.query_id, UnknownBackend(
                    f"no backend named {backend!r}; known backends: {', '.join(known) or 'none'}", field="backend")))
                return
            out.append(
                ReplyError(
                    ev.query_id,
                    NoWorkers(
                        f"no live worker runs backend {backend!r}"
                        + (f" (live backends: {', '.join(alive)})" if alive else " (no workers are connected)"),
                        field="backend",
                    ),
                )
            )
            return
        state = QueryState(ev.query_id, ev.plan, backend, ev.now)
        self.queries[ev.query_id] = state
        self._order.appendleft(ev.query_id)  # least recently served goes first: a new query never waits a turn
        try:
            step = ev.plan.start()
        except StackcauseError as exc:
            self._finish(state, out, exc)
            return
        self._apply(state, step, out)

    def _apply(self, state: QueryState, step: Step, out: list[Instruction]) -> None:
        for job in step.jobs:
            job_id = f"{state.query_id}.{job.key}"
            state.jobs[job_id] = job
            state.queue.append(job_id)
        for key in step.cancel:
            job_id = f"{state.query_id}.{key}"
            state.done.add(job_id)
            self._cancel_attempts(state, job_id, out)
        if step.answer is not None:
            answer = dict(step.answer)
            answer.setdefault("backend", state.backend)
            self._finish(state, out, None, answer)

    def _finish(
        self,
        state: QueryState,
        out: list[Instruction],
        error: StackcauseError | None,
        answer: dict[str, Any] | None = None,
    ) -> None:
        self.queries.pop(state.query_id, None)
        try:
            self._order.remove(state.query_id)
        except ValueError:
            pass
        for job_id in list(state.live_attempts):
            self._cancel_attempts(state, job_id, out)
        if answer is not None:
            self.completed_queries += 1
            out.append(ReplyAnswer(state.query_id, answer))
        elif error is not None:
            self._note_error(error.code, str(error))
            out.append(ReplyError(state.query_id, error))

    def _cancel_attempts(self, state: QueryState, job_id: str, out: list[Instruction]) -> None:
        by_worker: dict[str, list[str]] = collections.defaultdict(list)
        for attempt_id in state.live_attempts.pop(job_id, set()):
            attempt = self.attempts.get(attempt_id)
            if attempt is not None:
                by_worker[attempt.worker_id].append(job_id)
                # The attempt keeps its credit until its get finishes; its result is ignored.
        for worker_id, job_ids in sorted(by_worker.items()):
            out.append(CancelJobs(worker_id, tuple(sorted(job_ids))))

    # -- attempts -----------------------------------------------------------------

    def _on_attempt(self, ev: AttemptFinished, out: list[Instruction]) -> None:
        attempt = self.attempts.pop(ev.attempt_id, None)
        if attempt is None:
            return
        worker = self.workers.get(attempt.worker_id)
        if worker is not None:
            worker.attempts.discard(attempt.attempt_id)
            worker.credits += 1
        if ev.outcomes is not None:
            self._attempt_succeeded(attempt, ev.outcomes, ev.now, worker, out)
            return
        reason = "no reply (worker gone or timed out)"
        if ev.error is not None:
            reason = f"{ev.error.get('code', 'error')}: {ev.error.get('message', '')}"
            if ev.error.get("code") in DETERMINISTIC_ERRORS:
                # The same job would fail the same way on any worker: fail the query.
                state = self._query_of(attempt.job_id)
                if state is not None and attempt.job_id not in state.done:
                    self._finish(state, out, from_wire(ev.error))
                return
        if worker is not None:
            worker.quarantined_until = ev.now + self.config.quarantine_s
        self._attempt_failed(attempt, ev.now, f"worker {attempt.worker_id}: {reason}", out, requeue_front=True)

    def _attempt_succeeded(
        self, attempt: Attempt, outcomes: RolloutOutcomes, now: float, worker: WorkerState | None, out: list[Instruction]
    ) -> None:
        state = self._query_of(attempt.job_id)
        if state is None or attempt.job_id in state.done:
            return  # the query is over, or another attempt already counted
        job = state.jobs[attempt.job_id]
        if len(outcomes) != job.rollouts:
            self._attempt_failed(attempt, now, f"worker {attempt.worker_id} returned {len(outcomes)} rollouts", out, True)
            return
        state.done.add(attempt.job_id)
        others = state.live_attempts.pop(attempt.job_id, set())
        others.discard(attempt.attempt_id)
        if others:
            state.live_attempts[attempt.job_id] = others
            self._cancel_attempts(state, attempt.job_id, out)
        if worker is not None:
            worker.jobs_done += 1
            worker.rollouts_done += job.rollouts
        state.rollouts += job.rollouts
        self.completed_rollouts += job.rollouts
        self._rate_window.append((now, job.rollouts))
        try:
            step = state.plan.on_result(job, outcomes)
        except StackcauseError as exc:
            self._finish(state, out, exc)
            return
        del state.jobs[attempt.job_id]
        self._apply(state, step, out)

    def _attempt_failed(self, attempt: Attempt, now: float, reason: str, out: list[Instruction], requeue_front: bool) -> None:
        self._note_error("attempt_failed", reason)
        state = self._query_of(attempt.job_id)
        if state is None or attempt.job_id in state.done:
            return
        live = state.live_attempts.get(attempt.job_id, set())
        live.discard(attempt.attempt_id)
        if live:
            return  # another attempt is still running this job
        state.live_attempts.pop(attempt.job_id, None)
        state.tries[attempt.job_id] += 1
        if state.tries[attempt.job_id] >= self.config.max_attempts:
            self._finish(
                state,
                out,
                FarmError(f"job {attempt.job_id} failed {state.tries[attempt.job_id]} times; last: {reason}"),
            )
            return
        if requeue_front:
            state.queue.appendleft(attempt.job_id)
        else:
            state.queue.append(attempt.job_id)

    def _query_of(self, job_id: str) -> QueryState | None:
        return self.queries.get(job_id.rsplit(".", 1)[0])

    # -- time ---------------------------------------------------------------------

    def _on_tick(self, ev: Tick, out: list[Instruction]) -> None:
        now = ev.now
        for state in list(self.queries.values()):
            if now - state.started_at > self.config.query_timeout_s:
                self._finish(state, out, QueryTimeout(f"the query ran past its {self.config.query_timeout_s:g} s limit"))
                continue
            if self.live_workers(state.backend):
                state.no_workers_since = None
            else:
                state.no_workers_since = state.no_workers_since if state.no_workers_since is not None else now
                if now - state.no_workers_since > self.config.no_worker_grace_s:
                    self._finish(state, out, NoWorkers(f"every worker of backend {state.backend!r} left", field="backend"))
                    continue
        for attempt in list(self.attempts.values()):
            if attempt.duplicated or now - attempt.sent_at < self.config.job_timeout_s:
                continue
            state = self._query_of(attempt.job_id)
            if state is None or attempt.job_id in state.done:
                continue
            attempt.duplicated = True
            self._note_error("slow_job", f"job {attempt.job_id} on {attempt.worker_id} exceeded {self.config.job_timeout_s:g} s")
            # Re-dispatch a copy; the original keeps running and may still win.
            state.queue.appendleft(attempt.job_id)
        while self._rate_window and now - self._rate_window[0][0] > 10.0:
            self._rate_window.popleft()

    # -- assignment ---------------------------------------------------------------

    def _assign(self, now: float, out: list[Instruction]) -> None:
        """Hand out free credits; the query served last goes to the back of the line."""
        progress = True
        while progress:
            progress = False
            for query_id in list(self._order):
                state = self.queries[query_id]
                job_id = self._next_job(state)
                if job_id is None:
                    continue
                worker = self._pick_worker(state, job_id, now)
                if worker is None:
                    state.queue.appendleft(job_id)
                    continue
                self._attempt_seq += 1
                attempt_id = f"{job_id}#{self._attempt_seq}"
                self.attempts[attempt_id] = Attempt(attempt_id, job_id, worker.worker_id, now)
                worker.attempts.add(attempt_id)
                worker.credits -= 1
                state.live_attempts.setdefault(job_id, set()).add(attempt_id)
                out.append(SendJob(attempt_id, job_id, worker.worker_id, state.backend, state.jobs[job_id]))
                self._order.remove(query_id)
                self._order.append(query_id)
                progress = True
                break

    def _next_job(self, state: QueryState) -> str | None:
        while state.queue:
            job_id = state.queue.popleft()
            if job_id in state.done or job_id not in state.jobs:
                continue
            return job_id
        return None

    def _pick_worker(self, state: QueryState, job_id: str, now: float) -> WorkerState | None:
        busy_on_job = {self.attempts[a].worker_id for a in state.live_attempts.get(job_id, ()) if a in self.attempts}
        best: WorkerState | None = None
        for worker in self.workers.values():
            if worker.backend != state.backend or worker.credits <= 0 or worker.quarantined_until > now:
                continue
            if worker.worker_id in busy_on_job:
                continue
            if best is None or (worker.credits / worker.capacity, worker.worker_id) > (best.credits / best.capacity, best.worker_id):
                best = worker
        return best

    # -- status -------------------------------------------------------------------

    def _note_error(self, code: str, message: str) -> None:
        self.errors.append({"code": code, "message": message})

    def status(self, now: float) -> dict[str, Any]:
        window = [r for t, r in self._rate_window if now - t <= 10.0]
        span = min(10.0, max(1e-9, now - self._rate_window[0][0])) if self._rate_window else 10.0
        backends: dict[str, dict[str, int]] = {}
        for w in self.workers.values():
            b = backends.setdefault(w.backend, {"workers": 0, "capacity": 0})
            b["workers"] += 1
            b["capacity"] += w.capacity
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
                    "quarantined": w.quarantined_until > now,
                }
                for w in sorted(self.workers.values(), key=lambda w: w.worker_id)
            ],
            "backends": backends,
            "default_backend": self.config.default_backend,
            "jobs_in_flight": len(self.attempts),
            "queries_active": len(self.queries),
            "queries_limit": self.config.max_active_queries,
            "queries_completed": self.completed_queries,
            "queries_cancelled": self.abandoned_queries,
            "rollouts_completed": self.completed_rollouts,
            "rollouts_per_s": sum(window) / span if window else 0.0,
            "recent_errors": list(self.errors),
        }
