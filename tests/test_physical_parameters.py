"""Per-rollout physical parameters (stackcause.physics.RolloutParameters) on both engines.

Each case's outcome flips with the parameter, so an engine that ignored it fails: a beam overhanging its
support held by a counterweight falls when the counterweight is lighter, or when the beam's centre of mass
sits at its overhanging end; a plank leaning on a wall slides down on a slippery table or with slippery
blocks. The rollouts without parameters in the same batch, and the calls before and after, keep the scene's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from stackcause.backends import create_backend
from stackcause.errors import InvalidInput
from stackcause.physics import BlockBody, RolloutParameters, Scene, SimSettings

ENGINES = ["mujoco", "pybullet"]

# A 5 cm cube, a 15 cm beam centred 4 cm to the right (its centre of mass 1.5 cm past the cube's edge), and a
# counterweight 2 cm left of the cube's centre: combined centre of mass 1 cm inside the edge (0.1 kg each).
# With a 0.02 kg counterweight the beam and counterweight's centre of mass is 3 cm out, past the edge.
COUNTERWEIGHT = Scene((BlockBody("base", (0.05, 0.05, 0.05), 0.1, 0.5),
                       BlockBody("beam", (0.15, 0.05, 0.02), 0.1, 0.5),
                       BlockBody("weight", (0.03, 0.05, 0.03), 0.1, 0.5)))
COUNTERWEIGHT_POSES = np.array([[0, 0, 0.025, 0, 0, 0, 1], [0.04, 0, 0.06, 0, 0, 0, 1], [-0.02, 0, 0.085, 0, 0, 0, 1]])


def leaning_plank() -> tuple[Scene, np.ndarray]:
    """A 20 cm plank leaning 20 degrees from vertical on a heavy wall: held by friction at the table (a ladder
    on a smooth wall needs mu >= tan(20 deg) / 2 = 0.18 there)."""
    th = math.radians(20)
    scene = Scene((BlockBody("wall", (0.05, 0.05, 0.2), 2.0, 0.5), BlockBody("plank", (0.01, 0.05, 0.2), 0.05, 0.5)))
    cz = 0.005 * math.sin(th) + 0.1 * math.cos(th)
    cx = 0.025 + 0.005 * math.cos(th) + 0.1 * math.sin(th)
    q = [0, math.sin(-th / 2), 0, math.cos(-th / 2)]
    return scene, np.array([[0, 0, 0.1, 0, 0, 0, 1], [cx, 0, cz, *q]])


@pytest.fixture(scope="module", params=ENGINES)
def engine(request):
    with create_backend(request.param) as backend:
        yield backend


def test_a_lighter_counterweight_or_an_offset_centre_of_mass_topples_the_beam(engine):
    assert engine.supports_parameters
    poses = np.repeat(COUNTERWEIGHT_POSES[None], 3, axis=0)
    settings = SimSettings()
    assert not engine.simulate(COUNTERWEIGHT, poses, settings).fell.any()
    masses = np.tile([0.1, 0.1, 0.1], (3, 1))
    masses[1, 2] = 0.02  # the counterweight lighter than the scene says
    np.testing.assert_array_equal(engine.simulate(COUNTERWEIGHT, poses, settings, RolloutParameters(mass_kg=masses)).fell,
                                  [False, True, False])
    com = np.zeros((3, 3, 3))
    com[2, 1, 0] = 0.04  # the beam's centre of mass at its overhanging end
    np.testing.assert_array_equal(engine.simulate(COUNTERWEIGHT, poses, settings, RolloutParameters(com_offset_m=com)).fell,
                                  [False, False, True])
    assert not engine.simulate(COUNTERWEIGHT, poses, settings).fell.any()  # the scene's values again


def test_the_final_poses_are_the_blocks_centres_with_an_offset_centre_of_mass(engine):
    com = np.zeros((1, 3, 3))
    com[0, 2, 1] = 0.01  # sideways, inside the counterweight: it still stands
    out = engine.simulate(COUNTERWEIGHT, COUNTERWEIGHT_POSES[None], SimSettings(record_final_poses=True),
                          RolloutParameters(com_offset_m=com))
    assert not out.fell[0]
    np.testing.assert_allclose(out.final_poses[0, :, :3], COUNTERWEIGHT_POSES[:, :3], atol=5e-4)


def test_a_slippery_table_or_slippery_blocks_let_the_leaning_plank_slide(engine):
    scene, pose = leaning_plank()
    poses = np.repeat(pose[None], 2, axis=0)
    settings = SimSettings()
    assert not engine.simulate(scene, poses, settings).fell.any()
    table = RolloutParameters(table_friction=np.array([0.02, 1.0]))
    np.testing.assert_array_equal(engine.simulate(scene, poses, settings, table).fell, [True, False])
    blocks = RolloutParameters(friction=np.array([[0.02, 0.02], [0.5, 0.5]]))
    np.testing.assert_array_equal(engine.simulate(scene, poses, settings, blocks).fell, [True, False])


def test_parameters_of_the_wrong_shape_or_value_are_refused_by_field(engine):
    poses = COUNTERWEIGHT_POSES[None]
    with pytest.raises(InvalidInput) as err:
        engine.simulate(COUNTERWEIGHT, poses, SimSettings(), RolloutParameters(mass_kg=np.ones((1, 2))))
    assert err.value.field == "parameters.mass_kg"
    with pytest.raises(InvalidInput) as err:
        engine.simulate(COUNTERWEIGHT, poses, SimSettings(), RolloutParameters(friction=-np.ones((1, 3))))
    assert err.value.field == "parameters.friction"


def test_mujoco_loop_driver_agrees_with_the_batch_driver_on_parameters():
    masses = np.tile([0.1, 0.1, 0.1], (2, 1))
    masses[1, 2] = 0.02
    com = np.zeros((2, 3, 3))
    com[0, 1, 0] = 0.01
    params = RolloutParameters(mass_kg=masses, com_offset_m=com)
    poses = np.repeat(COUNTERWEIGHT_POSES[None], 2, axis=0)
    settings = SimSettings(record_final_poses=True)
    with create_backend("mujoco") as batch, create_backend("mujoco", driver="loop") as loop:
        a = batch.simulate(COUNTERWEIGHT, poses, settings, params)
        b = loop.simulate(COUNTERWEIGHT, poses, settings, params)
    np.testing.assert_array_equal(a.fell, b.fell)
    np.testing.assert_allclose(a.final_poses, b.final_poses, atol=1e-9)
