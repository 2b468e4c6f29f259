"""The engines' lean per-check code gives bit for bit what the plain form gave (issue 15).

MuJoCo's ``Termination`` (plugins/mujoco_engine.py) is held to ``ReferenceTermination``
(bench/engine_reference.py, the check as it was before issue 15) on towers that stand, tip slowly
(the rest rule's tilt growth), fall early and late, with grace periods, check intervals of one and of
several steps, both drivers, small batches and per-rollout physical parameters: every field of the
outcomes, final poses included, must be equal, not close.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")

from bench.engine_reference import ReferenceTermination, reference_path  # noqa: E402
from stackcause.plugins import mujoco_engine  # noqa: E402
from stackcause.plugins.mujoco_engine import MujocoBackend  # noqa: E402
from stackcause.noise import SensorNoise, sample_true_states  # noqa: E402
from stackcause.physics import RolloutOutcomes, RolloutParameters, SimSettings  # noqa: E402
from stackcause.tower import load_tower, parse_tower  # noqa: E402

from .conftest import REPO  # noqa: E402
from .scenes import column, cube_scene, noisy_poses, staircase, tilted_column  # noqa: E402

FIELDS = ("fell", "block_fell", "max_displacement_m", "max_tilt_deg", "sim_time_s", "final_poses")


def assert_identical(a: RolloutOutcomes, b: RolloutOutcomes) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert np.array_equal(x, y), f"{name} differs in rollouts {np.flatnonzero((x != y).reshape(len(x), -1).any(axis=1))}"


def both(backend: MujocoBackend, scene, poses, settings, parameters=None) -> tuple[RolloutOutcomes, RolloutOutcomes]:
    new = backend.simulate(scene, poses, settings, parameters)
    with reference_path():
        old = backend.simulate(scene, poses, settings, parameters)
    return new, old


def _staircase_cases():
    scene = cube_scene(5)
    near = column(scene, staircase(scene, np.array([1.0, 0.0]), 0.001))  # 1 mm inside the limit: some noisy copies tip
    sensor = SensorNoise.isotropic(0.002)
    sizes = np.array([b.size_m for b in scene.bodies])
    return scene, sample_true_states(near, sizes, sensor, 3, np.arange(60))


SETTINGS = {
    "defaults": SimSettings(record_final_poses=True),
    "no grace": SimSettings(fall_grace_s=0.0, record_final_poses=True),
    "25 ms checks": SimSettings(check_interval_s=0.025, record_final_poses=True),
    "short horizon, one rest check": SimSettings(horizon_s=0.15, rest_checks=1, settle_time_s=0.05),
    "loose growth": SimSettings(rest_tilt_growth_deg=0.5, record_final_poses=True),
}


@pytest.fixture(scope="module")
def backend():
    with MujocoBackend() as b:
        yield b


@pytest.mark.parametrize("settings", list(SETTINGS.values()), ids=list(SETTINGS))
def test_noisy_near_limit_staircase_is_bit_identical(backend, settings):
    scene, poses = _staircase_cases()
    new, old = both(backend, scene, poses, settings)
    assert_identical(new, old)
    if settings is SETTINGS["defaults"]:
        assert 0 < new.fell.sum() < len(poses), "the sample should mix stands and falls"
        assert len(np.unique(new.sim_time_s)) > 3, "rollouts should end at many different checks"


def test_falling_and_tipping_towers_are_bit_identical(backend):
    scene = cube_scene(5)
    settings = SimSettings(record_final_poses=True)
    poses = np.concatenate([
        noisy_poses(scene, 24, sd_m=0.012, seed=3),  # many fall, at different times
        tilted_column(scene, np.zeros((5, 2)), 0.3)[None],  # rocks down: quiet runs restart
        column(scene, staircase(scene, np.array([0.0, 1.0]), 0.0))[None],  # centre of mass on the edge: tips slowly
    ])
    new, old = both(backend, scene, poses, settings)
    assert_identical(new, old)
    assert new.fell.sum() >= 5


@pytest.mark.parametrize("name", ["tower5", "tower10", "mixed", "toppling", "bridge"])
def test_example_towers_under_noise_are_bit_identical(backend, name):
    tower = load_tower(REPO / "examples" / f"{name}.json")
    poses = sample_true_states(tower.poses, tower.sizes, SensorNoise.isotropic(0.003), 7, np.arange(40))
    new, old = both(backend, tower.scene, poses, SimSettings(record_final_poses=True))
    assert_identical(new, old)


def test_twenty_block_column_is_bit_identical(backend):
    tower = parse_tower({"blocks": [{"name": f"b{k}", "size": [0.05] * 3, "mass": 0.1,
                                     "position": [0.0, 0.0, 0.025 + 0.05 * k]} for k in range(20)]})
    poses = sample_true_states(tower.poses, tower.sizes, SensorNoise.isotropic(0.002), 1, np.arange(12))
    new, old = both(backend, tower.scene, poses, SimSettings(record_final_poses=True))
    assert_identical(new, old)


@pytest.mark.parametrize("options", [{"driver": "loop"}, {"max_batch": 7}, {"threads": 2}],
                         ids=["loop driver", "batches of 7", "2 threads"])
def test_other_drivers_and_batchings_are_bit_identical(options):
    scene, poses = _staircase_cases()
    settings = SimSettings(record_final_poses=True)
    with MujocoBackend(**options) as b:
        new, old = both(b, scene, poses[:30], settings)
    assert_identical(new, old)
    with MujocoBackend() as b:  # and the same as the default driver
        assert_identical(new, b.simulate(scene, poses[:30], settings))


def test_rollouts_with_their_own_physical_parameters_are_bit_identical(backend):
    scene, poses = _staircase_cases()
    rng = np.random.default_rng(5)
    r, n = poses.shape[:2]
    params = RolloutParameters(mass_kg=rng.uniform(0.05, 0.2, (r, n)), friction=rng.uniform(0.2, 0.9, (r, n)),
                               com_offset_m=rng.normal(0.0, 0.002, (r, n, 3)), table_friction=rng.uniform(0.3, 1, r))
    new, old = both(backend, scene, poses, SimSettings(record_final_poses=True), params)
    assert_identical(new, old)


def test_the_check_alone_matches_the_reference_row_by_row():
    """Feed both state machines the same states, ids dropping out and coming back (the loop driver's
    pattern), and compare the finished masks at every check and the outcomes at the end."""
    rng = np.random.default_rng(11)
    r, n = 9, 4
    settings = SimSettings(settle_time_s=0.05, rest_checks=2, horizon_s=0.3, fall_grace_s=0.03,
                           record_final_poses=True)
    qpos0 = rng.normal(0.0, 0.01, (r, n, 7))
    qpos0[..., 3:7] /= np.linalg.norm(qpos0[..., 3:7], axis=-1, keepdims=True)
    new = mujoco_engine.Termination(qpos0.reshape(r, -1), n, settings, 0.01)
    old = ReferenceTermination(qpos0.reshape(r, -1), n, settings, 0.01)
    ids = np.arange(r)
    for check in range(1, 40):
        if not ids.size:
            break
        q = qpos0[ids] + rng.normal(0.0, 0.003 * check / 10, (len(ids), n, 7))  # drifting poses, some fall
        q[..., 3:7] /= np.linalg.norm(q[..., 3:7], axis=-1, keepdims=True)
        vel = rng.normal(0.0, 0.002, (len(ids), n, 6)) * (rng.random((len(ids), 1, 1)) < 0.7)
        a = new.check(ids, check, q.reshape(len(ids), -1), vel.reshape(len(ids), -1))
        b = old.check(ids, check, q.reshape(len(ids), -1), vel.reshape(len(ids), -1))
        assert np.array_equal(a, b), check
        ids = ids[~a]
        if check % 3 == 0 and ids.size > 1:  # check a part of them, then the rest, as a caller may
            part = ids[: ids.size // 2]
            q = qpos0[part]
            z = np.zeros((len(part), n * 6))
            assert np.array_equal(new.check(part, check, q.reshape(len(part), -1), z),
                                  old.check(part, check, q.reshape(len(part), -1), z))
    assert_identical(new.outcomes(True), old.outcomes(True))


# --------------------------------------------------------------------------- PyBullet: steps between checks in one call


def test_pybullet_substeps_are_exact_at_the_defaults_and_refused_where_they_would_not_be():
    from stackcause.plugins.pybullet_engine import DEFAULT_TIMESTEP_S, substeps_exact

    assert substeps_exact(20, DEFAULT_TIMESTEP_S)  # 2 kHz, 10 ms checks: the fast path is the one taken
    assert not substeps_exact(1, DEFAULT_TIMESTEP_S)
    assert not substeps_exact(3, 0.1)  # 3 * 0.1 / 3 is not 0.1 in doubles


@pytest.mark.parametrize("options", [{}, {"timestep_s": 1 / 480, "solver_iterations": 100}],
                         ids=["defaults", "480 Hz: 5 and 4 steps between checks"])
def test_pybullet_outcomes_are_bit_identical_to_one_call_per_step(options):
    pytest.importorskip("pybullet")
    from stackcause.plugins.pybullet_engine import PybulletBackend

    scene, poses = _staircase_cases()
    poses = np.concatenate([poses[:10], noisy_poses(scene, 6, sd_m=0.012, seed=3)])  # stands, tips and falls
    settings = SimSettings(record_final_poses=True)
    b = PybulletBackend(**options)
    try:
        new, old = both(b, scene, poses, settings)
        assert_identical(new, old)
        assert 0 < new.fell.sum() < len(poses)
        r, n = 6, poses.shape[1]
        rng = np.random.default_rng(2)
        params = RolloutParameters(mass_kg=rng.uniform(0.05, 0.2, (r, n)), com_offset_m=rng.normal(0, 0.002, (r, n, 3)))
        new, old = both(b, scene, poses[:6], SimSettings(fall_grace_s=0.0, record_final_poses=True), params)
        assert_identical(new, old)
    finally:
        b.close()


def test_the_reference_path_reaches_the_backends_the_registry_creates():
    """The bench times create_backend's backends: the swap must reach the module they run in."""
    from stackcause.backends import create_backend
    from stackcause.plugins import pybullet_engine

    with create_backend("mujoco") as b:
        module = __import__(type(b).__module__, fromlist=["Termination"])
        assert module is mujoco_engine
        with reference_path():
            assert module.Termination is ReferenceTermination
            assert pybullet_engine.STEP_BETWEEN_CHECKS_IN_ONE_CALL is False
        assert module.Termination is not ReferenceTermination


