"""The API's query names and how each becomes a plan."""

from __future__ import annotations

from typing import Any, Callable

from .plans import QueryPlan, StabilityPlan
from .requests import Limits, parse_stability


def stability_plan(request: Any, limits: Limits, job_rollouts: int) -> QueryPlan:
    return StabilityPlan(parse_stability(request, limits), job_rollouts=job_rollouts)


def explain_plan(request: Any, limits: Limits, job_rollouts: int) -> QueryPlan:
    from .explain import ExplainPlan, parse_explain

    return ExplainPlan(parse_explain(request, limits), job_rollouts=job_rollouts)


def placement_plan(request: Any, limits: Limits, job_rollouts: int) -> QueryPlan:
    from .placement import make_placement_plan, parse_placement

    return make_placement_plan(parse_placement(request, limits), job_rollouts=job_rollouts)


PLANNERS: dict[str, Callable[[Any, Limits, int], QueryPlan]] = {
    "stability": stability_plan,
    "placement": placement_plan,
    "explain": explain_plan,
}
