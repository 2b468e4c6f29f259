"""Counter-based noise streams and physically valid samples of S0."""

import numpy as np
import pytest

from stackcause import geometry, noise
from stackcause.noise import ActuationNoise, SensorNoise, sample_true_states

from .towers import aligned, column


def test_draw_k_does_not_depend_on_batching():
    whole = noise.normals(7, "sensor", np.arange(100), 6)
    parts = np.concatenate([noise.normals(7, "sensor", np.arange(lo, lo + 25), 6) for lo in (75, 0, 50, 25)])
    order = np.concatenate([np.arange(75, 100), np.arange(0, 25), np.arange(50, 75), np.arange(25, 50)])
    assert np.array_equal(whole[order], parts)


def test_draw_j_does_not_depend_on_how_many_are_drawn():
    assert np.array_equal(noise.normals(1, "s", np.arange(5), 3), noise.normals(1, "s", np.arange(5), 9)[:, :3])


def test_streams_and_seeds_are_independent():
    a = noise.normals(1, "sensor", np.arange(2000), 3)
    assert not np.array_equal(a, noise.normals(2, "sensor", np.arange(2000), 3))
    b = noise.normals(1, "actuation", np.arange(2000), 3)
    assert abs(np.corrcoef(a.ravel(), b.ravel())[0, 1]) < 0.05


def test_normals_are_standard_normal():
    x = noise.normals(3, "sensor", np.arange(50_000), 2).ravel()
    assert abs(x.mean()) < 0.02
    assert abs(x.std() - 1) < 0.02
    assert abs(np.mean(np.abs(x) > 1.96) - 0.05) < 0.005


def test_zero_noise_gives_the_observation():
    t = aligned(3)
    s = sample_true_states(t.poses, t.sizes, SensorNoise(), 0, np.arange(4))
    assert np.allclose(s, t.poses[None])


def test_sampled_blocks_rest_on_their_support():
    t = aligned(5)
    s = sample_true_states(t.poses, t.sizes, SensorNoise.isotropic(0.004, 0.05), 11, np.arange(200))
    assert np.allclose(s[:, :, 2], t.poses[None, :, 2])  # still a column: heights unchanged
    # With large noise some blocks miss the one below and drop to whatever is under them.
    s = sample_true_states(t.poses, t.sizes, SensorNoise.isotropic(0.05), 11, np.arange(200))
    hz = geometry.half_height(t.sizes[None], s[..., 3:7])
    bottoms = s[..., 2] - hz
    tops = s[..., 2] + hz
    assert np.all(bottoms >= -1e-12)
    for i in range(1, 5):
        supported = np.zeros(200, bool) | np.isclose(bottoms[:, i], 0.0)
        for j in range(i):
            supported |= np.isclose(bottoms[:, i], tops[:, j])
        assert supported.all()
    assert np.any(bottoms[:, 4] < 0.2 - 1e-9)


def test_sample_indices_select_the_same_states():
    t = column([0, 0.01, 0.0])
    sn = SensorNoise(0.003, 0.002, 0.02)
    all_ = sample_true_states(t.poses, t.sizes, sn, 5, np.arange(40))
    some = sample_true_states(t.poses, t.sizes, sn, 5, np.array([39, 3, 17]))
    assert np.array_equal(all_[[39, 3, 17]], some)


def test_yaw_noise_rotates_about_world_z():
    t = aligned(1)
    s = sample_true_states(t.poses, t.sizes, SensorNoise(0, 0, 0.3), 2, np.arange(50))
    assert np.allclose(s[:, 0, 3:5], 0.0)
    assert np.allclose(np.linalg.norm(s[:, 0, 3:7], axis=1), 1.0)


def test_noise_validation_names_the_field():
    from stackcause.errors import InvalidInput

    with pytest.raises(InvalidInput) as info:
        ActuationNoise.from_dict({"sigma_x_m": -1}, "actuation_noise")
    assert info.value.field == "actuation_noise.sigma_x_m"
    with pytest.raises(InvalidInput) as info:
        SensorNoise.from_dict({"sigma_z_m": 0.1}, "sensor_noise")
    assert info.value.field == "sensor_noise.sigma_z_m"
