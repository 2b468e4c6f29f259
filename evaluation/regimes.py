"""Stability prediction in regimes where physics might matter: does the simulator beat the static rule?

The prediction protocol of :func:`.plan.run_predictions`, on populations other than single columns. Each
population is a list of true towers (``bench/suites.py`` builds them: bridges, several blocks per level, mixed
sizes, low friction, blocks on their sides); each tower is observed with sensor noise (x, y per block, from
its own counter-based stream; blocks side by side stay side by side, as in the belief), and the world (one
in-process engine) runs the true tower once. Beside the model (P(stands | z0) from a stability query, every
sample simulated: ``physics_only``), on the same observation:

- ``rule_on_belief``: the same samples as the model's query (same seed, same stream) judged by the static
  oracle (:mod:`stackcause.equilibrium`: the closed form on trees, the linear program otherwise) instead of
  the simulator: the model with the static rule in place of the simulator;
- ``static_rule``: the static oracle on the observation (stands iff its margin is positive);
- ``calibrated``: P = sigmoid(a . features + b) fitted by maximum likelihood to what the world did on a
  separate population (the generator's other seed); features: the observed static margin (and, for drops,
  the release height);
- ``oracle_on_truth``: the static oracle on the true tower, what a static predictor with perfect perception
  would say (a reference, not a predictor of the observation).

**Drops** (``release``): the last block is released ``height`` above its resting pose, tilted by ``tilt``
about a horizontal axis, and the world runs that. The static rule sees only the resting tower; the model
simulates the release. The request format conditions every block onto its support (a tower as perception
reports it, at rest), so a release cannot be sent to the farm: drops run the model's engine in this process
on the same belief samples (:func:`belief_samples`, the farm's sampling), a stated difference. A fall is a
block moved more than ``DROP_FALL_M`` (the release height included) or tilted more than the settings' limit.

The Bayes limit of these populations is not computed: their generators (bisection-scaled random directions,
log-uniform margins, several structures) have no tractable prior density; ``oracle_on_truth`` is reported
instead.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from stackcause import equilibrium, geometry
from stackcause.noise import SensorNoise, TowerPrior, perturb_poses, uniforms
from stackcause.physics import PhysicsBackend, SimSettings
from stackcause.stats import sign_test_p, wilson_interval
from stackcause.tower import Tower, parse_tower

from .bayes import fit_logistic

REGIME_SENSOR_STREAM = "evaluation/regime-sensor"
REGIME_QUERY_STREAM = "evaluation/regime-query"
REGIME_RELEASE_STREAM = "evaluation/regime-release"
DROP_FALL_M = 0.04
MAX_SEED = 2**31 - 1


@dataclass(frozen=True)
class Release:
    """The last block released above its resting pose: height uniform in ``height_m``, tilt uniform in
    ``tilt_deg`` about a horizontal axis of uniform direction (one draw per tower, REGIME_RELEASE_STREAM)."""

    height_m: tuple[float, float] = (0.005, 0.03)
    tilt_deg: tuple[float, float] = (0.0, 5.0)

    def draw(self, seed: int, key: int) -> tuple[float, float, float]:
        u = uniforms(seed, REGIME_RELEASE_STREAM, np.array([key]), 3)[0]
        h = self.height_m[0] + u[0] * (self.height_m[1] - self.height_m[0])
        tilt = self.tilt_deg[0] + u[1] * (self.tilt_deg[1] - self.tilt_deg[0])
        return float(h), float(tilt), float(2 * math.pi * u[2])


def released(poses: np.ndarray, sizes: np.ndarray, height_m: float, tilt_deg: float, phi: float) -> np.ndarray:
    """``poses`` (..., n, 7) with the last block raised by ``height_m`` and tilted by ``tilt_deg`` about the
    horizontal axis at angle ``phi``; raised further so that its lowest corner is ``height_m`` above its rest."""
    out = np.array(poses, dtype=float, copy=True)
    if tilt_deg:
        half = math.radians(tilt_deg) / 2
        axis = np.array([math.cos(phi), math.sin(phi), 0.0])
        rot = np.r_[axis * math.sin(half), math.cos(half)]
        q = out[..., -1, 3:7]
        out[..., -1, 3:7] = geometry.quat_multiply(np.broadcast_to(rot, q.shape), q)
        before = geometry.half_height(sizes[-1], np.asarray(poses)[..., -1, 3:7])
        after = geometry.half_height(sizes[-1], out[..., -1, 3:7])
        out[..., -1, 2] += after - before
    out[..., -1, 2] += height_m
    return out


@dataclass(frozen=True)
class RegimeConfig:
    sensor_sigma_m: float = 0.001
    samples: int = 100
    seed: int = 0
    model_backend: str = "mujoco"
    world_backend: str = "pybullet"

    def __post_init__(self) -> None:
        if not (0 < self.sensor_sigma_m <= 0.02):
            raise ValueError(f"sensor_sigma_m must be in (0, 0.02], got {self.sensor_sigma_m:g}")
        if self.samples < 1:
            raise ValueError("samples must be at least 1")


@dataclass(frozen=True)
class Population:
    """A regime's true towers (``towers``) and a separate set of the same generator (``calibration``)."""

    name: str
    towers: Sequence[Tower]
    calibration: Sequence[Tower]
    release: Release | None = None
    labels: Sequence[str] = field(default_factory=tuple)


