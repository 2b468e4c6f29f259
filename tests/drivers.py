"""Test drivers for query plans: :func:`stackcause.coordinator.local.run_plan`'s contract (jobs to simulate,
settled jobs fed back with their known outcomes, cancelled jobs dropped, per-rollout parameters passed on), with
results fed back in a random order and several jobs in flight, as a farm may deliver them."""

from __future__ import annotations

import random
from typing import Any


def run_shuffled(plan, backend, seed: int) -> dict[str, Any]:
    """Drive ``plan`` to its answer on ``backend``, feeding each result back in an order drawn from ``seed``."""
    rng = random.Random(seed)
    pending: list = []
    cancelled: set = set()

    def take(step) -> dict[str, Any] | None:
        pending.extend((job, None) for job in step.jobs)
        pending.extend(step.settled)
        cancelled.update(step.cancel)
        return step.answer

    answer = take(plan.start())
    while answer is None:
        pending[:] = [(job, known) for job, known in pending if job.key not in cancelled]
        if not pending:
            raise RuntimeError(f"{plan.kind} plan stalled with no jobs and no answer")
        job, known = pending.pop(rng.randrange(len(pending)))
        if known is None:
            extra = () if job.parameters is None else (job.parameters,)
            known = backend.simulate(job.scene, job.poses, job.settings, *extra)
        answer = take(plan.on_result(job, known))
    return {"backend": backend.name, **answer}
