"""Certified outcomes: rollouts whose verdict the static-equilibrium oracle settles are not simulated.

Every rollout a plan asks for starts from a state at rest (a sampled tower settled on its supports,
a block released resting on a face). From such a state an engine at its defaults calls a tower the way
the oracle does wherever the oracle's margin is clear of zero: on the calibration suites of
``bench/fidelity.py`` neither engine disagreed with it on any tower more than 1% of the critical width
from the limit (docs/engines-*.md). So a rollout whose state is a column or a tree
(:func:`stackcause.equilibrium.tree_margins_batch`, closed form, numpy) with a relative margin beyond
:data:`CERTIFY_BOUND` (5%, five times that) either way is *certified*: stood, or fell, without a
rollout. Everything else (states near the limit, bridges, blocks side by side, anything the closed
form does not judge) is simulated as before.

:class:`CertifyingPlan` wraps any plan: it takes the plan's jobs, certifies what it can, sends only the
rest (as smaller jobs under its own keys) and hands the plan each job's outcomes complete, certified and
simulated rows together, as if it had all been simulated. A job certified whole goes back to the
runner as settled (``Step.settled``) and comes in again like a result, so certification never runs the
plan on by itself and one step's work stays bounded. The plan cannot tell the difference and its
answer depends on outcomes only, so determinism and batch-split independence are untouched. A
certified row: ``fell`` as decided; ``block_fell`` the blocks the centre-of-mass rule says fall first (those
carried by the highest failing interface); displacement and tilt 0, simulated time NaN (none was simulated).
Which blocks a collapse takes with it is not a static question (a falling top knocks blocks off below it),
so a plan that reports per-block fall probabilities (``reports_blocks_fell``: stability) has only its
stands certified and its falls simulated. Jobs that record final poses (``record_final_poses``) are
not certified. The answer says how many outcomes were simulated and how many
certified (``answer["certification"]``); ``physics_only`` in a request turns it off.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from stackcause.equilibrium import tree_margins_batch
from stackcause.physics import RolloutOutcomes

from .plans import QueryPlan, RolloutJob, Step

CERTIFY_BOUND = 0.05
"""Certified only beyond this relative margin (|margin| / the interface's narrower width), either way."""


def certify(job: RolloutJob, bound: float = CERTIFY_BOUND, falls: bool = True) -> tuple[np.ndarray, RolloutOutcomes]:
    """Per rollout of ``job``: 1 certified stood, 0 certified fell, -1 to be simulated; and the certified
    rows' outcomes (rows marked -1 are placeholders). With ``falls`` false only stands are certified
    (for plans that report which blocks fell)."""
    if job.parameters is not None:  # the oracle judges the scene's masses and centres, not a rollout's own
        return np.full(job.rollouts, -1, dtype=np.int8), RolloutOutcomes.empty(job.rollouts, job.scene.n_blocks)
    bodies = job.scene.bodies
    sizes = np.array([b.size_m for b in bodies], dtype=float)
    masses = np.array([b.mass_kg for b in bodies], dtype=float)
    m = tree_margins_batch(sizes, masses, job.poses)
    verdict = np.full(job.rollouts, -1, dtype=np.int8)
    verdict[m.tree & (m.relative >= bound)] = 1
    if falls:
        verdict[m.tree & (m.relative <= -bound)] = 0
    out = RolloutOutcomes.empty(job.rollouts, job.scene.n_blocks)
    out.fell[:] = verdict == 0
    out.block_fell[:] = m.failing & (verdict == 0)[:, None]
    out.sim_time_s[:] = np.nan  # no time was simulated
    return verdict, out


def certify_jobs(jobs: list[RolloutJob], bound: float = CERTIFY_BOUND,
                 falls: bool = True) -> list[tuple[np.ndarray, RolloutOutcomes]]:
    """:func:`certify` of each of ``jobs``, the jobs of one scene judged in one oracle call (a step's jobs usually
    share their scene: one call instead of one per job). The oracle judges each state on its own, so the verdicts
    are those of job by job. Jobs that record final poses are not certified."""
    out: list[tuple[np.ndarray, RolloutOutcomes] | None] = [None] * len(jobs)
    groups: dict[Any, list[int]] = {}
    for i, job in enumerate(jobs):
        if job.settings.record_final_poses:  # final poses cannot be certified
            out[i] = (np.full(job.rollouts, -1, dtype=np.int8),
                      RolloutOutcomes.empty(job.rollouts, job.scene.n_blocks, with_poses=True))
        elif job.parameters is not None:
            out[i] = certify(job, bound, falls)
        else:
            groups.setdefault(job.scene, []).append(i)
    for members in groups.values():
        if len(members) == 1:
            out[members[0]] = certify(jobs[members[0]], bound, falls)
            continue
        first = jobs[members[0]]
        whole = dataclasses.replace(first, poses=np.concatenate([jobs[i].poses for i in members]))
        verdict, certified = certify(whole, bound, falls)
        lo = 0
        for i in members:
            hi = lo + jobs[i].rollouts
            out[i] = (verdict[lo:hi], _rows(certified, lo, hi))
            lo = hi
    return out  # type: ignore[return-value]


def _rows(outcomes: RolloutOutcomes, lo: int, hi: int) -> RolloutOutcomes:
    return RolloutOutcomes(fell=outcomes.fell[lo:hi].copy(), block_fell=outcomes.block_fell[lo:hi].copy(),
                           max_displacement_m=outcomes.max_displacement_m[lo:hi].copy(),
                           max_tilt_deg=outcomes.max_tilt_deg[lo:hi].copy(), sim_time_s=outcomes.sim_time_s[lo:hi].copy())


@dataclasses.dataclass
class _Split:
    job: RolloutJob  # the plan's job
    rows: np.ndarray  # its rows that are simulated (in the sub-job, in this order)
    certified: RolloutOutcomes  # its outcomes with the certified rows filled in


class CertifyingPlan:
    """A plan whose jobs are certified where the oracle decides (module docstring); otherwise the plan."""

    def __init__(self, plan: QueryPlan, bound: float = CERTIFY_BOUND):
        self.plan = plan
        self.kind = plan.kind
        self.backend = plan.backend
        self.bound = bound
        self.falls = not getattr(plan, "reports_blocks_fell", False)
        self._splits: dict[int, _Split] = {}  # sub-job key -> the plan's job it serves
        self._sub_of: dict[int, int] = {}  # the plan's job key -> its sub-job key
        self._next_key = 0
        self.simulated = 0
        self.certified = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.plan, name)

    def start(self) -> Step:
        return self._filter(self.plan.start())

    def on_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> Step:
        split = self._splits.pop(job.key, None)
        if split is None:
            return Step()  # a duplicate, or a job cancelled after it ran
        self._sub_of.pop(split.job.key, None)
        merged = split.certified if split.rows.size == 0 else _merge(split.certified, split.rows, outcomes)
        return self._filter(self.plan.on_result(split.job, merged))

    def progress(self) -> tuple[int, int]:
        inner = getattr(self.plan, "progress", None)
        return inner() if inner is not None else (0, 0)

    def _filter(self, step: Step) -> Step:
        """The plan's step with its jobs split: certified rows settled, the rest sent as sub-jobs.

        A job certified whole comes back as ``Step.settled`` (the runner feeds it to
        :meth:`on_result` in turn with the simulated results), so one call certifies one step's jobs
        and never runs the plan on by itself."""
        out = Step(cancel=[self._sub_of.pop(k) for k in step.cancel if k in self._sub_of], answer=step.answer)
        for k in out.cancel:
            self._splits.pop(k, None)
        if step.answer is not None:
            out.answer = dict(step.answer)
            out.answer["certification"] = self.summary()
            out.answer["rollouts_simulated"] = self.simulated  # outcomes that were simulated, not certified
            out.answer["rollouts_certified"] = self.certified
            return out
        for job, (verdict, certified) in zip(step.jobs, certify_jobs(step.jobs, self.bound, self.falls)):
            rows = np.flatnonzero(verdict < 0)
            self.certified += job.rollouts - rows.size
            self.simulated += rows.size
            key = self._next_key
            self._next_key += 1
            self._splits[key] = _Split(job, rows, certified)
            self._sub_of[job.key] = key
            if rows.size == 0:
                out.settled.append((dataclasses.replace(job, key=key), certified))
            else:
                out.jobs.append(dataclasses.replace(job, key=key, poses=job.poses[rows]))
        return out

    def summary(self) -> dict[str, Any]:
        total = self.simulated + self.certified
        return {"simulated": self.simulated, "certified": self.certified, "bound": self.bound,
                "outcomes": "stood and fell" if self.falls else "stood only",
                "certified_fraction": self.certified / total if total else 0.0}


def _merge(certified: RolloutOutcomes, rows: np.ndarray, simulated: RolloutOutcomes) -> RolloutOutcomes:
    if rows.size == len(certified):
        return simulated  # nothing was certified
    out = RolloutOutcomes(
        fell=certified.fell.copy(), block_fell=certified.block_fell.copy(),
        max_displacement_m=certified.max_displacement_m.copy(), max_tilt_deg=certified.max_tilt_deg.copy(),
        sim_time_s=certified.sim_time_s.copy(),
    )
    out.fell[rows] = simulated.fell
    out.block_fell[rows] = simulated.block_fell
    out.max_displacement_m[rows] = simulated.max_displacement_m
    out.max_tilt_deg[rows] = simulated.max_tilt_deg
    out.sim_time_s[rows] = simulated.sim_time_s
    return out
