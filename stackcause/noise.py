"""Exogenous noise of the SCM and the counter-based streams it is drawn from.

Every random number in a query is a pure function of ``(seed, stream name,
sample index, draw index)``: a SplitMix64 hash of a counter, not the state of a
generator. Sample k is therefore the same whichever worker simulates it, in
whatever batch, in whatever order, and candidate placements that use the same
stream share their draws (common random numbers).

Noise models (Gaussian on x, y and yaw, per-axis sigmas):
- :class:`SensorNoise` Ws: the observation is ``Z0 = S0 + Ws``; with a flat
  prior the hidden true state given the observation is ``S0 ~ N(z0, Σ)``.
- :class:`ActuationNoise` Wa: the executed placement is the commanded one plus Wa.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import geometry
from .errors import InvalidInput

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_DRAW_BITS = 24  # up to 2**24 draws per sample and stream
MAX_SAMPLE_INDEX = 2**38

SENSOR_STREAM = "sensor"
ACTUATION_STREAM = "actuation"


def _splitmix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def stream_key(seed: int, stream: str) -> np.uint64:
    digest = hashlib.blake2b(f"stackcause/{seed}/{stream}".encode(), digest_size=8).digest()
    return np.uint64(int.from_bytes(digest, "little"))


def uniforms(seed: int, stream: str, sample_indices: np.ndarray, width: int) -> np.ndarray:
    """``(len(sample_indices), width)`` uniforms in (0, 1], draw j of sample k fixed."""
    idx = np.asarray(sample_indices, dtype=np.uint64).reshape(-1, 1)
    counter = (idx << np.uint64(_DRAW_BITS)) + np.arange(width, dtype=np.uint64)[None, :]
    with np.errstate(over="ignore"):
        z = _splitmix(stream_key(seed, stream) + (counter + np.uint64(1)) * _GOLDEN)
    return ((z >> np.uint64(11)).astype(np.float64) + 1.0) * (1.0 / 9007199254740992.0)


def normals(seed: int, stream: str, sample_indices: np.ndarray, width: int) -> np.ndarray:
    """Standard normals by Box-Muller on pairs of counter-based uniforms."""
    u = uniforms(seed, stream, sample_indices, 2 * width)
    radius = np.sqrt(-2.0 * np.log(u[:, 0::2]))
    return radius * np.cos(2.0 * math.pi * u[:, 1::2])


@dataclass(frozen=True)
class PlanarNoise:
    """Independent Gaussians on x, y (metres) and yaw (radians)."""

    sigma_x_m: float = 0.0
    sigma_y_m: float = 0.0
    sigma_yaw_rad: float = 0.0

    MAX_SIGMA_M = 0.1
    MAX_SIGMA_YAW_RAD = math.pi

    @property
    def sigmas(self) -> np.ndarray:
        return np.array([self.sigma_x_m, self.sigma_y_m, self.sigma_yaw_rad])

    @property
    def is_zero(self) -> bool:
        return not np.any(self.sigmas)

    def to_dict(self) -> dict[str, float]:
        return {"sigma_x_m": self.sigma_x_m, "sigma_y_m": self.sigma_y_m, "sigma_yaw_rad": self.sigma_yaw_rad}

    @classmethod
    def from_dict(cls, data: Any, field: str) -> "PlanarNoise":
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise InvalidInput("must be an object with sigma_x_m, sigma_y_m, sigma_yaw_rad", field=field)
        names = ("sigma_x_m", "sigma_y_m", "sigma_yaw_rad")
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise InvalidInput(f"unknown field {unknown[0]!r} (allowed: {', '.join(names)})", field=f"{field}.{unknown[0]}")
        values = {}
        for name in names:
            v = data.get(name, 0.0)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InvalidInput("must be a finite number", field=f"{field}.{name}")
            limit = cls.MAX_SIGMA_YAW_RAD if name == "sigma_yaw_rad" else cls.MAX_SIGMA_M
            if not (0 <= v <= limit):
                raise InvalidInput(f"must be within [0, {limit:.4g}], got {v}", field=f"{field}.{name}", limit=limit)
            values[name] = float(v)
        return cls(**values)

    @classmethod
    def isotropic(cls, sigma_m: float, sigma_yaw_rad: float = 0.0) -> "PlanarNoise":
        return cls(sigma_m, sigma_m, sigma_yaw_rad)

    def draw(self, seed: int, stream: str, sample_indices: np.ndarray, count: int) -> np.ndarray:
        """``(N, count, 3)`` offsets (dx, dy, dyaw) for ``count`` bodies per sample."""
        eps = normals(seed, stream, sample_indices, 3 * count).reshape(-1, count, 3)
        return eps * self.sigmas


class SensorNoise(PlanarNoise):
    """Ws: observation noise on each block's x, y and yaw."""


