"""The prior over the true tower (stackcause.noise.TowerPrior): flat by default, Gaussian columns learned
from observed towers, and the belief it gives through a stability query."""

from __future__ import annotations

import numpy as np
import pytest

from stackcause.coordinator.requests import Limits, parse_stability
from stackcause.errors import InvalidInput
from stackcause.noise import SensorNoise, TowerPrior, sample_true_states


def column(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = len(xy)
    poses = np.zeros((n, 7))
    poses[:, :2] = xy
    poses[:, 2] = 0.025 + 0.05 * np.arange(n)
    poses[:, 6] = 1.0
    return poses, np.full((n, 3), 0.05)


def test_learning_takes_the_sensor_noise_out_of_the_spreads():
    rng = np.random.default_rng(0)
    towers = []
    for _ in range(400):
        n = int(rng.integers(3, 6))
        true = np.cumsum(np.vstack([rng.normal(0.01, 0.002, (1, 2)), rng.normal(0, 0.004, (n - 1, 2))]), axis=0)
        towers.append(true + rng.normal(0, 0.002, true.shape))
    prior = TowerPrior.learn(towers, sensor_sigma_m=0.002)
    assert prior.kind == "gaussian"
    assert prior.base_xy_m == pytest.approx((0.01, 0.01), abs=4e-4)
    assert prior.base_sigma_m == pytest.approx(0.002, rel=0.15)
    assert prior.level_sigma_m == pytest.approx(0.004, rel=0.1)


def test_the_gaussian_belief_is_the_posterior_and_the_flat_one_is_unchanged():
    poses, sizes = column(np.array([[0.003, -0.002], [0.006, 0.0], [0.004, 0.004]]))
    sensor = SensorNoise.isotropic(0.002)
    idx = np.arange(4000)
    flat = TowerPrior()
    np.testing.assert_array_equal(flat.sample(poses, sizes, sensor, 3, idx[:10]),
                                  sample_true_states(poses, sizes, sensor, 3, idx[:10]))
    # The base is known to within 10 um at the origin: the belief puts it there, whatever was seen.
    prior = TowerPrior("gaussian", (0.0, 0.0), 0.0, 0.005)
    samples = prior.sample(poses, sizes, sensor, 3, idx)
    assert np.abs(samples[:, 0, :2]).max() < 1e-4
    # Block 2 by hand: the 2 x 2 problem of blocks 1 and 2 given the base at 0 (per axis).
    s2, l2 = 0.002 ** 2, 0.005 ** 2
    precision = np.array([[1 / s2 + 2 / l2, -1 / l2], [-1 / l2, 1 / s2 + 1 / l2]])
    mean = np.linalg.solve(precision, poses[1:, :2] / s2)
    cov = np.linalg.inv(precision)
    np.testing.assert_allclose(samples[:, 1:, 0].mean(axis=0), mean[:, 0], atol=1e-4)
    np.testing.assert_allclose(np.cov(samples[:, 1:, 0].T), cov, rtol=0.1)
    # Counter-based: a sample is the same in any batch.
    np.testing.assert_array_equal(prior.sample(poses, sizes, sensor, 3, np.array([7, 2]))[0], samples[7])


def test_the_request_field_is_checked_by_name():
    tower = {"blocks": [{"name": "a", "size": [0.05, 0.05, 0.05], "mass": 0.1, "position": [0, 0, 0.025]}]}
    req = parse_stability({"tower": tower, "tower_prior": {"base_xy_m": [0, 0], "base_sigma_m": 0.001,
                                                           "level_sigma_m": 0.004}}, Limits())
    assert req.tower_prior.kind == "gaussian" and req.tower_prior.level_sigma_m == 0.004
    assert parse_stability({"tower": tower}, Limits()).tower_prior.is_flat
    with pytest.raises(InvalidInput) as err:
        parse_stability({"tower": tower, "tower_prior": {"base_sigma_m": 0.001}}, Limits())
    assert err.value.field == "tower_prior.level_sigma_m"
    with pytest.raises(InvalidInput) as err:
        parse_stability({"tower": tower, "tower_prior": {"kind": "learned-somehow"}}, Limits())
    assert err.value.field == "tower_prior.kind"
