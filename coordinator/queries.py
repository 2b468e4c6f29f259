"""The API's query names and how each becomes a plan."""

from __future__ import annotations

from typing import Any, Callable

from stackcause.conditioning import ConditionedTower
from stackcause.physics import RolloutOutcomes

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


def stability_plan(request: Any, limits: Limits, job_rollouts: int) -> QueryPlan:
    parsed = parse_stability(request, limits)
    return ReportsConditioning(StabilityPlan(parsed, job_rollouts=job_rollouts), parsed.observation)


def explain_plan(request: Any, limits: Limits, job_rollouts: int) -> QueryPlan:
    from .explain import ExplainPlan, parse_explain

    parsed = parse_explain(request, limits)
    return ReportsConditioning(ExplainPlan(parsed, job_rollouts=job_rollouts), parsed.episode.observation)


def placement_plan(request: Any, limits: Limits, job_rollouts: int) -> QueryPlan:
    from .placement import make_placement_plan, parse_placement

    parsed = parse_placement(request, limits)
    return ReportsConditioning(make_placement_plan(parsed, job_rollouts=job_rollouts), parsed.observation)


PLANNERS: dict[str, Callable[[Any, Limits, int], QueryPlan]] = {
    "stability": stability_plan,
    "placement": placement_plan,
    "explain": explain_plan,
}