def test_snapping_is_bit_identical_to_the_pair_by_pair_form():
    from bench.engine_reference import reference_snap_to_contact
    from stackcause.plugins.mujoco_engine import snap_to_contact

    rng = np.random.default_rng(4)
    cases = []
    for name in ("tower5", "tower10", "mixed", "bridge", "toppling", "offset_top"):
        tower = load_tower(REPO / "examples" / f"{name}.json")
        poses = np.repeat(np.asarray(tower.poses, dtype=float)[None], 40, axis=0)
        poses[:, :, 2] += rng.choice([0.0, 1e-6, -2e-5, 4e-5, 6e-5, 1e-3], size=poses.shape[:2])  # in and out of 50 um
        poses[:, :, :2] += rng.normal(0.0, 0.004, poses.shape[:2] + (2,))
        half = np.radians(rng.choice([0.0, 0.01, 0.04, 0.2], size=poses.shape[:2])) / 2
        poses[:, :, 3:7] = np.stack([np.sin(half), 0 * half, 0 * half, np.cos(half)], axis=-1)
        cases.append((tower.scene, poses))
    column20 = parse_tower({"blocks": [{"name": f"b{k}", "size": [0.05] * 3, "mass": 0.1,
                                        "position": [0.0, 0.0, 0.025 + 0.05 * k]} for k in range(20)]})
    cases.append((column20.scene, sample_true_states(column20.poses, column20.sizes, SensorNoise.isotropic(0.002), 2,
                                                     np.arange(30))))
    snapped = 0
    for scene, poses in cases:
        for tilt, gap in ((0.05, 5e-5), (0.0, 5e-5), (0.05, 0.0), (0.5, 2e-3)):
            new = snap_to_contact(scene, poses, tilt, gap)
            assert np.array_equal(new, reference_snap_to_contact(scene, poses, tilt, gap))
            snapped += int((new != poses).any(axis=(1, 2)).sum())
    assert snapped > 100, "the cases should snap many towers"


@pytest.mark.parametrize("shape", [(1, 1, 3), (1, 20, 3), (25, 5, 3), (1024, 20, 3)])
def test_numpys_sum_over_three_is_the_left_to_right_sum_the_lean_check_uses(shape):
    """The lean check writes norms and dot products as (a + b) + c (mujoco_engine._sum3); the former check
    used np.linalg.norm / np.sum over an axis of three. Equal only while numpy sums such an axis left to right:
    this pins it, on magnitudes from 1e-9 to 1e3 and both signs, for the shapes the engine sees."""
    from stackcause.plugins.mujoco_engine import _sum3

    rng = np.random.default_rng(shape[0])
    x = rng.normal(size=shape) * 10.0 ** rng.integers(-9, 4, size=shape)
    assert np.array_equal(np.sum(x, axis=-1), _sum3(x[..., 0], x[..., 1], x[..., 2]))
    assert np.array_equal(np.linalg.norm(x, axis=-1), np.sqrt(_sum3(*(x[..., i] * x[..., i] for i in range(3)))))