def _key(name: str) -> int:
    return int.from_bytes(hashlib.blake2b(name.encode(), digest_size=3).digest(), "little")


def observe(tower: Tower, sigma_m: float, seed: int, key: int) -> Tower:
    """z = truth + Ws in x, y per block (REGIME_SENSOR_STREAM at ``key``), settled like the belief's samples:
    each block dropped onto what it overlaps, blocks side by side in the truth kept side by side."""
    ws = SensorNoise.isotropic(sigma_m).draw(seed, REGIME_SENSOR_STREAM, np.array([key]), tower.n_blocks)
    poses = perturb_poses(tower.poses[None], ws)
    beside = geometry.same_level(tower.sizes, tower.poses)
    poses = geometry.settle_heights(tower.sizes, poses, beside if beside.any() else None)[0]
    return parse_tower({"blocks": [b.with_pose(p).to_dict() for b, p in zip(tower.blocks, poses)],
                        **({"table": tower.table_friction} if tower.table_friction is not None else {})})


def belief_samples(observed: Tower, sigma_m: float, seed: int, samples: int) -> np.ndarray:
    """The model's samples of the true tower (flat prior): the stability query's own for this seed."""
    return TowerPrior().sample(observed.poses, observed.sizes, SensorNoise.isotropic(sigma_m), seed,
                               np.arange(samples))


def static_verdicts(tower: Tower, poses: np.ndarray) -> np.ndarray:
    """The static oracle on each state (R, n, 7) of ``tower``'s scene: stands iff its margin is positive.
    The closed form where a state is a tree, the linear program otherwise."""
    m = equilibrium.tree_margins_batch(tower.sizes, tower.masses, poses)
    out = m.tree & (np.nan_to_num(m.margin_m, nan=-1.0) > 0)
    for r in np.flatnonzero(~m.tree):
        out[r] = equilibrium.margin_exceeds(tower.with_poses(poses[r]), 0.0)
    return out


def _margin(tower: Tower) -> float:
    try:
        return float(equilibrium.static_margin(tower))
    except Exception:  # a state the oracle cannot parse (no support found): call it fallen
        return -0.03


def _world_stood(world: PhysicsBackend, tower: Tower, poses: np.ndarray, settings: SimSettings) -> bool:
    return not bool(world.simulate(tower.scene, poses[None], settings).fell[0])


def drop_settings() -> SimSettings:
    return SimSettings(fall_displacement_m=DROP_FALL_M, horizon_s=3.0)


