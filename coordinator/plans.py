"""Query plans: pure state machines from a request to rollout jobs to an answer.

A plan knows nothing of Zenoh or engines. ``start()`` and ``on_result()``
return a :class:`Step`: jobs to run, job keys no longer needed, and, once the
plan is complete, the answer. A plan's answer depends only on the outcomes of
its jobs, never on the order they arrive in, so the same seed gives the same
answer on one worker, on four, in-process, or with a worker dying on the way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from stackcause import stats
from stackcause.physics import RolloutOutcomes, RolloutParameters, Scene, SimSettings

from .requests import StabilityRequest

DEFAULT_JOB_ROLLOUTS = 25


@dataclass(frozen=True)
class RolloutJob:
    """A batch of rollouts of one scene. ``key`` is unique within its plan."""

    key: int
    scene: Scene
    poses: np.ndarray  # (R, n, 7) concrete initial states
    settings: SimSettings
    tag: Any = None  # the plan's own bookkeeping (e.g. which candidate, which world)
    parameters: RolloutParameters | None = None  # per-rollout physical parameters (None: the scene's)

    @property
    def rollouts(self) -> int:
        return int(self.poses.shape[0])


@dataclass
class Step:
    jobs: list[RolloutJob] = field(default_factory=list)
    cancel: list[int] = field(default_factory=list)
    answer: dict[str, Any] | None = None
    # jobs whose outcomes are known without a rollout (certified, coordinator/certify.py): the runner
    # feeds them back to the plan like results, in turn with the rest (so one step's work stays bounded)
    settled: list[tuple[RolloutJob, RolloutOutcomes]] = field(default_factory=list)


class QueryPlan(Protocol):
    kind: str
    backend: str | None

    def start(self) -> Step: ...

    def on_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> Step: ...


LARGE_QUERY_JOBS = 32


def job_size(samples: int, base: int = DEFAULT_JOB_ROLLOUTS) -> int:
    """Rollouts per job for a query of ``samples``: ``base`` for small queries (enough jobs to spread over the
    workers), growing to ``4 x base`` for large ones (at least ``LARGE_QUERY_JOBS`` jobs), since each job costs
    the coordinator and the worker a fixed amount on top of its rollouts. The split never changes an answer."""
    base = max(1, int(base))
    return max(base, min(4 * base, math.ceil(samples / LARGE_QUERY_JOBS)))


def sample_chunks(n_samples: int, chunk: int) -> list[np.ndarray]:
    return [np.arange(lo, min(lo + chunk, n_samples)) for lo in range(0, n_samples, chunk)]


class StabilityPlan:
    """Monte Carlo over S0 ~ p(S0 | z0) with A = NULL: one rollout per sample.

    With a physical prior (``request.physical``) each sample also draws its masses, frictions, centres of mass
    and table friction (:meth:`stackcause.noise.PhysicalPrior.draw`), sent with the job.

    Without sensor noise or physical uncertainty every sample is the observed tower itself and the engines are
    deterministic, so one rollout is the exact answer: the plan runs one, and the answer says ``deterministic`` (``ci`` is [p, p]).

    Jobs are planned lazily: ``first`` jobs at the start (so the first job leaves after one small sampling
    call, however large the query), then as results come in, topped up to ``window`` jobs in flight, at most
    ``refill`` jobs at a time, each batch of jobs drawn and settled in one vectorised call. So drawing and
    settling a large query is spread over its run, overlapped with the workers' physics, and only the
    window's poses are held.
    """

    kind = "stability"
    reports_blocks_fell = True  # per-block fall probabilities: certification settles stands only (coordinator/certify.py)

    def __init__(self, request: StabilityRequest, job_rollouts: int = DEFAULT_JOB_ROLLOUTS, window: int = 64,
                 first: int = 8, refill: int = 16):
        self.request = request
        self.backend = request.backend
        self.deterministic = (request.sensor_noise.is_zero and request.physical.is_zero
                              and request.tower_prior.is_flat)
        self.samples = 1 if self.deterministic else request.samples
        self.job_rollouts = job_size(self.samples, job_rollouts)
        self.window = max(1, int(window))
        self.first = max(1, min(int(first), self.window))
        self.refill = max(1, int(refill))
        self._chunks = math.ceil(self.samples / self.job_rollouts)
        self._planned = 0  # chunks handed out so far, in order
        self._pending: set[int] = set()
        self._done = 0  # rollouts whose outcomes are in
        n = request.tower.n_blocks
        self._fell = np.zeros(self.samples, dtype=bool)
        self._block_fell = np.zeros((self.samples, n), dtype=bool)
        self._sim_time = np.zeros(self.samples)

    def _next_jobs(self, count: int) -> list[RolloutJob]:
        """The next ``count`` chunks as jobs, their samples drawn and settled in one call (sample k's state depends
        on k only, so how chunks are grouped into calls changes nothing)."""
        req = self.request
        tower = req.tower
        keys = range(self._planned, min(self._planned + max(0, count), self._chunks))
        if not keys:
            return []
        lo = keys[0] * self.job_rollouts
        hi = min((keys[-1] + 1) * self.job_rollouts, self.samples)
        idx = np.arange(lo, hi)
        poses = req.tower_prior.sample(tower.poses, tower.sizes, req.sensor_noise, req.seed, idx)
        params = req.physical.draw(req.seed, idx, tower.masses, np.array([b.friction for b in tower.blocks]),
                                   tower.sizes)
        jobs = []
        for key in keys:
            a = key * self.job_rollouts
            b = min(a + self.job_rollouts, self.samples)
            jobs.append(RolloutJob(key, tower.scene, poses[a - lo:b - lo], req.settings, tag=np.arange(a, b),
                                   parameters=None if params is None else params.rows(np.arange(a - lo, b - lo))))
            self._pending.add(key)
        self._planned = keys[-1] + 1
        return jobs

    def start(self) -> Step:
        return Step(jobs=self._next_jobs(self.first))

    def _refill_count(self) -> int:
        """Jobs to plan now: none until a whole ``refill`` batch fits the window (or the rest of the query does,
        or nothing is in flight), so sampling runs in batches, not a call per result."""
        room = self.window - len(self._pending)
        remaining = self._chunks - self._planned
        batch = min(self.refill, self.window, remaining)
        return min(room, batch) if room >= batch or not self._pending else 0

    def on_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> Step:
        if job.key not in self._pending:
            return Step()  # a duplicate; counted once already
        self._pending.discard(job.key)
        idx = job.tag
        self._done += len(idx)
        self._fell[idx] = outcomes.fell
        self._block_fell[idx] = outcomes.block_fell
        self._sim_time[idx] = outcomes.sim_time_s
        if self._pending or self._planned < self._chunks:
            return Step(jobs=self._next_jobs(self._refill_count()))
        return Step(answer=self.answer())

    def progress(self) -> tuple[int, int]:
        """Rollouts done and planned so far."""
        return self._done, self.samples

    def answer(self) -> dict[str, Any]:
        req = self.request
        n = self.samples
        stood = int(n - self._fell.sum())
        lo, hi = (stood / n, stood / n) if self.deterministic else stats.wilson_interval(stood, n)
        return {
            "query": "stability",
            "p_stable": stood / n,
            "ci": [lo, hi],
            "deterministic": self.deterministic,
            "samples": n,
            "stood": stood,
            "rollouts": n,
            "seed": req.seed,
            "sensor_noise": req.sensor_noise.to_dict(),
            **({} if req.physical.is_zero else {"physical": req.physical.to_dict()}),
            **({} if req.tower_prior.is_flat else {"tower_prior": req.tower_prior.to_dict()}),
            **({"fell_samples": [int(i) for i in np.flatnonzero(self._fell)]} if req.report_outcomes else {}),
            "blocks": [
                {"name": b.name, "p_fell": float(self._block_fell[:, i].mean())} for i, b in enumerate(req.tower.blocks)
            ],
            "mean_sim_time_s": _mean_simulated(self._sim_time),
        }


def _mean_simulated(sim_time: np.ndarray) -> float:
    """Mean simulated time over the rollouts that were simulated (certified ones carry NaN; 0 if none)."""
    simulated = sim_time[~np.isnan(sim_time)]
    return float(simulated.mean()) if simulated.size else 0.0
