"""The information limit of the stability-prediction protocol, and the static-rule predictors beside the model.

**Bayes-optimal prediction.** The prediction towers are drawn by :func:`.model.draw_tower`: n blocks (seen),
yaws, heights and masses (seen exactly), the base at the origin, per-level offsets d uniform in the box
``[-offset_m, offset_m]^D`` (D = 2(n - 1)) then scaled by the factor that makes the static margin a target
drawn uniformly in ``predict_margin_m``. The tower therefore depends on d through its direction only, and the
generator's prior density of the offsets x = r u (|u| = 1) is, up to a constant for the seen n,

    p(x) ∝ rho_max(u)^D * r^-(D-1) * |dm/dr| * 1[m(x) in predict_margin_m]

where rho_max(u) = offset_m / max_k |u_k| is how far the box reaches along u (the density of the direction
of a uniform point in the box), m the static margin and dm/dr its slope along the ray (the change of
variables from the uniform target to r). The observation adds N(0, sigma^2) to every block's x and y. The
posterior P(stands | z) is estimated by importance sampling: the blocks above the base drawn from
N(z_k, sigma^2) (the likelihood, so the weights are the prior density), the base at the origin, "stands" as
the static rule on the true tower (which the worlds follow on these towers: 97-100 of 100). The Bayes
predictor's expected accuracy is E[max(P, 1 - P)] and its expected Brier E[P (1 - P)], averaged over the
protocol's towers; no predictor of the observation can do better on average.

Approximations, stated: dm/dr by a finite difference; the margin of a state below zero is the closed form's
(:func:`stackcause.equilibrium.tree_margins_batch`, the mitre distance, which near a corner can differ from
the linear program's margin that the generator's bisection used); the margin is taken as decreasing along
each ray (the bisection's crossing is then the only one).

**The static rule in place of the simulator.** The model's own belief (its prior over the tower, flat or
learned, and the same counter-based samples as the model's stability query of the same seed) judged by the
static rule instead of rollouts: P = share of samples whose static margin is positive.

**The calibrated static rule.** P = sigmoid(a * observed margin + b), two parameters fitted by maximum
likelihood on a separate set of towers of the same population (their own streams), labelled by the static
rule on the true tower; no rollouts.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from stackcause import equilibrium
from stackcause.noise import SensorNoise, TowerPrior, normals
from stackcause.tower import Tower

from .model import EvalConfig, draw_tower, observe

BAYES_STREAM = "evaluation/bayes"
CALIBRATION_TOWER_STREAM = "evaluation/calibration-tower"
CALIBRATION_SENSOR_STREAM = "evaluation/calibration-sensor"
BAYES_SAMPLES = 4000
SLOPE_STEP = 1e-4  # relative step of the finite difference along the ray


def margins_of(tower: Tower, xy: np.ndarray) -> np.ndarray:
    """Static margins (R,) of ``tower`` with its blocks' x, y set to ``xy`` (R, n, 2), flat and stacked as
    observed; -inf where a block misses the one below (not a column), as the generator counts it."""
    poses = np.broadcast_to(tower.poses, (len(xy),) + tower.poses.shape).copy()
    poses[..., 0:2] = xy
    m = equilibrium.tree_margins_batch(tower.sizes, tower.masses, poses)
    return np.where(m.tree & np.isfinite(m.margin_m), m.margin_m, -np.inf)


def log_prior(cfg: EvalConfig, tower: Tower, xy: np.ndarray, margin: np.ndarray) -> np.ndarray:
    """log p(x) of the generator, up to a constant for the tower's n (module docstring); -inf off its support."""
    lo, hi = cfg.predict_margin_m
    offsets = np.diff(np.concatenate([np.zeros((len(xy), 1, 2)), xy], axis=1), axis=1)[:, 1:]  # (R, n-1, 2)
    x = offsets.reshape(len(xy), -1)
    dim = x.shape[1]
    r = np.linalg.norm(x, axis=1)
    u = x / np.maximum(r, 1e-300)[:, None]
    rho_max = cfg.offset_m / np.max(np.abs(u), axis=1)
    step = SLOPE_STEP * np.maximum(r, 1e-9)
    moved = xy.copy()
    moved[:, 1:, :] = np.cumsum((offsets * (1 + step / np.maximum(r, 1e-300))[:, None, None]), axis=1)
    with np.errstate(invalid="ignore"):  # -inf - -inf where both states are off the generator's support
        slope = (margins_of(tower, moved) - margin) / step
    ok = (margin >= lo) & (margin <= hi) & (slope < 0) & (r > 0) & np.isfinite(slope)
    out = np.full(len(xy), -np.inf)
    out[ok] = dim * np.log(rho_max[ok]) - (dim - 1) * np.log(r[ok]) + np.log(-slope[ok])
    return out


