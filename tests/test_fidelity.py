"""Both engines at their defaults against the static-equilibrium oracle, on the calibration suites
(bench/suites.py): tilted observations conditioned, bridges, several blocks per level, blocks on their
sides; and the rest rule at a knife edge. The full calibration is ``python -m bench.fidelity``."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from bench import suites
from stackcause.backends import create_backend
from stackcause.conditioning import condition_observation
from stackcause.physics import SimSettings

from .scenes import column, cube_scene, staircase

ENGINES = ("mujoco", "pybullet")
CLEAR = 0.02  # held to the oracle where |margin| / width exceeds this


@pytest.fixture(scope="module", params=ENGINES)
def backend(request):
    with create_backend(request.param) as b:
        yield b


def verdicts(backend, towers):
    return [bool(backend.simulate(t.scene, t.poses[None], SimSettings()).fell[0]) for t in towers]


@lru_cache(maxsize=None)
def suite(name: str, count: int, seed: int = 3) -> tuple:
    """A small calibration suite, built once for both engines."""
    return tuple(suites.SUITES[name](count, seed))


def assert_as_the_oracle_says(backend, rows):
    rows = [r for r in rows if abs(r.relative_margin) >= CLEAR]
    assert rows, "the suite has no tower clear of the limit"
    fell = verdicts(backend, [r.tower for r in rows])
    wrong = [(r.label, round(r.relative_margin, 3)) for r, f in zip(rows, fell) if f == r.stands]
    assert not wrong, f"{backend.name} disagrees with the oracle on {wrong}"


@pytest.fixture(scope="session")
def tilted_towers():
    rng = np.random.default_rng(11)
    base = [r for r in suite("columns", 8, 5) if abs(r.relative_margin) >= CLEAR][:4]
    out = []
    for tilt in (0.001, 0.01, 0.1, 0.5, 1.0, 2.0):
        for row in base:
            observed = suites.tilt_observation(row.tower, tilt, rng)
            conditioned = condition_observation(observed).tower
            out.append((tilt, row, conditioned))
    return out


def test_tilted_observations_are_judged_as_the_oracle_judges_them_once_conditioned(backend, tilted_towers):
    fell = verdicts(backend, [t for _, _, t in tilted_towers])
    wrong = [(tilt, row.label) for (tilt, row, _), f in zip(tilted_towers, fell) if f == row.stands]
    assert not wrong


def test_bridges_stand_and_fall_as_the_oracle_says(backend):
    assert_as_the_oracle_says(backend, suite("bridges", 3))


def test_several_blocks_on_one_level_stand_and_fall_as_the_oracle_says(backend):
    assert_as_the_oracle_says(backend, suite("levels", 3))


def test_blocks_on_their_sides_and_mixed_frictions_stand_and_fall_as_the_oracle_says(backend):
    assert_as_the_oracle_says(backend, suite("sides", 4) + suite("frictions", 4))


def test_a_block_whose_centre_of_mass_is_on_its_supports_edge_is_not_called_stood_while_it_tips(backend):
    # the top cube's centre of mass exactly over the edge: an unstable equilibrium that tips slowly.
    # Whatever the engine's rounding makes of it, it must not be called "stood" while still turning.
    scene = cube_scene(2)
    xy = np.zeros((2, 2))
    xy[1, 0] = 0.025
    settings = SimSettings(record_final_poses=True)
    out = backend.simulate(scene, column(scene, xy)[None], settings)
    if not out.fell[0]:
        longer = backend.simulate(scene, column(scene, xy)[None], SimSettings(settle_time_s=1.5, horizon_s=3.0))
        assert not longer.fell[0], f"called stood at {out.sim_time_s[0]:.2f} s, fell later"


def test_the_rest_rule_still_calls_a_resting_tower_stood_at_the_settle_time(backend):
    scene = cube_scene(5)
    xy = staircase(scene, np.array([(1.0, 0.0)] * 4), 0.005)
    out = backend.simulate(scene, column(scene, xy)[None], SimSettings())
    assert not out.fell[0] and out.sim_time_s[0] < 0.3


@pytest.mark.parametrize("gap_m", [1e-6, 3e-6, 3e-5])
def test_microns_between_faces_do_not_topple_a_near_limit_tower(backend, gap_m):
    # the residue of a float round trip or a solver: a 6-cube staircase 5 mm inside its limit
    scene = cube_scene(6)
    poses = column(scene, staircase(scene, np.array([(0.7, 0.7)] * 5), 0.005))
    poses[:, 2] += np.arange(6) * gap_m
    assert not backend.simulate(scene, poses[None], SimSettings()).fell[0]