def run_regime(cfg: RegimeConfig, population: Population, world: PhysicsBackend, *,
               model: Any = None, model_engine: PhysicsBackend | None = None,
               log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The prediction protocol on one population. ``model``: the API client (stability queries, at-rest
    regimes); ``model_engine``: the model's engine in this process (drops)."""
    rel = population.release
    if rel is not None and model_engine is None:
        raise ValueError("a population with releases needs the model's engine in this process (model_engine)")
    if rel is None and model is None:
        raise ValueError("an at-rest population needs the model (a stackcause client)")
    settings = drop_settings() if rel is not None else SimSettings()
    base = _key(population.name) * 100_000

    def features(observed: Tower, key: int) -> list[float]:
        f = [_margin(observed)]
        if rel is not None:
            f.append(rel.draw(cfg.seed, key)[0])
        return f

    def world_poses(tower: Tower, key: int) -> np.ndarray:
        if rel is None:
            return tower.poses
        return released(tower.poses, tower.sizes, *rel.draw(cfg.seed, key))

    # the calibrated rule: fitted to what the world did on the calibration towers
    xs, ys = [], []
    for j, tower in enumerate(population.calibration):
        key = base + 50_000 + j
        observed = observe(tower, cfg.sensor_sigma_m, cfg.seed, key)
        xs.append(features(observed, key))
        ys.append(_world_stood(world, tower, world_poses(tower, key), settings))
    coef = fit_logistic_multi(np.array(xs), np.array(ys))

    records = []
    for i, tower in enumerate(population.towers):
        key = base + i
        observed = observe(tower, cfg.sensor_sigma_m, cfg.seed, key)
        seed = int(uniforms(cfg.seed, REGIME_QUERY_STREAM, np.array([key]), 1)[0, 0] * (MAX_SEED - 1))
        stood = _world_stood(world, tower, world_poses(tower, key), settings)
        samples = belief_samples(observed, cfg.sensor_sigma_m, seed, cfg.samples)
        static_samples = static_verdicts(observed, samples)
        began = time.monotonic()
        if rel is None:
            answer = model.stability(observed, samples=cfg.samples, sensor_sigma_m=cfg.sensor_sigma_m,
                                     sensor_sigma_yaw_rad=0.0, seed=seed, backend=cfg.model_backend,
                                     physics_only=True, report_outcomes=True)
            sim_fell = np.zeros(cfg.samples, dtype=bool)
            sim_fell[np.asarray(answer.get("fell_samples", []), dtype=int)] = True
            p_model = float(answer["p_stable"])
        else:
            moved = released(samples, observed.sizes, *rel.draw(cfg.seed, key))
            out = model_engine.simulate(observed.scene, moved, settings)
            sim_fell = np.asarray(out.fell, dtype=bool)
            p_model = float(np.mean(~sim_fell))
        decision_s = time.monotonic() - began
        f = features(observed, key)
        true_margin = _margin(tower)
        records.append({
            "tower": i,
            "label": population.labels[i] if i < len(population.labels) else "",
            "blocks": tower.n_blocks,
            "true_margin_m": true_margin,
            "observed_margin_m": f[0],
            "release": list(rel.draw(cfg.seed, key)) if rel is not None else None,
            "stood": stood,
            "p_model": p_model,
            "p_rule_on_belief": float(np.mean(static_samples)),
            "p_static_rule": float(f[0] > 0),
            "p_calibrated": logistic(coef, f),
            "p_oracle_on_truth": float(true_margin > 0),
            # per belief sample: the simulator's verdict against the static oracle's on the same state
            "samples_simulator_vs_static_disagree": int(np.sum((~sim_fell) != static_samples)),
            "decision_s": decision_s,
        })
        if log and (i + 1) % 10 == 0:
            log(f"{population.name}: {i + 1}/{len(population.towers)} towers")
    return {"population": population.name, "config": {**cfg.__dict__}, "release": rel.__dict__ if rel else None,
            "calibrated_rule": {"coefficients": [float(c) for c in coef], "towers": len(population.calibration)},
            "records": records, "metrics": regime_metrics(records)}


def fit_logistic_multi(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(w_1..w_k, b) of P(y) = sigmoid(w . x + b); one feature: :func:`.bayes.fit_logistic`. Several: Newton's
    method on standardised features with a tiny ridge."""
    x = np.asarray(x, dtype=float).reshape(len(x), -1)
    if x.shape[1] == 1:
        a, b = fit_logistic(x[:, 0], y)
        return np.array([a, b])
    scale = np.where(x.std(axis=0) > 0, x.std(axis=0), 1.0)
    X = np.hstack([x / scale, np.ones((len(x), 1))])
    beta = np.zeros(X.shape[1])
    for _ in range(60):
        with np.errstate(over="ignore"):
            p = 1.0 / (1.0 + np.exp(-(X @ beta)))
        grad = X.T @ (np.asarray(y, dtype=float) - p) - 1e-6 * beta
        hess = (X * (p * (1 - p))[:, None]).T @ X + 1e-6 * np.eye(X.shape[1])
        delta = np.linalg.solve(hess, grad)
        beta += delta
        if np.max(np.abs(delta)) < 1e-10:
            break
    return np.r_[beta[:-1] / scale, beta[-1]]


def logistic(coef: np.ndarray, features: Sequence[float]) -> float:
    z = float(np.dot(coef[:-1], features) + coef[-1])
    return float(1.0 / (1.0 + math.exp(-max(-60.0, min(60.0, z)))))


PREDICTORS = ("model", "rule_on_belief", "static_rule", "calibrated", "oracle_on_truth")


def regime_metrics(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Accuracy (stands iff P >= 0.5) with a Wilson interval and Brier per predictor; the model's paired sign
    tests against the others (towers only the model got right - only the other did)."""
    y = np.array([r["stood"] for r in records], dtype=float)
    n = len(records)
    out: dict[str, Any] = {"towers": n, "stood": int(y.sum())}
    correct = {}
    for name in PREDICTORS:
        p = np.array([r[f"p_{name}"] for r in records])
        c = (p >= 0.5) == (y > 0.5)
        correct[name] = c
        lo, hi = wilson_interval(int(c.sum()), n)
        out[name] = {"accuracy": float(c.mean()) if n else float("nan"), "ci": [lo, hi],
                     "brier": float(np.mean((p - y) ** 2)) if n else float("nan")}
    for name in PREDICTORS[1:]:
        wins = int(np.sum(correct["model"] & ~correct[name]))
        losses = int(np.sum(~correct["model"] & correct[name]))
        out[f"model_vs_{name}"] = {"model_only": wins, "other_only": losses, "p": sign_test_p(wins, losses)}
    out["lead_over_static_rule"] = out["model"]["accuracy"] - out["static_rule"]["accuracy"]
    out["lead_over_rule_on_belief"] = out["model"]["accuracy"] - out["rule_on_belief"]["accuracy"]
    out["sample_disagreement"] = (float(np.mean([r["samples_simulator_vs_static_disagree"] for r in records]))
                                  if n else 0.0)
    return out
