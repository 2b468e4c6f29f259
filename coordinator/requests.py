"""Decoded API requests: validation into typed, frozen request objects.

Each ``parse_*`` takes the decoded payload (a dict from MessagePack or JSON)
and the coordinator's :class:`Limits`, and either returns a request or raises
:class:`~stackcause.errors.InvalidInput` naming the field and the limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from stackcause import defaults
from stackcause.conditioning import ConditionedTower, Tolerances, condition_observation
from stackcause.errors import InvalidInput, LimitExceeded
from stackcause.noise import PhysicalPrior, SensorNoise, TowerPrior
from stackcause.physics import SimSettings
from stackcause.tower import MAX_BLOCKS, Tower, parse_tower

API_VERSION = 1
MAX_SEED = 2**63 - 1


@dataclass(frozen=True)
class Limits:
    """What one query may ask for; configurable on the coordinator."""

    max_samples: int = 20_000
    max_blocks: int = MAX_BLOCKS  # the tower format's own limit; a coordinator may lower it, never raise it
    max_grid: int = 25
    max_samples_per_candidate: int = 1_000
    max_explain_samples: int = 20_000
    # Per-query cost caps (coordinator/admission.py): upper bounds estimated before anything runs.
    max_query_rollouts: int = 250_000
    max_query_body_seconds: float = 2_000_000.0  # 20 000 samples of a 32-block tower at the default 2.1 s fit
    max_query_memory_mb: float = 512.0

    def __post_init__(self) -> None:
        if self.max_blocks > MAX_BLOCKS:
            raise InvalidInput(f"{self.max_blocks} is over the tower format's limit of {MAX_BLOCKS} blocks",
                               field="limits.max_blocks", limit=MAX_BLOCKS)


@dataclass(frozen=True)
class StabilityRequest:
    """P(Y = stands | z0, do(A = NULL)) by Monte Carlo over S0 ~ p(S0 | z0)."""

    tower: Tower
    samples: int = defaults.SAMPLES
    seed: int = defaults.SEED
    sensor_noise: SensorNoise = field(default_factory=SensorNoise)
    backend: str | None = None
    settings: SimSettings = field(default_factory=SimSettings)
    observation: ConditionedTower | None = None  # what conditioning changed to get ``tower``
    physics_only: bool = False  # simulate every outcome, certify none (coordinator/certify.py)
    physical: PhysicalPrior = field(default_factory=PhysicalPrior)  # physical-parameter uncertainty (physical_field)
    tower_prior: TowerPrior = field(default_factory=TowerPrior)  # p(S0): flat, or Gaussian (learned) columns
    report_outcomes: bool = False  # the answer lists the samples that fell (for ensembles: stackcause.ensemble)


def bool_field(data: dict[str, Any], name: str, default: bool) -> bool:
    value = data.get(name, default)
    if not isinstance(value, bool):
        raise InvalidInput(f"must be a boolean, got {type(value).__name__}", field=name)
    return value


def check_fields(data: Any, allowed: set[str], required: set[str], where: str = "") -> dict[str, Any]:
    prefix = f"{where}." if where else ""
    if not isinstance(data, dict):
        raise InvalidInput(f"the request must be a map/object, got {type(data).__name__}", field=where or None)
    for key in data:
        if not isinstance(key, str):
            raise InvalidInput(f"field names must be strings, got {type(key).__name__}", field=where or None)
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise InvalidInput(f"unknown field {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})", field=prefix + unknown[0])
    missing = sorted(required - set(data))
    if missing:
        raise InvalidInput(f"missing required field {missing[0]!r}", field=prefix + missing[0])
    version = data.get("v", API_VERSION)
    if version != API_VERSION:
        raise InvalidInput(f"unsupported API version {version!r}; this coordinator speaks v{API_VERSION}", field=prefix + "v")
    return data


def int_field(data: dict[str, Any], name: str, default: int, lo: int, hi: int, *, limit_name: str | None = None) -> int:
    value = data.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer() and math.isfinite(value):
            value = int(value)
        else:
            raise InvalidInput(f"must be an integer, got {type(value).__name__}", field=name)
    if value < lo:
        raise InvalidInput(f"must be at least {lo}, got {value}", field=name, limit=lo)
    if value > hi:
        raise LimitExceeded(
            f"{value} is over the {'configured ' if limit_name else ''}limit of {hi}"
            + (f" ({limit_name})" if limit_name else ""),
            field=name,
            limit=hi,
        )
    return value


def float_field(data: dict[str, Any], name: str, default: float, lo: float, hi: float) -> float:
    value = data.get(name, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidInput(f"must be a number, got {type(value).__name__}", field=name)
    value = float(value)
    if not math.isfinite(value):
        raise InvalidInput(f"must be finite, got {value}", field=name)
    if not (lo <= value <= hi):
        raise InvalidInput(f"must be within [{lo}, {hi}], got {value}", field=name, limit=[lo, hi])
    return value


def backend_field(data: dict[str, Any]) -> str | None:
    value = data.get("backend")
    if value is None:
        return None
    if not isinstance(value, str) or not value or len(value) > 64:
        raise InvalidInput("must be a backend name (a short string)", field="backend")
    return value


def observation_field(data: dict[str, Any], limits: Limits, name: str = "tower",
                      allow_physical: bool = False) -> ConditionedTower:
    """The observed tower ``data[name]``, checked, counted, then conditioned
    (:func:`stackcause.conditioning.condition_observation`) with the request's
    ``conditioning`` tolerances. A tower that sets physical uncertainty (blocks' ``uncertainty``, ``table``)
    is refused unless the query honours it (``allow_physical``: stability and explain queries so far), never ignored."""
    raw = data.get(name)
    blocks = raw.get("blocks") if isinstance(raw, dict) else None
    if isinstance(blocks, list) and len(blocks) > limits.max_blocks:  # before any geometry
        raise LimitExceeded(
            f"has {len(blocks)} blocks; the configured limit is {limits.max_blocks}",
            field=f"{name}.blocks",
            limit=limits.max_blocks,
        )
    tower = parse_tower(raw, field=name, check_physics=False)
    if not allow_physical and not tower.physical_prior.is_zero:
        raise InvalidInput("sets physical uncertainty (blocks' 'uncertainty' or 'table'), which only stability "
                           "and explain queries take so far", field=name)
    return condition_observation(tower, Tolerances.from_dict(data.get("conditioning")), field=f"{name}.blocks")


def tower_field(data: dict[str, Any], limits: Limits, name: str = "tower") -> Tower:
    return observation_field(data, limits, name).tower


def settings_field(data: dict[str, Any]) -> SimSettings:
    value = data.get("settings")
    if value is not None and not isinstance(value, dict):
        raise InvalidInput("must be a map of simulation settings", field="settings")
    return SimSettings.from_dict(value)


def physical_field(data: dict[str, Any], tower: Tower) -> PhysicalPrior:
    """The prior over the physical parameters: the request's ``physical`` (the same uncertainty for every
    block, and the table's) where given, else what the tower file sets (blocks' ``uncertainty``, ``table``)."""
    if data.get("physical") is None:
        return tower.physical_prior
    return PhysicalPrior.from_dict(data["physical"], "physical", tower.n_blocks)


def parse_stability(data: Any, limits: Limits) -> StabilityRequest:
    data = check_fields(
        data, {"v", "tower", "conditioning", "samples", "seed", "sensor_noise", "backend", "settings", "physics_only",
               "physical", "tower_prior", "report_outcomes"},
        {"tower"},
    )
    observation = observation_field(data, limits, allow_physical=True)
    return StabilityRequest(
        tower=observation.tower,
        observation=observation,
        samples=int_field(data, "samples", defaults.SAMPLES, 1, limits.max_samples, limit_name="max_samples"),
        seed=int_field(data, "seed", defaults.SEED, 0, MAX_SEED),
        sensor_noise=SensorNoise.from_dict(data.get("sensor_noise"), "sensor_noise"),
        backend=backend_field(data),
        settings=settings_field(data),
        physics_only=bool_field(data, "physics_only", False),
        physical=physical_field(data, observation.tower),
        tower_prior=TowerPrior.from_dict(data.get("tower_prior"), "tower_prior"),
        report_outcomes=bool_field(data, "report_outcomes", False),
    )
