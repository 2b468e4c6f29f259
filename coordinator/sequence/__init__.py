"""The sequence query: which block next and where, with look-ahead over the whole sequence (docs/sequence.md).

``model`` (the request, candidate poses, the worlds of a step), ``plan`` (the anytime beam search as a pure
state machine), ``presentation`` (the answer and its text)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..evidence import GivenStanding, conditioned_on_standing
from ..plans import DEFAULT_JOB_ROLLOUTS
from .model import SequenceRequest, parse_sequence
from .plan import SequencePlan
from .presentation import format_sequence, sequence_answer

__all__ = ["SequencePlan", "SequenceRequest", "format_sequence", "make_sequence_plan", "parse_sequence",
           "request_stop", "sequence_answer", "sequence_cost"]


def make_sequence_plan(request: SequenceRequest, job_rollouts: int = DEFAULT_JOB_ROLLOUTS) -> Any:
    """The sequence query's plan: conditioned on the observed tower standing unless the request says not.
    A time limit counts from now (the evidence's rollouts included)."""
    started = time.monotonic()

    def build(accepted: np.ndarray | None) -> SequencePlan:
        return SequencePlan(request, job_rollouts=job_rollouts, state_indices=accepted, started_at=started)

    return conditioned_on_standing(request, build, kind=SequencePlan.kind, wanted=request.samples,
                                   job_rollouts=job_rollouts)


def sequence_cost(req: SequenceRequest) -> Any:
    """Cost bounds (coordinator/admission.py): the budget bounds the search; the evidence draws come on top."""
    from ..admission import EVIDENCE_DRAWS_FACTOR, POSE_BYTES, _cost

    bodies = req.tower.n_blocks + len(req.blocks)
    parts = [(req.budget, bodies)]
    if req.given_standing:
        parts.append((1 if req.sensor_noise.is_zero else EVIDENCE_DRAWS_FACTOR * req.samples, req.tower.n_blocks))
    tables = req.budget * bodies * POSE_BYTES * 2  # every simulated outcome's final poses, and consolidated parents
    return _cost(parts, req.settings, tables, "budget")


def search_of(plan: Any) -> SequencePlan | None:
    """The :class:`SequencePlan` inside a built plan (through the conditioning, certifying and evidence
    wrappers), or None while the evidence is still being gathered."""
    seen = 0
    while not isinstance(plan, SequencePlan) and plan is not None and seen < 8:
        plan = getattr(plan, "inner", None) if isinstance(plan, GivenStanding) else getattr(plan, "plan", None)
        seen += 1
    return plan if isinstance(plan, SequencePlan) else None


def request_stop(plan: Any, reason: str = "cancelled") -> bool:
    """Ask a built query plan to stop and answer with its best plan so far (the coordinator's cancel hook,
    coordinator/service.py). True if it is a sequence search that will; False for any other plan, or a sequence
    query still gathering its standing evidence (no search yet), which are cancelled as before."""
    search = search_of(plan)
    return search is not None and search.request_stop(reason)


def run_anytime(plan: Any, backend: Any, should_stop: Any = None) -> dict[str, Any]:
    """Run a sequence plan in this process (as :func:`coordinator.local.run_plan`), but stop when
    ``should_stop(outcomes_known)`` (the search's simulated and certified outcomes) says so and return the best plan found so far (``search.stopped``).

    Stopping at a wave boundary is deterministic in the rollouts done; stopping on wall time is not."""
    import collections

    queue: collections.deque = collections.deque()
    done = 0

    def take(step: Any) -> dict[str, Any] | None:
        queue.extend((job, None) for job in step.jobs)
        queue.extend(step.settled)
        return step.answer

    answer = take(plan.start())
    while answer is None:
        search = search_of(plan)
        if should_stop is not None and search is not None and search.best_partial is not None and should_stop(
                search.simulated):
            answer = search.best_so_far()
            break
        job, known = queue.popleft()
        outcomes = known if known is not None else backend.simulate(job.scene, job.poses, job.settings)
        done += len(outcomes)
        answer = take(plan.on_result(job, outcomes))
    answer = dict(answer)
    answer.setdefault("backend", backend.name)
    return answer
