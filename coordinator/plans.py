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


def sample_chunks(n_samples: int, chunk: int) -> list[np.ndarray]:
    return [np.arange(lo, min(lo + chunk, n_samples)) for lo in range(0, n_samples, chunk)]


class StabilityPlan:
    """Monte Carlo over S0 ~ p(S0 | z0) with A = NULL: one rollout per sample.

    With a physical prior (``request.physical``) each sample also draws its masses, frictions, centres of mass
    and table friction (:meth:`stackcause.noise.PhysicalPrior.draw`), sent with the job.

    Without sensor noise or physical uncertainty every sample is the observed tower itself and the engines are
    deterministic, so one rollout is the exact answer: the plan runs one, and the answer says ``deterministic`` (``ci`` is [p, p]).

    Jobs are planned ``window`` at a time (the next one as each result comes
    in), so drawing and settling the poses of a large query is spread over its
    run instead of done all at once, and only the window's poses are held.
    """

    kind = "stability"
    reports_blocks_fell = True  # per-block fall probabilities: certification settles stands only (coordinator/certify.py)

    def __init__(self, request: StabilityRequest, job_rollouts: int = DEFAULT_JOB_ROLLOUTS, window: int = 64):
        self.request = request
        self.backend = request.backend
        self.job_rollouts = max(1, int(job_rollouts))
        self.window = max(1, int(window))
        self.deterministic = (request.sensor_noise.is_zero and request.physical.is_zero
                              and request.tower_prior.is_flat)
        self.samples = 1 if self.deterministic else request.samples
        self._chunks = math.ceil(self.samples / self.job_rollouts)
        self._planned = 0  # chunks handed out so far, in order
        self._pending: set[int] = set()
        n = request.tower.n_blocks
        self._fell = np.zeros(self.samples, dtype=bool)
        self._block_fell = np.zeros((self.samples, n), dtype=bool)
        self._sim_time = np.zeros(self.samples)

    def _next_jobs(self, count: int) -> list[RolloutJob]:
        req = self.request
        tower = req.tower
        jobs = []
        while count > 0 and self._planned < self._chunks:
            key = self._planned
            lo = key * self.job_rollouts
            idx = np.arange(lo, min(lo + self.job_rollouts, self.samples))
            poses = req.tower_prior.sample(tower.poses, tower.sizes, req.sensor_noise, req.seed, idx)
            params = req.physical.draw(req.seed, idx, tower.masses, np.array([b.friction for b in tower.blocks]),
                                       tower.sizes)
            jobs.append(RolloutJob(key, tower.scene, poses, req.settings, tag=idx, parameters=params))
            self._pending.add(key)
            self._planned += 1
            count -= 1
        return jobs

    def start(self) -> Step:
        return Step(jobs=self._next_jobs(self.window))

    def on_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> Step:
        if job.key not in self._pending:
            return Step()  # a duplicate; counted once already
        self._pending.discard(job.key)
        idx = job.tag
        self._fell[idx] = outcomes.fell
        self._block_fell[idx] = outcomes.block_fell
        self._sim_time[idx] = outcomes.sim_time_s
        if self._pending or self._planned < self._chunks:
            return Step(jobs=self._next_jobs(1))
        return Step(answer=self.answer())

    def progress(self) -> tuple[int, int]:
        """Rollouts done and planned so far."""
        return self.samples - self._pending_rollouts(), self.samples

    def _pending_rollouts(self) -> int:
        unplanned = range(self._planned, self._chunks)
        return sum(min(self.job_rollouts, self.samples - k * self.job_rollouts)
                   for k in (*self._pending, *unplanned))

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
