"""The API's query names: how each is validated, what it may cost, and how it becomes a plan.

Validation (``PARSERS``) and plan building (``BUILDERS``) are separate steps: the
coordinator validates a request and estimates its cost (coordinator/admission.py)
before admitting it, and builds the plan only once it is admitted.
"""

from __future__ import annotations

from typing import Any, Callable

from stackcause.conditioning import ConditionedTower
from stackcause.physics import RolloutOutcomes

from .certify import CertifyingPlan
from .plans import QueryPlan, RolloutJob, StabilityPlan, Step
from .requests import Limits, parse_stability


class ReportsConditioning:
    """A plan whose answer also says what observation conditioning changed in the request's tower
    (``answer["conditioning"]``, :meth:`ConditionedTower.summary`, present when anything changed);
    otherwise the plan itself."""

    def __init__(self, plan: QueryPlan, observation: ConditionedTower | None):
        self.plan = plan
        self.kind = plan.kind
        self.backend = plan.backend
        self._summary = observation.summary() if observation is not None and observation.changed else None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.plan, name)

    def _with_report(self, step: Step) -> Step:
        if step.answer is not None and self._summary is not None:
            step.answer["conditioning"] = self._summary
        return step

    def start(self) -> Step:
        return self._with_report(self.plan.start())

    def on_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> Step:
        return self._with_report(self.plan.on_result(job, outcomes))


def _parse_placement(request: Any, limits: Limits) -> Any:
    from .placement import parse_placement

    return parse_placement(request, limits)


def _parse_explain(request: Any, limits: Limits) -> Any:
    from .explain import parse_explain

    return parse_explain(request, limits)


def _parse_sequence(request: Any, limits: Limits) -> Any:
    from .sequence import parse_sequence

    return parse_sequence(request, limits)


def _certified(plan: QueryPlan, physics_only: bool) -> QueryPlan:
    """Outcomes the oracle settles are certified, not simulated, unless the request asks for physics only."""
    return plan if physics_only else CertifyingPlan(plan)


def _build_stability(parsed: Any, job_rollouts: int) -> QueryPlan:
    plan = _certified(StabilityPlan(parsed, job_rollouts=job_rollouts), parsed.physics_only)
    return ReportsConditioning(plan, parsed.observation)


def _build_placement(parsed: Any, job_rollouts: int) -> QueryPlan:
    from .placement import make_placement_plan

    plan = _certified(make_placement_plan(parsed, job_rollouts=job_rollouts), parsed.physics_only)
    return ReportsConditioning(plan, parsed.observation)


def _build_explain(parsed: Any, job_rollouts: int) -> QueryPlan:
    from .explain import ExplainPlan

    plan = _certified(ExplainPlan(parsed, job_rollouts=job_rollouts), getattr(parsed, "physics_only", False))
    return ReportsConditioning(plan, parsed.episode.observation)


def _build_sequence(parsed: Any, job_rollouts: int) -> QueryPlan:
    from .sequence import make_sequence_plan

    # the search's own jobs record final poses and are never certified; the evidence's may be
    plan = _certified(make_sequence_plan(parsed, job_rollouts=job_rollouts), parsed.physics_only)
    return ReportsConditioning(plan, parsed.observation)


PARSERS: dict[str, Callable[[Any, Limits], Any]] = {
    "stability": parse_stability,
    "placement": _parse_placement,
    "explain": _parse_explain,
    "sequence": _parse_sequence,
}

BUILDERS: dict[str, Callable[[Any, int], QueryPlan]] = {
    "stability": _build_stability,
    "placement": _build_placement,
    "explain": _build_explain,
    "sequence": _build_sequence,
}


def _planner(name: str) -> Callable[[Any, Limits, int], QueryPlan]:
    def plan(request: Any, limits: Limits, job_rollouts: int) -> QueryPlan:
        return BUILDERS[name](PARSERS[name](request, limits), job_rollouts)

    plan.__name__ = f"{name}_plan"
    return plan


PLANNERS: dict[str, Callable[[Any, Limits, int], QueryPlan]] = {name: _planner(name) for name in PARSERS}
"""Request dict -> plan in one call (validation and building), for tests and in-process use."""