class ActuationNoise(PlanarNoise):
    """Wa: execution noise on a placement's x, y and yaw."""


def perturb_poses(poses: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Shift ``(N, n, 7)`` poses by ``(N, n, 3)`` offsets in x, y and yaw (about world z)."""
    out = np.array(poses, dtype=float, copy=True)
    out[..., 0] += offsets[..., 0]
    out[..., 1] += offsets[..., 1]
    if np.any(offsets[..., 2]):
        out[..., 3:7] = geometry.apply_yaw(out[..., 3:7], offsets[..., 2])
    return out


def sample_true_states(
    observed_poses: np.ndarray, sizes: np.ndarray, sensor: PlanarNoise, seed: int, sample_indices: np.ndarray
) -> np.ndarray:
    """Samples of the hidden true tower S0 given the observation z0.

    Returns ``(N, n, 7)`` poses, each block settled onto its support so that the
    sampled state is physically valid (no interpenetration, no drop). Blocks that
    stand side by side in the observation stay side by side: noise that would
    push one into the other leaves them touching (:func:`geometry.settle_heights`
    with the observation's :func:`geometry.same_level` pairs), the nearest valid
    state, so the belief is the Gaussian of Ws projected onto towers that can exist.
    """
    idx = np.asarray(sample_indices)
    observed = np.asarray(observed_poses, dtype=float)
    poses = np.broadcast_to(observed, (len(idx),) + observed.shape)
    if not sensor.is_zero:
        poses = perturb_poses(poses, sensor.draw(seed, SENSOR_STREAM, idx, observed.shape[0]))
    beside = geometry.same_level(sizes, observed)
    return geometry.settle_heights(sizes, poses, beside if beside.any() else None)


# --- physical parameters -----------------------------------------------------------------------------

MASS_STREAM = "mass"
FRICTION_STREAM = "friction"
COM_STREAM = "com"
TABLE_FRICTION_STREAM = "table-friction"
MAX_REL_SIGMA = 1.0
MAX_COM_SIGMA_M = 0.05
COM_INSIDE = 0.4
"""A drawn centre-of-mass offset is clipped to this fraction of the block's extent either way (inside it)."""


@dataclass(frozen=True)
class BlockUncertainty:
    """The prior over one block's physical parameters, around the values its tower file gives.

    Mass and friction are log-normal about the given value (``value * exp(sigma * N(0, 1))``: positive,
    median the given value); the centre of mass is the geometric centre plus N(0, ``com_sigma_m``) on each
    of the block's own axes, clipped to 40% of the extent either way."""

    mass_rel_sigma: float = 0.0
    friction_rel_sigma: float = 0.0
    com_sigma_m: float = 0.0

    NAMES = ("mass_rel_sigma", "friction_rel_sigma", "com_sigma_m")

    @property
    def is_zero(self) -> bool:
        return not (self.mass_rel_sigma or self.friction_rel_sigma or self.com_sigma_m)

    def to_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in self.NAMES}

    @classmethod
    def from_dict(cls, data: Any, field: str) -> "BlockUncertainty":
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise InvalidInput(f"must be an object with {', '.join(cls.NAMES)}", field=field)
        unknown = sorted(set(data) - set(cls.NAMES))
        if unknown:
            raise InvalidInput(f"unknown field {unknown[0]!r} (allowed: {', '.join(cls.NAMES)})",
                               field=f"{field}.{unknown[0]}")
        return cls(**{k: _sigma(data, k, MAX_COM_SIGMA_M if k == "com_sigma_m" else MAX_REL_SIGMA, field)
                      for k in cls.NAMES if k in data})


def _sigma(data: dict[str, Any], name: str, limit: float, field: str) -> float:
    v = data[name]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InvalidInput("must be a finite number", field=f"{field}.{name}")
    if not (0 <= v <= limit):
        raise InvalidInput(f"must be within [0, {limit:g}], got {v}", field=f"{field}.{name}", limit=limit)
    return float(v)


@dataclass(frozen=True)
class PhysicalPrior:
    """The exogenous physical variables of the SCM: per-block masses, frictions and centres of mass, and the
    table's friction, each drawn per sample from its own counter-based stream (sample k's parameters are the
    same in every job, on every worker, for every candidate: common random numbers).

    ``blocks[i]`` is block i's :class:`BlockUncertainty`; ``table_friction`` the table's coefficient (None:
    the engine's rule, each block's own) with ``table_friction_rel_sigma`` log-normal about it."""

    blocks: tuple[BlockUncertainty, ...] = ()
    table_friction: float | None = None
    table_friction_rel_sigma: float = 0.0

    @property
    def is_zero(self) -> bool:
        return all(b.is_zero for b in self.blocks) and self.table_friction is None

    def for_blocks(self, n: int) -> "PhysicalPrior":
        """This prior over a tower of n blocks (blocks past the listed ones: no uncertainty)."""
        blocks = tuple(self.blocks[:n]) + (BlockUncertainty(),) * max(0, n - len(self.blocks))
        return PhysicalPrior(blocks, self.table_friction, self.table_friction_rel_sigma)

    def to_dict(self) -> dict[str, Any]:
        return {"blocks": [b.to_dict() for b in self.blocks], "table_friction": self.table_friction,
                "table_friction_rel_sigma": self.table_friction_rel_sigma}

    def draw(self, seed: int, sample_indices: np.ndarray, masses: np.ndarray, frictions: np.ndarray,
             sizes: np.ndarray) -> Any:
        """The :class:`stackcause.physics.RolloutParameters` of the samples (None when there is no uncertainty).

        ``masses``, ``frictions`` (n,) and ``sizes`` (n, 3) are the tower's given values."""
        from .physics import RolloutParameters

        if self.is_zero:
            return None
        idx = np.asarray(sample_indices)
        prior = self.for_blocks(len(masses))
        mass_sigma = np.array([b.mass_rel_sigma for b in prior.blocks])
        friction_sigma = np.array([b.friction_rel_sigma for b in prior.blocks])
        com_sigma = np.array([b.com_sigma_m for b in prior.blocks])
        n = len(masses)
        mass = friction = com = table = None
        if mass_sigma.any():
            mass = np.asarray(masses)[None] * np.exp(mass_sigma[None] * normals(seed, MASS_STREAM, idx, n))
        if friction_sigma.any():
            friction = np.asarray(frictions)[None] * np.exp(
                friction_sigma[None] * normals(seed, FRICTION_STREAM, idx, n))
        if com_sigma.any():
            limit = COM_INSIDE * np.asarray(sizes)[None]
            raw = normals(seed, COM_STREAM, idx, 3 * n).reshape(-1, n, 3) * com_sigma[None, :, None]
            com = np.clip(raw, -limit, limit)
        if self.table_friction is not None:
            table = self.table_friction * np.exp(self.table_friction_rel_sigma
                                                  * normals(seed, TABLE_FRICTION_STREAM, idx, 1)[:, 0])
        return RolloutParameters(mass_kg=mass, friction=friction, com_offset_m=com, table_friction=table)

    @classmethod
    def from_dict(cls, data: Any, field: str, n_blocks: int) -> "PhysicalPrior":
        """From the API's ``physical`` field: the same uncertainty for every block (``mass_rel_sigma``,
        ``friction_rel_sigma``, ``com_sigma_m``) and the table's ``table_friction`` with its
        ``table_friction_rel_sigma``."""
        if data is None:
            return cls()
        names = BlockUncertainty.NAMES + ("table_friction", "table_friction_rel_sigma")
        if not isinstance(data, dict):
            raise InvalidInput(f"must be an object with {', '.join(names)}", field=field)
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise InvalidInput(f"unknown field {unknown[0]!r} (allowed: {', '.join(names)})",
                               field=f"{field}.{unknown[0]}")
        block = BlockUncertainty.from_dict({k: data[k] for k in BlockUncertainty.NAMES if k in data}, field)
        table = None
        if data.get("table_friction") is not None:
            table = _sigma(data, "table_friction", 10.0, field)
        rel = _sigma(data, "table_friction_rel_sigma", MAX_REL_SIGMA, field) if "table_friction_rel_sigma" in data else 0.0
        if rel and table is None:
            raise InvalidInput("needs table_friction (the median it varies about)", field=f"{field}.table_friction_rel_sigma")
        return cls((block,) * n_blocks, table, rel)


# --- the prior over the true tower ------------------------------------------------------------------------


@dataclass(frozen=True)
class TowerPrior:
    """p(S0), the prior over the true tower's block positions, before the observation.

    ``flat`` (the default): every position equally likely, so the belief is the sensor noise's Gaussian
    about the observation (:func:`sample_true_states`). ``gaussian``: the first block's x, y is
    N(``base_xy_m``, ``base_sigma_m``^2) and each later block's x, y offset from the block listed before it
    N(0, ``level_sigma_m``^2), independently per axis: a prior of columns, learned from observed towers of
    the same population with :meth:`learn`. With Gaussian sensor noise the belief is then Gaussian too
    (:meth:`sample`), drawn from the same counter-based stream as the flat belief. Yaw keeps the flat prior.
    """

    kind: str = "flat"
    base_xy_m: tuple[float, float] = (0.0, 0.0)
    base_sigma_m: float = 0.0
    level_sigma_m: float = 0.0

    KINDS = ("flat", "gaussian")
    MIN_SIGMA_M = 1e-5  # a prior sigma of 0 ("the base is exactly here") is kept finite at 10 um

    @property
    def is_flat(self) -> bool:
        return self.kind == "flat"

    def to_dict(self) -> dict[str, Any]:
        if self.is_flat:
            return {"kind": "flat"}
        return {"kind": self.kind, "base_xy_m": list(self.base_xy_m), "base_sigma_m": self.base_sigma_m,
                "level_sigma_m": self.level_sigma_m}

    @classmethod
    def from_dict(cls, data: Any, field: str) -> "TowerPrior":
        if data is None:
            return cls()
        names = ("kind", "base_xy_m", "base_sigma_m", "level_sigma_m")
        if not isinstance(data, dict):
            raise InvalidInput(f"must be an object with {', '.join(names)}", field=field)
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise InvalidInput(f"unknown field {unknown[0]!r} (allowed: {', '.join(names)})", field=f"{field}.{unknown[0]}")
        kind = data.get("kind", "gaussian")
        if kind not in cls.KINDS:
            raise InvalidInput(f"must be one of {', '.join(cls.KINDS)}, got {kind!r}", field=f"{field}.kind")
        if kind == "flat":
            return cls()
        base = data.get("base_xy_m", [0.0, 0.0])
        if (not isinstance(base, list) or len(base) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v) <= 100
                           for v in base)):
            raise InvalidInput("must be [x, y] in metres within 100 m", field=f"{field}.base_xy_m")
        for name in ("base_sigma_m", "level_sigma_m"):
            if name not in data:
                raise InvalidInput(f"missing required field {name!r}", field=f"{field}.{name}")
        return cls("gaussian", (float(base[0]), float(base[1])), _sigma(data, "base_sigma_m", 1.0, field),
                   _sigma(data, "level_sigma_m", 1.0, field))

    @classmethod
    def learn(cls, observed_xy: list[np.ndarray], sensor_sigma_m: float) -> "TowerPrior":
        """The Gaussian prior from observed towers of the population: each an (n, 2) array of the blocks'
        observed x, y, bottom to top, each seen with N(0, ``sensor_sigma_m``^2) noise per axis. The noise is
        taken out of the spreads: var(base) = var(seen base) - sigma^2, var(level) = E[seen offset^2] -
        2 sigma^2 (an offset is the difference of two noisy positions), each at least (10 um)^2."""
        bases = np.array([np.asarray(t, dtype=float)[0] for t in observed_xy])
        offsets = np.concatenate([np.diff(np.asarray(t, dtype=float), axis=0) for t in observed_xy if len(t) > 1])
        s2 = float(sensor_sigma_m) ** 2
        base_var = max(float(np.mean(np.var(bases, axis=0))) - s2, cls.MIN_SIGMA_M ** 2)
        level_var = max(float(np.mean(offsets ** 2)) - 2 * s2, cls.MIN_SIGMA_M ** 2)
        mean = bases.mean(axis=0)
        return cls("gaussian", (float(mean[0]), float(mean[1])), math.sqrt(base_var), math.sqrt(level_var))

    def posterior(self, observed_xy: np.ndarray, sigma_m: float) -> tuple[np.ndarray, np.ndarray]:
        """The belief's mean (n, 2) and the Cholesky factor L (n, n) of its precision per axis
        (Lambda = I / sigma^2 + e0 e0^T / base^2 + D^T D / level^2, D the differences of consecutive blocks)."""
        z = np.asarray(observed_xy, dtype=float)
        n = z.shape[0]
        b2 = max(self.base_sigma_m, self.MIN_SIGMA_M) ** 2
        l2 = max(self.level_sigma_m, self.MIN_SIGMA_M) ** 2
        s2 = max(float(sigma_m), self.MIN_SIGMA_M) ** 2
        diff = np.diff(np.eye(n), axis=0)
        precision = np.eye(n) / s2 + diff.T @ diff / l2
        precision[0, 0] += 1.0 / b2
        rhs = z / s2
        rhs[0] += np.asarray(self.base_xy_m) / b2
        mean = np.linalg.solve(precision, rhs)
        return mean, np.linalg.cholesky(precision)

    def sample(self, observed_poses: np.ndarray, sizes: np.ndarray, sensor: PlanarNoise, seed: int,
               sample_indices: np.ndarray) -> np.ndarray:
        """Samples of S0 given the observation under this prior, ``(N, n, 7)`` poses settled like
        :func:`sample_true_states` (which this is, for the flat prior)."""
        if self.is_flat:
            return sample_true_states(observed_poses, sizes, sensor, seed, sample_indices)
        idx = np.asarray(sample_indices)
        observed = np.asarray(observed_poses, dtype=float)
        n = observed.shape[0]
        sigma = float(np.mean(sensor.sigmas[:2]))
        mean, chol = self.posterior(observed[:, :2], sigma)
        eps = normals(seed, SENSOR_STREAM, idx, 3 * n).reshape(-1, n, 3)
        # x = mean + L^-T eps has covariance (L L^T)^-1 = Lambda^-1
        dev = np.stack([np.linalg.solve(chol.T, eps[:, :, k].T).T for k in range(2)], axis=-1)
        poses = np.broadcast_to(observed, (len(idx),) + observed.shape).copy()
        poses[..., 0:2] = mean[None] + dev
        if sensor.sigma_yaw_rad:
            poses[..., 3:7] = geometry.apply_yaw(poses[..., 3:7], eps[..., 2] * sensor.sigma_yaw_rad)
        beside = geometry.same_level(sizes, observed)
        return geometry.settle_heights(sizes, poses, beside if beside.any() else None)
