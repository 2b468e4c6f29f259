"""The sequence query: which block next and where, with look-ahead over the whole sequence (docs/sequence.md).

``model`` (the request, candidate poses, the worlds of a step), ``plan`` (the anytime beam search as a pure
state machine), ``presentation`` (the answer and its text)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..evidence import GivenStanding, StandingEvidence
from ..plans import DEFAULT_JOB_ROLLOUTS
from .model import SequenceRequest, parse_sequence
from .plan import SequencePlan
from .presentation import format_sequence, sequence_answer

__all__ = ["SequencePlan", "SequenceRequest", "format_sequence", "make_sequence_plan", "parse_sequence",
           "sequence_answer", "sequence_cost"]


def make_sequence_plan(request: SequenceRequest, job_rollouts: int = DEFAULT_JOB_ROLLOUTS) -> Any:
    """The sequence query's plan: conditioned on the observed tower standing unless the request says not."""
    if not request.given_standing:
        return SequencePlan(request, job_rollouts=job_rollouts)
    evidence = StandingEvidence(request.tower, request.sensor_noise, request.seed, request.settings,
                                wanted=request.samples, job_rollouts=job_rollouts)

    def build(accepted: np.ndarray | None) -> SequencePlan:
        return SequencePlan(request, job_rollouts=job_rollouts, state_indices=accepted)

    return GivenStanding(evidence, build, kind=SequencePlan.kind, backend=request.backend)


def sequence_cost(req: SequenceRequest) -> Any:
    """Cost bounds (coordinator/admission.py): the budget bounds the search; the evidence draws come on top."""
    from ..admission import EVIDENCE_DRAWS_FACTOR, POSE_BYTES, _cost

    bodies = req.tower.n_blocks + len(req.blocks)
    parts = [(req.budget, bodies)]
    if req.given_standing:
        parts.append((1 if req.sensor_noise.is_zero else EVIDENCE_DRAWS_FACTOR * req.samples, req.tower.n_blocks))
    tables = req.budget * bodies * POSE_BYTES * 2  # every simulated outcome's final poses, and consolidated parents
    return _cost(parts, req.settings, tables, "budget")
