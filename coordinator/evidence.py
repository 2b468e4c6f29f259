"""Conditioning the belief on what the robot sees: the observed tower is standing.

The belief p(S0 | z0) of :func:`stackcause.noise.sample_true_states` spreads the
hidden tower around the observation. Near a tower's static limit many of those
samples cannot be standing at all, yet the robot that asks where to place the
next block is looking at a tower that stands. The posterior it should reason
with is

    p(S0 | z0, Y0 = stands)  ~  p(S0 | z0) * P(S0 stands under do(A = NULL)),

and since the mechanism is deterministic per sample, rejection is exact: roll
every sample out with no action and keep the ones that stand.

:class:`StandingEvidence` is that rejection as a pure state machine: it draws
sample indices 0, 1, 2, ... in rounds, rolls each out once, and ends with the
first ``wanted`` standing indices (in index order), or with all standing ones
below ``max_draws`` if there are fewer. Round sizes depend only on outcomes, and
the accepted set is "the first ``wanted`` standing indices", so it is the same
for any round sizes, worker count or arrival order; the round sizes themselves
depend only on outcomes, so even the number of draws is reproducible.

:class:`GivenStanding` runs that first and then a query plan built on the
accepted indices (the placement plan takes them as its sample indices), re-keying
the inner plan's jobs so both phases share one key space.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import numpy as np

from stackcause.noise import PlanarNoise, sample_true_states
from stackcause.physics import RolloutOutcomes, SimSettings
from stackcause.tower import Tower

from .plans import DEFAULT_JOB_ROLLOUTS, QueryPlan, RolloutJob, Step

MAX_DRAWS_FACTOR = 20  # at most this many belief samples per accepted sample wanted
ROUND_MARGIN = 1.25
MIN_ROUND_FRACTION = 0.25  # a later round draws at least this fraction of the samples wanted  # a round asks for this much more than the observed acceptance rate says it needs
INNER_KEY_OFFSET = 1 << 40  # the inner plan's job keys, moved past the evidence's


class StandingEvidence:
    """Which belief samples S0 ~ p(S0 | z0) stand under do(A = NULL): rejection in rounds (pure)."""

    def __init__(self, tower: Tower, sensor_noise: PlanarNoise, seed: int, settings: SimSettings, wanted: int,
                 job_rollouts: int = DEFAULT_JOB_ROLLOUTS, max_draws: int | None = None):
        if wanted < 1:
            raise ValueError("wanted must be at least 1")
        self.tower = tower
        self.sensor_noise = sensor_noise
        self.seed = seed
        self.settings = dataclasses.replace(settings, record_final_poses=False)
        self.wanted = wanted
        self.job_rollouts = max(1, int(job_rollouts))
        self.max_draws = max(wanted, int(max_draws if max_draws is not None else MAX_DRAWS_FACTOR * wanted))
        # Without sensor noise every sample is the observed tower itself: one rollout decides them all.
        self.constant = sensor_noise.is_zero
        self.drawn = 0  # indices [0, drawn) are in jobs or known
        self._stood = np.zeros(0, dtype=np.int8)  # per drawn index: 1 stood, 0 fell, -1 not back yet
        self._pending: dict[int, tuple[int, int]] = {}
        self._next_key = 0
        self.done = False

    # -- the protocol (the inner keys of a plan) ------------------------------------------

    def start(self) -> list[RolloutJob]:
        return self._round(1 if self.constant else min(self.max_draws, math.ceil(self.wanted * ROUND_MARGIN)))

    def on_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> list[RolloutJob]:
        """Record a job's outcomes; returns the next round's jobs (empty while a round is out, or when done)."""
        span = self._pending.pop(job.key, None)
        if span is None:
            return []  # a duplicate
        lo, hi = span
        self._stood[lo:hi] = np.where(np.asarray(outcomes.fell, dtype=bool), 0, 1)
        if self._pending:
            return []
        stood = int(self._stood.sum())
        if self.constant or stood >= self.wanted or self.drawn >= self.max_draws:
            self.done = True
            return []
        need = self.wanted - stood
        rate = max(stood, 1) / self.drawn
        # Round sizes depend on outcomes only (not on job size), so the draw count is part of the answer.
        smallest = math.ceil(self.wanted * MIN_ROUND_FRACTION)
        return self._round(min(self.max_draws - self.drawn, max(smallest, math.ceil(need / rate * ROUND_MARGIN))))

    def _round(self, count: int) -> list[RolloutJob]:
        lo_all, hi_all = self.drawn, self.drawn + count
        self._stood = np.concatenate([self._stood, np.full(count, -1, dtype=np.int8)])
        jobs = []
        for lo in range(lo_all, hi_all, self.job_rollouts):
            hi = min(hi_all, lo + self.job_rollouts)
            idx = np.arange(lo, hi)
            poses = sample_true_states(self.tower.poses, self.tower.sizes, self.sensor_noise, self.seed, idx)
            key = self._next_key
            self._next_key += 1
            self._pending[key] = (lo, hi)
            jobs.append(RolloutJob(key, self.tower.scene, poses, self.settings, tag=("evidence", lo, hi)))
        self.drawn = hi_all
        return jobs

    # -- results -------------------------------------------------------------------------

    @property
    def accepted(self) -> np.ndarray:
        """The first ``wanted`` standing sample indices, in index order (fewer if fewer stood)."""
        assert self.done, "the evidence is not complete"
        if self.constant:
            return np.arange(self.wanted) if self._stood[0] == 1 else np.zeros(0, dtype=np.int64)
        return np.flatnonzero(self._stood == 1)[: self.wanted]

    def progress(self) -> tuple[int, int]:
        out = sum(hi - lo for lo, hi in self._pending.values())
        return self.drawn - out, self.drawn

    def summary(self) -> dict[str, Any]:
        """What the conditioning saw: draws, how many stood, the acceptance rate (P(observed tower stands))."""
        known = self._stood[self._stood >= 0]
        stood = int(known.sum())
        return {
            "draws": int(known.size),
            "stood": stood,
            "p_tower_stands": stood / known.size if known.size else float("nan"),
            "samples": int(self.wanted if self.constant and stood else min(stood, self.wanted)),
            "max_draws": self.max_draws,
        }


class GivenStanding:
    """A query plan conditioned on the observed tower standing: evidence first, then the inner plan.

    ``build(accepted)`` makes the inner plan from the accepted sample indices, or
    from ``None`` when no sample stood (the inner plan then runs on the plain
    belief and the answer says so in ``given_standing``).
    """

    def __init__(self, evidence: StandingEvidence, build: Callable[[np.ndarray | None], QueryPlan], kind: str,
                 backend: str | None):
        self.kind = kind
        self.backend = backend
        self.evidence = evidence
        self._build = build
        self.inner: QueryPlan | None = None

    def start(self) -> Step:
        return Step(jobs=self.evidence.start())

    def on_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> Step:
        if job.key >= INNER_KEY_OFFSET:
            assert self.inner is not None
            return self._outer(self.inner.on_result(dataclasses.replace(job, key=job.key - INNER_KEY_OFFSET), outcomes))
        if self.inner is not None:
            return Step()  # an evidence duplicate after the evidence was complete
        more = self.evidence.on_result(job, outcomes)
        if more or not self.evidence.done:
            return Step(jobs=more)
        accepted = self.evidence.accepted
        self.inner = self._build(accepted if accepted.size else None)
        return self._outer(self.inner.start())

    def _outer(self, step: Step) -> Step:
        jobs = [dataclasses.replace(j, key=j.key + INNER_KEY_OFFSET) for j in step.jobs]
        cancel = [k + INNER_KEY_OFFSET for k in step.cancel]
        answer = step.answer
        if answer is not None:
            answer = dict(answer)
            summary = self.evidence.summary()
            summary["applied"] = summary["stood"] > 0
            answer["given_standing"] = summary
            answer["rollouts_simulated"] = answer.get("rollouts_simulated", answer.get("rollouts", 0)) + summary["draws"]
            if not summary["applied"]:
                note = (f"the observed tower stood in none of {summary['draws']} belief samples, so the answer is not "
                        "conditioned on its standing (the model and the world disagree, or the noise is too large)")
                answer["note"] = f"{answer['note']}; {note}" if answer.get("note") else note
            elif summary["samples"] < self.evidence.wanted:
                note = (f"only {summary['stood']} of {summary['draws']} belief samples stood, so candidates were "
                        f"sampled {summary['samples']} times, not {self.evidence.wanted}")
                answer["note"] = f"{answer['note']}; {note}" if answer.get("note") else note
        return Step(jobs=jobs, cancel=cancel, answer=answer)

    def progress(self) -> tuple[int, int]:
        done, planned = self.evidence.progress()
        if self.inner is not None and hasattr(self.inner, "progress"):
            d, p = self.inner.progress()
            done, planned = done + d, planned + p
        return done, planned


def conditioned_on_standing(request: Any, build: Callable[[np.ndarray | None], QueryPlan], *, kind: str,
                            wanted: int, job_rollouts: int = DEFAULT_JOB_ROLLOUTS) -> QueryPlan:
    """A query's plan conditioned on its observed tower standing unless ``request.given_standing`` is off:
    ``build(None)`` then, else the standing evidence (``wanted`` accepted samples) before ``build(accepted)``.
    ``request`` has ``tower``, ``sensor_noise``, ``seed``, ``settings``, ``given_standing`` and ``backend``."""
    if not request.given_standing:
        return build(None)
    evidence = StandingEvidence(request.tower, request.sensor_noise, request.seed, request.settings,
                                wanted=wanted, job_rollouts=job_rollouts)
    return GivenStanding(evidence, build, kind=kind, backend=request.backend)
