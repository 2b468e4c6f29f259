"""The explain request: fields, defaults and limits (docs/explain.md, "The request around it")."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from stackcause.errors import InvalidInput
from stackcause.physics import SimSettings

from ..episodes import Episode, parse_episode
from .model import physical_prior
from ..requests import MAX_SEED, Limits, backend_field, bool_field, check_fields, float_field, int_field, settings_field
from .model import variable_names
from .policy import RedecideOptions, parse_redecide

PRIOR_BASE = 2**37
"""Sample indices of the prior (contrast) worlds start here, disjoint from the episode's."""

_REQUEST_FIELDS = {
    "v", "episode", "samples", "contrast_samples", "seed", "backend", "settings", "variables",
    "flip_samples", "flip_rounds", "flip_top", "grid", "grid_samples", "success_threshold", "given_standing",
    "min_accepted", "max_samples", "redecide", "physics_only",
}
ROUND_MARGIN = 1.25  # a further abduction round asks for this much more than the acceptance rate says
MAX_SAMPLES_FACTOR = 10  # default max_samples: this many times samples (within the configured limit)


@dataclass(frozen=True)
class ExplainRequest:
    episode: Episode
    samples: int = 1000
    contrast_samples: int = 1000
    seed: int = 0
    backend: str | None = None
    settings: SimSettings = field(default_factory=SimSettings)
    variables: tuple[str, ...] | None = None
    flip_samples: int = 16
    flip_rounds: int = 5
    flip_top: int = 2
    grid: int = 5
    grid_samples: int = 100
    success_threshold: float = 0.95
    given_standing: bool = True  # every world's true tower stood before the placement (the robot saw it standing)
    min_accepted: int | None = None  # draw further abduction rounds until this many samples are consistent
    max_samples: int | None = None  # ... or this many were drawn in all
    redecide: RedecideOptions | None = None  # the robot decides again on the corrected belief (policy.py)
    physics_only: bool = False  # simulate every outcome, certify none (coordinator/certify.py)


def parse_explain(data: Any, limits: Limits) -> ExplainRequest:
    data = check_fields(data, _REQUEST_FIELDS, {"episode"})
    episode = parse_episode(data["episode"], limits)
    samples = int_field(data, "samples", 1000, 1, limits.max_explain_samples, limit_name="max_explain_samples")
    variables = data.get("variables")
    redecide = parse_redecide(data, limits)
    if redecide is not None and not physical_prior(episode).is_zero:
        raise InvalidInput("the robot deciding again (redecide) runs placement queries, which do not take physical "
                           "uncertainty yet; leave out redecide or the tower's 'uncertainty' / 'table'",
                           field="redecide")
    if variables is not None:
        known = variable_names(episode) + (["sensor_redecided"] if redecide else [])
        if not isinstance(variables, list) or not variables or not all(isinstance(v, str) for v in variables):
            raise InvalidInput("must be a non-empty list of variable names", field="variables")
        for k, v in enumerate(variables):
            if v not in known:
                raise InvalidInput(f"unknown explanation variable {v!r} (known: {', '.join(known)})", field=f"variables[{k}]")
        variables = tuple(dict.fromkeys(variables))
    given_standing = data.get("given_standing", True)
    if not isinstance(given_standing, bool):
        raise InvalidInput("must be a boolean", field="given_standing")
    min_accepted = None
    max_samples = samples
    if data.get("min_accepted") is not None:
        min_accepted = int_field(data, "min_accepted", 1, 1, limits.max_explain_samples,
                                 limit_name="max_explain_samples")
        max_samples = int_field(data, "max_samples", min(limits.max_explain_samples, MAX_SAMPLES_FACTOR * samples),
                                samples, limits.max_explain_samples, limit_name="max_explain_samples")
    elif data.get("max_samples") is not None:
        raise InvalidInput("max_samples bounds the rounds min_accepted asks for; give min_accepted too",
                           field="max_samples")
    return ExplainRequest(
        episode=episode,
        samples=samples,
        contrast_samples=int_field(data, "contrast_samples", samples, 1, limits.max_explain_samples,
                                   limit_name="max_explain_samples"),
        seed=int_field(data, "seed", 0, 0, MAX_SEED),
        backend=backend_field(data),
        settings=settings_field(data),
        variables=variables,
        flip_samples=int_field(data, "flip_samples", 16, 0, 200),
        flip_rounds=int_field(data, "flip_rounds", 5, 1, 12),
        flip_top=int_field(data, "flip_top", 2, 0, 8),
        grid=int_field(data, "grid", 5, 0, 9),
        grid_samples=int_field(data, "grid_samples", min(samples, 100), 1, limits.max_samples_per_candidate,
                               limit_name="max_samples_per_candidate"),
        success_threshold=float_field(data, "success_threshold", 0.95, 0.5, 1.0),
        given_standing=given_standing,
        min_accepted=min_accepted,
        max_samples=max_samples,
        redecide=redecide,
        physics_only=bool_field(data, "physics_only", False),
    )

