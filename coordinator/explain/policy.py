"""The robot decides again: its own placement policy re-run on a corrected belief (docs/explain.md, point 3).

The ``sensor`` variable's contrast keeps the command relative to the perceived
support. The robot of the paper would rather have chosen again: with the belief
corrected to the truth of sample k (the true tower S0 of that sample seen
exactly, the same sensor and actuation noise priors), its threshold-centroid
placement policy (:mod:`stackcause.coordinator.placement`, with the grid,
threshold and samples per candidate given in the request) picks the command,
which is then executed on the true tower with sample k's actuation noise. That
is the ``sensor_redecided`` variable: PN = P(outcome flips) over the accepted
samples re-decided. Its sufficiency would need a placement query per prior
world too and is not estimated (PS and PNS are null).

:class:`Redecisions` runs one placement plan per re-decided sample as nested
plans, with their job keys mapped into the explain plan's key space; each is the
placement query's own plan, so the command is the one the placement query would
answer for that tower.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from stackcause import defaults
from stackcause.errors import InvalidInput
from stackcause.physics import RolloutOutcomes, SimSettings

from ..plans import RolloutJob, Step
from ..requests import Limits, int_field, float_field

POLICY_SEED_STRIDE = 1_000_003  # the robot's own draws for sample k use seed (seed * stride + k) mod 2^31


@dataclass(frozen=True)
class RedecideOptions:
    """The robot's placement policy, as configured, and how many accepted samples decide again."""

    grid: int = 3
    threshold: float = defaults.THRESHOLD
    samples_per_candidate: int = 20
    samples: int = 20  # accepted samples that decide again (the first ones in index order)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def parse_redecide(data: Any, limits: Limits) -> RedecideOptions | None:
    """``redecide``: absent/false (off), true (the defaults) or an object of :class:`RedecideOptions` fields."""
    value = data.get("redecide")
    if value is None or value is False:
        return None
    if value is True:
        return RedecideOptions()
    if not isinstance(value, dict):
        raise InvalidInput("must be true, false or an object with grid, threshold, samples_per_candidate, samples",
                           field="redecide")
    unknown = set(value) - {"grid", "threshold", "samples_per_candidate", "samples"}
    if unknown:
        raise InvalidInput(f"unknown field {sorted(unknown)[0]!r}", field=f"redecide.{sorted(unknown)[0]}")
    try:
        return RedecideOptions(
            grid=int_field(value, "grid", 3, 1, limits.max_grid, limit_name="max_grid"),
            threshold=float_field(value, "threshold", defaults.THRESHOLD, 0.0, 1.0),
            samples_per_candidate=int_field(value, "samples_per_candidate", 20, 1, limits.max_samples_per_candidate,
                                            limit_name="max_samples_per_candidate"),
            samples=int_field(value, "samples", 20, 1, 200),
        )
    except InvalidInput as exc:
        exc.field = f"redecide.{exc.field}"
        raise


class Redecisions:
    """One placement plan per re-decided sample, nested: jobs out, commands back (pure state machine)."""

    def __init__(self, model: Any, samples: np.ndarray, options: RedecideOptions, settings: SimSettings,
                 new_key: Callable[[], int]):
        from ..placement import PlacementRequest, make_placement_plan

        ep = model.ep
        self.samples = np.asarray(samples)
        self.options = options
        self._new_key = new_key
        truths = model.tower_poses(self.samples)
        self.plans = []
        for j, k in enumerate(self.samples):
            request = PlacementRequest(
                tower=ep.tower.with_poses(truths[j]), block=ep.block, grid=options.grid, threshold=options.threshold,
                samples_per_candidate=options.samples_per_candidate, strategy="centroid",
                seed=int((model.seed * POLICY_SEED_STRIDE + int(k)) % (2**31 - 1)),
                sensor_noise=ep.sensor_noise, actuation_noise=ep.actuation_noise, settings=settings)
            self.plans.append(make_placement_plan(request))
        self.answers: list[dict[str, Any] | None] = [None] * len(self.plans)
        self._route: dict[int, tuple[int, RolloutJob]] = {}  # outer key -> (plan, inner job)
        self._outer: list[dict[int, int]] = [{} for _ in self.plans]  # per plan: inner key -> outer key
        self.rollouts = 0

    def start(self) -> list[RolloutJob]:
        jobs: list[RolloutJob] = []
        for j, plan in enumerate(self.plans):
            jobs += self._take(j, plan.start())
        return jobs

    def owns(self, key: int) -> bool:
        return key in self._route

    def on_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> tuple[list[RolloutJob], list[int]]:
        """Feed a result to its plan; returns (new jobs, cancelled outer keys)."""
        j, inner = self._route.pop(job.key)
        self.rollouts += job.rollouts
        step = self.plans[j].on_result(inner, outcomes)
        cancel = [self._outer[j][k] for k in step.cancel if k in self._outer[j]]
        for key in cancel:
            self._route.pop(key, None)
        return self._take(j, step), cancel

    def _take(self, j: int, step: Step) -> list[RolloutJob]:
        assert not step.settled, "placement plans are not certified inside an explanation"
        if step.answer is not None:
            self.answers[j] = step.answer
        jobs = []
        for inner in step.jobs:
            key = self._new_key()
            self._outer[j][inner.key] = key
            self._route[key] = (j, inner)
            jobs.append(dataclasses.replace(inner, key=key))
        return jobs

    @property
    def done(self) -> bool:
        return all(a is not None for a in self.answers)

    def pending(self) -> bool:
        return bool(self._route)

    def commands(self) -> np.ndarray:
        """(N, 3): the command each re-decided sample's policy chose (world x, y, yaw)."""
        assert self.done
        return np.array([[a["chosen"]["x"], a["chosen"]["y"], a["chosen"]["yaw"]] for a in self.answers])

    def summary(self, command: np.ndarray) -> dict[str, Any]:
        cmds = self.commands()
        change = np.hypot(cmds[:, 0] - command[0], cmds[:, 1] - command[1])
        cleared = sum(1 for a in self.answers if a and not a.get("reason"))
        return {"samples": int(len(self.samples)), "policy": {"strategy": "centroid", **self.options.to_dict()},
                "rollouts": int(self.rollouts), "cleared": cleared,
                "command_change_m": {"median": float(np.median(change)), "max": float(np.max(change))}}