def bayes_probability(cfg: EvalConfig, observed: Tower, sigma_m: float, index: int,
                      samples: int = BAYES_SAMPLES) -> dict[str, float]:
    """P(stands | z) under the generator's prior for one observed prediction tower (importance sampling)."""
    n = observed.n_blocks
    if n < 2:
        return {"p": 1.0, "ess": float(samples)}
    z = observed.poses[:, 0:2]
    eps = normals(cfg.seed, BAYES_STREAM, index * samples + np.arange(samples), 2 * (n - 1)).reshape(samples, n - 1, 2)
    xy = np.zeros((samples, n, 2))
    xy[:, 1:] = z[None, 1:] + sigma_m * eps  # the base at the origin, as the generator puts it
    margin = margins_of(observed, xy)
    logw = log_prior(cfg, observed, xy, margin)
    if not np.isfinite(logw).any():
        return {"p": float("nan"), "ess": 0.0}
    w = np.exp(logw - logw.max())
    p = float(np.sum(w * (margin > 0)) / np.sum(w))
    return {"p": p, "ess": float(w.sum() ** 2 / np.sum(w ** 2))}


def static_belief_probability(observed: Tower, sigma_m: float, seed: int, samples: int,
                              prior: TowerPrior | None = None) -> float:
    """The model's belief (``prior``: its prior over the tower, flat by default) judged by the static rule:
    the share of its samples (the stability query's own, for the same seed) whose static margin is positive."""
    idx = np.arange(samples)
    poses = (prior or TowerPrior()).sample(observed.poses, observed.sizes, SensorNoise.isotropic(sigma_m), seed, idx)
    m = equilibrium.tree_margins_batch(observed.sizes, observed.masses, poses)
    return float(np.mean(m.tree & (np.nan_to_num(m.margin_m, nan=-1.0) > 0)))


@dataclass(frozen=True)
class CalibratedRule:
    """P(stands) = sigmoid(a * observed static margin (m) + b)."""

    a: float
    b: float
    towers: int

    def probability(self, observed_margin: float | None) -> float:
        m = -1.0 if observed_margin is None else float(observed_margin)
        return float(1.0 / (1.0 + math.exp(-(self.a * m + self.b))))

    def to_dict(self) -> dict[str, Any]:
        return {"a_per_m": self.a, "b": self.b, "towers": self.towers}


def fit_logistic(x: np.ndarray, y: np.ndarray, iterations: int = 50) -> tuple[float, float]:
    """Maximum-likelihood (a, b) of P(y) = sigmoid(a x + b) by Newton's method (a tiny ridge keeps it finite)."""
    scale = float(np.std(x)) or 1.0
    xs = np.asarray(x, dtype=float) / scale
    X = np.stack([xs, np.ones_like(xs)], axis=1)
    beta = np.zeros(2)
    for _ in range(iterations):
        with np.errstate(over="ignore"):
            p = 1.0 / (1.0 + np.exp(-(X @ beta)))
        grad = X.T @ (np.asarray(y, dtype=float) - p) - 1e-6 * beta
        hess = (X * (p * (1 - p))[:, None]).T @ X + 1e-6 * np.eye(2)
        delta = np.linalg.solve(hess, grad)
        beta += delta
        if np.max(np.abs(delta)) < 1e-10:
            break
    return float(beta[0] / scale), float(beta[1])


def calibrate_static_rule(cfg: EvalConfig, sigma_m: float, towers: int = 100) -> CalibratedRule:
    """Fit the calibrated static rule on ``towers`` towers of the prediction population (their own streams)."""
    xs, ys = [], []
    for i in range(towers):
        tower = draw_tower(cfg, CALIBRATION_TOWER_STREAM, i, cfg.predict_margin_m)
        seen = observe(dataclasses.replace(cfg, sensor_sigma_m=sigma_m), tower, i, 0, stream=CALIBRATION_SENSOR_STREAM)
        m = equilibrium.static_margin(seen)
        xs.append(-0.03 if m is None else float(m))
        ys.append(equilibrium.static_margin(tower) > 0)
    a, b = fit_logistic(np.array(xs), np.array(ys))
    return CalibratedRule(a, b, towers)
