"""What both physics backends must get right, checked on each (real engines).

The reference is the static centre-of-mass rule (stackcause.equilibrium); towers
are chosen with a margin of at least ~5% of the block width on the side they
should fall, since engines legitimately differ inside that band.
"""

from __future__ import annotations

import numpy as np
import pytest

from stackcause.backends import create_backend
from stackcause.noise import SensorNoise, sample_true_states
from stackcause.physics import SimSettings
from stackcause.equilibrium import static_margin
from stackcause.tower import Tower, parse_tower

from .towers import CUBE, aligned, column

BACKENDS = ["mujoco", "pybullet"]
SETTINGS = SimSettings()


@pytest.fixture(scope="module", params=BACKENDS)
def backend(request):
    with create_backend(request.param) as be:
        yield be


def stands(backend, tower: Tower) -> bool:
    out = backend.simulate(tower.scene, tower.poses[None], SETTINGS)
    return not bool(out.fell[0])


def test_a_single_block_stands(backend):
    assert stands(backend, aligned(1))


@pytest.mark.parametrize("n", [5, 10])
def test_aligned_towers_stand_without_noise(backend, n):
    out = backend.simulate(aligned(n).scene, aligned(n).poses[None], SETTINGS)
    assert not out.fell[0]
    assert out.max_displacement_m[0] < 0.002


@pytest.mark.parametrize("fraction, expected", [(0.45, True), (0.55, False)])
def test_two_blocks_with_the_top_offset(backend, fraction, expected):
    assert stands(backend, column([0.0, fraction * CUBE])) is expected


@pytest.mark.parametrize("margin_fraction, expected", [(0.05, True), (-0.05, False)])
def test_three_block_staircase_around_its_limit(backend, margin_fraction, expected):
    # Equal steps s: the two top blocks' COM over the bottom one is 1.5 s; the limit is s = w / 3.
    limit = CUBE / 3
    step = limit - margin_fraction * CUBE / 1.5
    tower = column([0.0, step, 2 * step])
    assert (static_margin(tower) > 0) is expected
    assert stands(backend, tower) is expected


def test_combined_centre_of_mass_outside_a_lower_interface_falls(backend):
    tower = column([0.0, 0.02, 0.04])  # each block alone rests on the one below
    assert static_margin(tower) < 0
    out = backend.simulate(tower.scene, tower.poses[None], SETTINGS)
    assert out.fell[0]
    assert out.block_fell[0, 2] and not out.block_fell[0, 0]


def test_same_poses_give_identical_outcomes_in_any_batch_split(backend):
    tower = column([0.0, 0.012, 0.022, 0.012])
    poses = sample_true_states(tower.poses, tower.sizes, SensorNoise.isotropic(0.008), 3, np.arange(12))
    whole = backend.simulate(tower.scene, poses, SETTINGS)
    parts = [backend.simulate(tower.scene, poses[lo:hi], SETTINGS) for lo, hi in ((7, 12), (0, 3), (3, 7))]
    order = np.r_[7:12, 0:3, 3:7]
    assert np.array_equal(whole.fell[order], np.concatenate([p.fell for p in parts]))
    assert np.array_equal(whole.max_displacement_m[order], np.concatenate([p.max_displacement_m for p in parts]))
    assert 0 < whole.fell.sum() < 12  # a mix, so the comparison means something


def generated_towers(count: int, seed: int = 5) -> list[Tower]:
    """Random columns of mixed block sizes whose static margin is clear of 5% of the width."""
    rng = np.random.default_rng(seed)
    towers: list[Tower] = []
    while len(towers) < count:
        n = int(rng.integers(2, 6))
        blocks, z = [], 0.0
        for k in range(n):
            w = float(rng.choice([0.04, 0.05, 0.06]))
            h = float(rng.choice([0.02, 0.03, 0.05]))
            x = float(rng.normal(0, 0.012)) if k else 0.0
            blocks.append({"name": f"b{k}", "size": [w, w, h], "mass": 0.1 * w * w * h / CUBE**3,
                           "position": [x, 0.0, z + h / 2]})
            z += h
        try:
            tower = parse_tower({"blocks": blocks})
        except Exception:
            continue
        margin = static_margin(tower)
        if margin is not None and abs(margin) > 0.05 * 0.06:
            towers.append(tower)
    return towers


def test_the_engines_agree_with_each_other_and_with_statics_on_generated_towers():
    towers = generated_towers(16)
    verdicts = {}
    for name in BACKENDS:
        with create_backend(name) as be:
            verdicts[name] = [stands(be, t) for t in towers]
    statics = [static_margin(t) > 0 for t in towers]
    assert 0 < sum(statics) < len(statics)
    assert verdicts["mujoco"] == verdicts["pybullet"] == statics


def test_block_fell_marks_the_falling_top_blocks_not_the_bottom(backend):
    tower = column([0.0, 0.0, 0.65 * CUBE, 0.65 * CUBE])  # blocks 2 and 3 overhang block 1 together
    out = backend.simulate(tower.scene, tower.poses[None], SETTINGS)
    assert out.fell[0]
    assert not out.block_fell[0, 0]
    assert out.block_fell[0, 2] and out.block_fell[0, 3]


def test_offset_top_cube_is_called_at_its_first_crossing(backend):
    tower = column([0.0, 0.0, 0.55 * CUBE])
    out = backend.simulate(tower.scene, tower.poses[None], SETTINGS)
    assert out.block_fell[0].tolist() == [False, False, True]
    assert out.max_displacement_m[0] > SETTINGS.fall_displacement_m
    assert out.sim_time_s[0] < SETTINGS.settle_time_s


def test_final_poses_only_when_requested(backend):
    tower = aligned(3)
    poses = tower.poses[None]
    assert backend.simulate(tower.scene, poses, SETTINGS).final_poses is None
    out = backend.simulate(tower.scene, poses, SimSettings(record_final_poses=True))
    assert out.final_poses.shape == (1, 3, 7)
    atol = {"mujoco": 1e-4, "pybullet": 1e-3}[backend.name]  # how still each engine holds a resting column
    np.testing.assert_allclose(out.final_poses[0, :, :3], poses[0, :, :3], atol=atol)
    np.testing.assert_allclose(np.abs(out.final_poses[0, :, 6]), 1.0, atol=atol / 100 if backend.name == "mujoco" else 1e-4)
