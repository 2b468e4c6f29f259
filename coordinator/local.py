"""Run a plan in this process on one backend: the reference the farm must match.

Used by tests (the farm's answer must equal this one for the same seed) and by
the benchmarks (the in-process engine loop the farm's overhead is measured
against). Not a role: the roles talk over Zenoh.
"""

from __future__ import annotations

import collections
from typing import Any

from stackcause.physics import PhysicsBackend

from .plans import QueryPlan, Step


def run_plan(plan: QueryPlan, backend: PhysicsBackend) -> dict[str, Any]:
    queue: collections.deque = collections.deque()
    cancelled: set[int] = set()

    def take(step: Step) -> dict[str, Any] | None:
        queue.extend((job, None) for job in step.jobs)
        queue.extend(step.settled)
        cancelled.update(step.cancel)
        return step.answer

    answer = take(plan.start())
    while answer is None:
        if not queue:
            raise RuntimeError(f"{plan.kind} plan stalled with no jobs and no answer")
        job, known = queue.popleft()
        if job.key in cancelled:
            continue
        if known is not None:
            outcomes = known
        elif job.parameters is not None:
            outcomes = backend.simulate(job.scene, job.poses, job.settings, job.parameters)
        else:
            outcomes = backend.simulate(job.scene, job.poses, job.settings)
        answer = take(plan.on_result(job, outcomes))
    answer = dict(answer)
    answer.setdefault("backend", backend.name)
    return answer
