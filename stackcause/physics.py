"""The physics mechanism T as the rest of the system sees it.

A backend simulates one :class:`Scene` (the blocks' static properties) from many
initial poses at once and returns one :class:`RolloutOutcomes` row per rollout.
Workers call backends; nothing else does. Backends never sample noise: the poses
they get are concrete states drawn by the coordinator.

Pose arrays have shape ``(rollouts, blocks, 7)``: position x, y, z in metres
followed by the orientation quaternion x, y, z, w.
"""

from __future__ import annotations

import abc
import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

POSE_WIDTH = 7


@dataclass(frozen=True)
class BlockBody:
    """Static properties of one block: full extents along its local axes."""

    name: str
    size_m: tuple[float, float, float]
    mass_kg: float
    friction: float


@dataclass(frozen=True)
class Scene:
    """The blocks of one rollout job, bottom to top as listed in the tower."""

    bodies: tuple[BlockBody, ...]

    @property
    def n_blocks(self) -> int:
        return len(self.bodies)


@dataclass(frozen=True)
class RolloutParameters:
    """Per-rollout physical parameters, the exogenous physical variables of the SCM drawn by the coordinator.

    Every array has one row per rollout; a field left None means the scene's own value in every rollout.

    - ``mass_kg`` (R, n): each block's mass (the inertia of a uniform box of that mass about its centre of mass);
    - ``friction`` (R, n): each block's sliding friction coefficient, combined by the engine's rule;
    - ``com_offset_m`` (R, n, 3): each block's centre of mass in its own frame, from its geometric centre
      (the pose stays the geometric centre's);
    - ``table_friction`` (R,): the table's coefficient, used as is at every block-table contact.

    Backends that honour them say so with ``supports_parameters``; giving parameters to one that does not is
    an error, never silently ignored.
    """

    mass_kg: np.ndarray | None = None
    friction: np.ndarray | None = None
    com_offset_m: np.ndarray | None = None
    table_friction: np.ndarray | None = None

    FIELDS: ClassVar[tuple[str, ...]] = ("mass_kg", "friction", "com_offset_m", "table_friction")

    def shape_of(self, name: str, rollouts: int, blocks: int) -> tuple[int, ...]:
        return {"mass_kg": (rollouts, blocks), "friction": (rollouts, blocks), "com_offset_m": (rollouts, blocks, 3),
                "table_friction": (rollouts,)}[name]

    def checked(self, rollouts: int, blocks: int) -> "RolloutParameters":
        """These parameters as float64 arrays of the right shapes; :class:`~stackcause.errors.InvalidInput`
        naming the field otherwise (masses positive, frictions non-negative, offsets finite)."""
        from .errors import InvalidInput

        out = {}
        for name in self.FIELDS:
            value = getattr(self, name)
            if value is None:
                out[name] = None
                continue
            arr = np.asarray(value, dtype=np.float64)
            want = self.shape_of(name, rollouts, blocks)
            if arr.shape != want:
                raise InvalidInput(f"must have shape {want}, got {arr.shape}", field=f"parameters.{name}")
            if not np.isfinite(arr).all():
                raise InvalidInput("must be finite", field=f"parameters.{name}")
            if name == "mass_kg" and (arr <= 0).any():
                raise InvalidInput("masses must be positive", field=f"parameters.{name}")
            if name in ("friction", "table_friction") and (arr < 0).any():
                raise InvalidInput("frictions must be >= 0", field=f"parameters.{name}")
            out[name] = arr
        return RolloutParameters(**out)

    def rows(self, sel: np.ndarray) -> "RolloutParameters":
        """The parameters of rollouts ``sel`` (an index array or a mask)."""
        return RolloutParameters(**{k: None if getattr(self, k) is None else np.asarray(getattr(self, k))[sel]
                                    for k in self.FIELDS})

    @property
    def is_empty(self) -> bool:
        return all(getattr(self, k) is None for k in self.FIELDS)

    def row_dict(self, i: int) -> dict[str, Any]:
        return {k: None if getattr(self, k) is None else np.asarray(getattr(self, k))[i] for k in self.FIELDS}


