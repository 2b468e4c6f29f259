"""What a query will cost, estimated from its validated request before anything runs (pure).

The estimate is an upper bound, computed from the request's fields alone, so a
query is refused (``limit_exceeded``) or admitted before a single pose is drawn:

- ``rollouts``: the most rollouts its plan can ask for (adaptive plans usually
  need far fewer: a placement's exhaustive grid, every abduction round an
  explanation may draw).
- ``body_seconds``: simulated seconds times bodies, summed over those rollouts,
  at each rollout's longest possible run (``horizon_s + fall_grace_s``; early
  termination usually ends one in a tenth of that). A physics step costs
  roughly in proportion to the bodies it moves, so this is the unit the
  per-query cap and the fair share are counted in.
- ``memory_bytes``: the poses of every rollout (as if all were planned at once,
  which an exhaustive placement does), their outcomes, and the plan's own
  per-sample tables.

The caps live in :class:`~stackcause.coordinator.requests.Limits`
(``max_query_rollouts``, ``max_query_body_seconds``, ``max_query_memory_mb``);
the refusal names the request field that drives the cost and every figure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from stackcause.errors import LimitExceeded
from stackcause.physics import POSE_WIDTH, SimSettings

from .requests import Limits

POSE_BYTES = POSE_WIDTH * 8
OUTCOME_BYTES = 5 * 8  # fell, displacement, tilt, time (+ padding), per rollout
EVIDENCE_DRAWS_FACTOR = 20  # coordinator/evidence.py MAX_DRAWS_FACTOR: belief draws per accepted sample, at most


@dataclass(frozen=True)
class QueryCost:
    """Upper bounds of one query's work (see the module docstring)."""

    rollouts: int
    body_seconds: float
    memory_bytes: int
    driver: str  # the request field that drives the cost, for the error message

    def to_dict(self) -> dict[str, Any]:
        return {"rollouts": self.rollouts, "body_seconds": round(self.body_seconds, 1),
                "memory_mb": round(self.memory_bytes / 2**20, 1)}


def rollout_seconds(settings: SimSettings) -> float:
    """The longest one rollout can run, in simulated seconds."""
    return float(settings.horizon_s + settings.fall_grace_s)


def job_body_seconds(rollouts: int, bodies: int, settings: SimSettings) -> float:
    """The cost unit of one job (what the fair share charges its client)."""
    return rollouts * bodies * rollout_seconds(settings)


def _cost(parts: list[tuple[int, int]], settings: SimSettings, table_bytes: int, driver: str,
          final_pose_rollouts: int = 0, final_pose_bodies: int = 0) -> QueryCost:
    """``parts``: (rollouts, bodies) of each kind of world the query runs."""
    rollouts = sum(r for r, _ in parts)
    seconds = rollout_seconds(settings)
    body_seconds = sum(r * b * seconds for r, b in parts)
    memory = sum(r * (b * (POSE_BYTES + 1) + OUTCOME_BYTES) for r, b in parts)
    memory += final_pose_rollouts * final_pose_bodies * POSE_BYTES + table_bytes
    return QueryCost(int(rollouts), float(body_seconds), int(memory), driver)


def estimate_cost(kind: str, request: Any) -> QueryCost:
    """The cost bounds of a validated request of query ``kind``."""
    if kind == "stability":
        n = request.tower.n_blocks
        samples = 1 if request.sensor_noise.is_zero else request.samples  # without noise one rollout is the answer
        return _cost([(samples, n)], request.settings, samples * (n + 16), "samples")
    if kind == "placement":
        return _placement_cost(request)
    if kind == "explain":
        return _explain_cost(request)
    if kind == "sequence":
        from .sequence import sequence_cost

        return sequence_cost(request)
    raise ValueError(f"no cost model for query kind {kind!r}")


def _placement_cost(req: Any) -> QueryCost:
    n = req.tower.n_blocks
    positions = len(req.candidates) if req.candidates is not None else req.grid * req.grid
    candidates = positions * len(req.yaws)
    cap = req.samples_per_candidate
    parts = [(candidates * cap + cap, n + 1)]  # every candidate to the cap, and the centroid
    if req.given_standing:
        draws = 1 if req.sensor_noise.is_zero else EVIDENCE_DRAWS_FACTOR * cap
        parts.append((draws, n))
    tables = candidates * cap * 2 + cap * n * POSE_BYTES * 2  # outcome matrices, true states and their tops/axes
    driver = "samples_per_candidate" if cap >= candidates else ("candidates" if req.candidates is not None else "grid")
    return _cost(parts, req.settings, tables, driver)


def _explain_cost(req: Any) -> QueryCost:
    ep = req.episode
    n = ep.tower.n_blocks
    samples = req.max_samples or req.samples
    variables = len(req.variables) if req.variables else n + 3  # actuation, sensor, action, a block per level
    grid_commands = req.grid * req.grid
    prior = max(req.contrast_samples, req.grid_samples)
    with_block = n + 1
    parts = [
        (samples, with_block),  # factual worlds
        (samples * variables, with_block),  # necessity twins
        (req.contrast_samples * variables * 2, with_block),  # contrast worlds and their sufficiency twins
        (grid_commands * req.grid_samples, with_block),  # the contrastive search
        (min(req.flip_top, variables) * req.flip_samples * req.flip_rounds + 2, with_block),  # flips, pictures
    ]
    if req.given_standing:
        parts.append((samples + prior, n))  # the tower alone, before the placement
    final = samples if ep.final_poses is not None else 0
    tables = (samples + prior) * (variables + 4) * 16
    return _cost(parts, req.settings, tables, "samples", final_pose_rollouts=final + 2, final_pose_bodies=with_block)


def check_cost(cost: QueryCost, limits: Limits) -> None:
    """Refuse a query whose bounds exceed the configured per-query caps, naming the field and every figure."""
    checks = (
        ("rollouts", cost.rollouts, limits.max_query_rollouts, "max_query_rollouts", "{:d} rollouts"),
        ("body_seconds", cost.body_seconds, limits.max_query_body_seconds, "max_query_body_seconds",
         "{:.3g} body-seconds of simulation"),
        ("memory", cost.memory_bytes / 2**20, limits.max_query_memory_mb, "max_query_memory_mb", "{:.0f} MB"),
    )
    for what, value, limit, limit_name, fmt in checks:
        if value > limit:
            raise LimitExceeded(
                f"this query could need {fmt.format(value)}, over the configured limit of {fmt.format(limit)} "
                f"({limit_name}); ask for fewer samples, candidates or a shorter horizon "
                f"(estimate: {cost.rollouts} rollouts, {cost.body_seconds:.3g} body-seconds, "
                f"{cost.memory_bytes / 2**20:.0f} MB)",
                field=cost.driver, limit=limit, limit_name=limit_name, estimate=cost.to_dict(),
            )