@dataclass(frozen=True)
class SimSettings:
    """Termination rules shared by every backend.

    A rollout is called *fell* at the first check where any block has moved more
    than ``fall_displacement_m`` from its initial position or tilted more than
    ``fall_tilt_deg`` from its initial orientation. It is called *stood* once
    ``t >= settle_time_s`` and every block has been *quiet* for ``rest_checks``
    consecutive checks, or when ``horizon_s`` is reached without a fall. Quiet:
    slower than ``rest_linear_speed_m_s`` / ``rest_angular_speed_rad_s``, and
    turned no further than ``rest_tilt_growth_deg`` (from its initial
    orientation) since the first check of the quiet run: a block tipping slowly
    about an edge (its centre of mass on the edge, an unstable equilibrium whose
    tilt grows exponentially) can be slower than any speed threshold at first,
    but not still.
    After a fall the simulation continues for ``fall_grace_s`` so that
    ``block_fell`` names every block the collapse carries, not only the first.

    Details every backend follows: the run of quiet checks may begin before
    ``settle_time_s`` (the rollout is called stood at the first check at or
    after it that ends such a run); ``block_fell[i]`` means block i was over a
    threshold at the first crossing or at the end of the grace period;
    ``max_displacement_m`` and ``max_tilt_deg`` include the grace-period checks,
    which may run past ``horizon_s``; ``sim_time_s`` of a fall is the time of
    its first crossing.
    Friction: a block-block contact uses the blocks' own coefficients combined
    by the engine's rule (equal coefficients are exact in both built-in engines;
    mixed ones are not identical across engines), and the table takes the
    coefficient of the block resting on it.
    """

    fall_displacement_m: float = 0.01
    fall_tilt_deg: float = 10.0
    settle_time_s: float = 0.2
    rest_linear_speed_m_s: float = 0.002
    rest_angular_speed_rad_s: float = 0.05
    rest_checks: int = 5
    rest_tilt_growth_deg: float = 0.01
    check_interval_s: float = 0.01
    horizon_s: float = 2.0
    fall_grace_s: float = 0.1
    record_final_poses: bool = False

    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "fall_displacement_m": (1e-4, 1.0),
        "fall_tilt_deg": (0.1, 90.0),
        "settle_time_s": (0.0, 10.0),
        "rest_linear_speed_m_s": (1e-6, 1.0),
        "rest_angular_speed_rad_s": (1e-6, 10.0),
        "rest_checks": (1, 1000),
        "rest_tilt_growth_deg": (1e-6, 90.0),
        "check_interval_s": (1e-4, 1.0),
        "horizon_s": (0.01, 20.0),
        "fall_grace_s": (0.0, 5.0),
    }

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "SimSettings":
        from .errors import InvalidInput

        data = dict(data or {})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise InvalidInput(f"unknown setting {unknown[0]!r}", field=f"settings.{unknown[0]}")
        for key, value in data.items():
            if key == "record_final_poses":
                if not isinstance(value, bool):
                    raise InvalidInput("must be a boolean", field=f"settings.{key}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InvalidInput("must be a number", field=f"settings.{key}")
            lo, hi = cls.LIMITS[key]
            if not (lo <= value <= hi):
                raise InvalidInput(f"must be within [{lo}, {hi}], got {value}", field=f"settings.{key}", limit=[lo, hi])
            if key == "rest_checks":
                data[key] = int(value)
        return cls(**data)


@dataclass
class RolloutOutcomes:
    """Per-rollout results of one batch; row i belongs to initial pose i."""

    fell: np.ndarray  # (R,) bool
    block_fell: np.ndarray  # (R, n) bool
    max_displacement_m: np.ndarray  # (R,) float, max over blocks and checks
    max_tilt_deg: np.ndarray  # (R,) float
    sim_time_s: np.ndarray  # (R,) float, simulated time when the rollout was called
    final_poses: np.ndarray | None = field(default=None)  # (R, n, 7) when requested

    def __len__(self) -> int:
        return int(self.fell.shape[0])

    @classmethod
    def empty(cls, rollouts: int, blocks: int, with_poses: bool = False) -> "RolloutOutcomes":
        return cls(
            fell=np.zeros(rollouts, dtype=bool),
            block_fell=np.zeros((rollouts, blocks), dtype=bool),
            max_displacement_m=np.zeros(rollouts),
            max_tilt_deg=np.zeros(rollouts),
            sim_time_s=np.zeros(rollouts),
            final_poses=np.zeros((rollouts, blocks, POSE_WIDTH)) if with_poses else None,
        )

    @classmethod
    def concatenate(cls, parts: list["RolloutOutcomes"]) -> "RolloutOutcomes":
        if not parts:
            raise ValueError("nothing to concatenate: give at least one batch")
        with_poses = all(p.final_poses is not None for p in parts) and bool(parts)
        return cls(
            fell=np.concatenate([p.fell for p in parts]),
            block_fell=np.concatenate([p.block_fell for p in parts]),
            max_displacement_m=np.concatenate([p.max_displacement_m for p in parts]),
            max_tilt_deg=np.concatenate([p.max_tilt_deg for p in parts]),
            sim_time_s=np.concatenate([p.sim_time_s for p in parts]),
            final_poses=np.concatenate([p.final_poses for p in parts]) if with_poses else None,  # type: ignore[misc]
        )


class PhysicsBackend(abc.ABC):
    """One physics engine behind the batch interface.

    Contract:
    - ``simulate`` is deterministic: the same scene, poses and settings give the
      same outcomes on every call, in any order, in any process.
    - ``poses`` has shape ``(R, scene.n_blocks, 7)``; the result has R rows.
    - Poses rest exactly on their supports (the coordinator settles every
      sampled state with :func:`stackcause.geometry.settle_heights`); the
      engines are calibrated for that, not for the 1.5 mm a tower file tolerates.
    - Engine failures raise :class:`stackcause.errors.SimulationFailed`.
    - ``parameters`` (:class:`RolloutParameters`) override the scene's masses, frictions, centres of mass
      and the table's friction per rollout; a backend without ``supports_parameters`` refuses them
      (:func:`refuse_parameters`).
    """

    name: ClassVar[str] = ""
    supports_parameters: ClassVar[bool] = False
    """Whether ``simulate`` honours per-rollout :class:`RolloutParameters` (masses, frictions, centres of mass)."""

    @abc.abstractmethod
    def simulate(self, scene: Scene, poses: np.ndarray, settings: SimSettings,
                 parameters: RolloutParameters | None = None) -> RolloutOutcomes:
        """Rollouts from ``poses``; ``parameters``: per-rollout physical parameters (None: the scene's)."""

    def describe(self) -> dict[str, Any]:
        """Engine version and solver settings, for answers and benchmarks."""
        return {"name": self.name}

    def close(self) -> None:
        """Release engine resources; the backend is unusable afterwards."""

    def __enter__(self) -> "PhysicsBackend":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def refuse_parameters(backend: "PhysicsBackend", parameters: RolloutParameters | None) -> None:
    """For backends that do not honour per-rollout parameters: refuse any that are given."""
    if parameters is not None and not parameters.is_empty:
        from .errors import InvalidInput

        raise InvalidInput(f"backend {backend.name!r} does not take per-rollout physical parameters",
                           field="parameters")
