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


# --- the prior: tower format, API, streams, the farm ----------------------------------------------------

COUNTERWEIGHT_TOWER = {"blocks": [
    {"name": "base", "size": [0.05, 0.05, 0.05], "mass": 0.1, "position": [0, 0, 0.025]},
    {"name": "beam", "size": [0.15, 0.05, 0.02], "mass": 0.1, "position": [0.04, 0, 0.06]},
    {"name": "weight", "size": [0.03, 0.05, 0.03], "mass": 0.1, "position": [-0.02, 0, 0.085],
     "uncertainty": {"mass_rel_sigma": 1.0}}]}


def test_the_tower_format_carries_the_prior_and_names_bad_fields():
    import json
    from pathlib import Path

    import jsonschema

    from stackcause.errors import InvalidTower
    from stackcause.tower import parse_tower

    data = {**COUNTERWEIGHT_TOWER, "table": {"friction": 0.4, "friction_rel_sigma": 0.2}}
    schema = json.loads((Path(__file__).parents[1] / "stackcause/schema/tower.schema.json").read_text())
    jsonschema.validate(data, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**data, "table": {"friction": 0.4, "mu": 1}}, schema)
    tower = parse_tower(data)
    prior = tower.physical_prior
    assert prior.blocks[2].mass_rel_sigma == 1.0 and prior.blocks[0].is_zero
    assert prior.table_friction == 0.4 and prior.table_friction_rel_sigma == 0.2
    assert parse_tower(tower.to_dict()) == tower  # the prior survives the round trip
    assert parse_tower(tower.with_poses(tower.poses).to_dict()).physical_prior == prior
    bad = {"blocks": [{**COUNTERWEIGHT_TOWER["blocks"][0], "uncertainty": {"mass_rel_sigma": 2}}]}
    with pytest.raises(InvalidInput) as err:
        parse_tower(bad)
    assert err.value.field == "tower.blocks[0].uncertainty.mass_rel_sigma"
    with pytest.raises(InvalidTower) as err:
        parse_tower({**COUNTERWEIGHT_TOWER, "table": {"mu": 1}})
    assert err.value.field == "tower.table.mu"


def test_draws_are_counter_based_per_sample_and_stream():
    from stackcause.noise import BlockUncertainty, PhysicalPrior

    prior = PhysicalPrior((BlockUncertainty(0.2, 0.3, 0.002),) * 3, table_friction=0.5, table_friction_rel_sigma=0.1)
    masses, frictions, sizes = np.array([0.1, 0.2, 0.3]), np.array([0.5, 0.5, 0.8]), np.full((3, 3), 0.05)
    whole = prior.draw(7, np.arange(6), masses, frictions, sizes)
    part = prior.draw(7, np.array([4, 2]), masses, frictions, sizes)
    for name in whole.FIELDS:
        np.testing.assert_array_equal(getattr(part, name), getattr(whole, name)[[4, 2]])
    assert (whole.mass_kg > 0).all() and np.abs(whole.com_offset_m).max() <= 0.4 * 0.05
    # each variable has its own stream: the masses do not move when the friction prior changes
    other = PhysicalPrior((BlockUncertainty(0.2, 0.0, 0.0),) * 3).draw(7, np.arange(6), masses, frictions, sizes)
    np.testing.assert_array_equal(other.mass_kg, whole.mass_kg)
    assert other.friction is None and other.com_offset_m is None and other.table_friction is None
    assert PhysicalPrior((BlockUncertainty(),) * 3).draw(7, np.arange(6), masses, frictions, sizes) is None


@pytest.mark.farm
def test_a_stability_query_over_uncertain_masses_on_the_farm_matches_the_in_process_reference():
    from stackcause.client import Client
    from stackcause.coordinator.embedded import EmbeddedFarm
    from stackcause.coordinator.local import run_plan
    from stackcause.coordinator.plans import StabilityPlan
    from stackcause.coordinator.requests import Limits, parse_stability
    from stackcause.errors import StackcauseError

    request = {"tower": COUNTERWEIGHT_TOWER, "samples": 30, "seed": 4,
               "sensor_noise": {"sigma_x_m": 0.0, "sigma_y_m": 0.0, "sigma_yaw_rad": 0.0}}
    with create_backend("mujoco") as engine:
        local = run_plan(StabilityPlan(parse_stability(request, Limits())), engine)
    with EmbeddedFarm(workers=2, backend="mujoco") as farm, Client(farm.endpoint) as client:
        remote = client.stability(COUNTERWEIGHT_TOWER, samples=30, seed=4, sensor_sigma_m=0.0)
        plain = client.stability(COUNTERWEIGHT_TOWER, samples=30, seed=4, sensor_sigma_m=0.0,
                                 physical={"mass_rel_sigma": 0.0})
        with pytest.raises(StackcauseError) as err:  # a placement would ignore the prior: refused instead
            client.placement(COUNTERWEIGHT_TOWER, {"size": [0.03, 0.03, 0.03], "mass": 0.05}, grid=2,
                             samples_per_candidate=5)
    assert "uncertainty" in str(err.value)
    # The beam and weight's centre of mass passes the cube's edge when the weight is under 1/30 kg:
    # P(0.1 kg * exp(N(0, 1)) < 1/30 kg) = P(N < -1.10) = 0.14.
    assert not remote["deterministic"] and 0.6 < remote["p_stable"] < 0.97
    assert remote["p_stable"] == local["p_stable"] and remote["stood"] == local["stood"]
    assert remote["physical"]["blocks"][2]["mass_rel_sigma"] == 1.0
    assert plain["deterministic"] and plain["p_stable"] == 1.0  # the request's prior replaces the file's


@pytest.mark.farm
def test_an_ensemble_runs_the_same_samples_on_both_engines_and_reports_where_they_disagree():
    from stackcause.client import Client
    from stackcause.coordinator.embedded import EmbeddedFarm
    from stackcause.ensemble import compare

    kw = dict(samples=12, seed=2, sensor_sigma_m=0.002, physical={"mass_rel_sigma": 1.0})
    with EmbeddedFarm(workers=1, backend="mujoco") as farm, Client(farm.endpoint) as client:
        farm.add_worker(backend="pybullet")
        assert farm.service.wait_for_workers(1, "pybullet", timeout_s=60)
        out = client.stability_ensemble(COUNTERWEIGHT_TOWER, ["mujoco", "pybullet"], **kw)
        alone = {b: client.stability(COUNTERWEIGHT_TOWER, backend=b, report_outcomes=True, physics_only=True, **kw)
                 for b in ("mujoco", "pybullet")}
    assert set(out["backends"]) == {"mujoco", "pybullet"} and out["samples"] == 12
    (pair,) = out["disagreement"]
    assert pair["agree"] + pair["only_first_fell"] + pair["only_second_fell"] == 12
    for b, ans in alone.items():  # the ensemble's members are the plain queries of the same seed
        assert out["backends"][b]["stood"] == 12 - len(ans["fell_samples"]) == out["answers"][b]["stood"]
        assert ans["rollouts"] == 12
    # the light-weight samples fall on both engines: the same samples, so mostly the same verdicts
    assert set(alone["mujoco"]["fell_samples"]) & set(alone["pybullet"]["fell_samples"])
    assert out["disagreeing_samples"] == len(set(alone["mujoco"]["fell_samples"]) ^ set(alone["pybullet"]["fell_samples"]))
    with pytest.raises(ValueError, match="same samples"):
        compare({"x": {**alone["mujoco"], "seed": 3}, "y": alone["pybullet"]})


# --- physical parameters as explanation variables (coordinator/explain) ----------------------------------


def _explain(engine, episode: dict, **request):
    from stackcause.coordinator.explain import ExplainPlan, parse_explain
    from stackcause.coordinator.local import run_plan
    from stackcause.coordinator.requests import Limits

    req = {"episode": episode, "samples": 160, "contrast_samples": 60, "grid": 0, "flip_top": 1, "flip_rounds": 3,
           "seed": 1, **request}
    return run_plan(ExplainPlan(parse_explain(req, Limits())), engine)


def test_explain_names_the_lighter_counterweight_a_planted_physical_cause(engine):
    from bench.planted import physical_episode, physical_worlds

    p = physical_episode("mass", 0.5)
    assert physical_worlds(p, engine) == {"planted_fell": True, "nominal_fell": False}
    answer = _explain(engine, p.episode)
    assert answer["top_cause"] == "mass:cw"
    top = answer["causes"][0]
    assert top["pn"]["value"] >= 0.9 and top["value"]["ratio"]["ci"][1] < 1.0  # lighter than assumed
    assert "'cw' was lighter than assumed" in answer["summary"]
    names = {c["variable"] for c in answer["causes"]}
    assert {"mass:placed", "friction:plank", "table-friction"} <= names  # the other uncertain parameters
    ranked = {c["variable"]: c for c in answer["causes"]}
    assert ranked["table-friction"]["pn"]["value"] <= 0.1 and ranked["friction:plank"]["pn"]["value"] <= 0.1
    flip = top["flip"]["flips_at_ratio"]["median"]
    assert 0.5 < flip < 0.8  # the static break-even is 0.625 x the nominal


def test_explain_names_an_offset_centre_of_mass():
    from bench.planted import physical_episode

    p = physical_episode("com", 1.0)
    with create_backend("mujoco") as engine:
        answer = _explain(engine, p.episode)
    assert answer["top_cause"] == "com:cw"
    assert answer["causes"][0]["value"]["mean"][0] > 0.01  # abducted towards +x, the plank's long side


def test_physical_variables_are_listed_only_where_the_prior_is_uncertain_and_redecide_is_refused():
    from bench.planted import physical_episode
    from stackcause.coordinator.episodes import parse_episode
    from stackcause.coordinator.explain import parse_explain
    from stackcause.coordinator.explain.model import variable_names
    from stackcause.coordinator.requests import Limits

    p = physical_episode("mass", 0.5)
    names = variable_names(parse_episode(p.episode, Limits()))
    assert [n for n in names if ":" in n and n.split(":")[0] in ("mass", "friction", "com")] == \
        ["friction:plank", "mass:cw", "mass:placed"]
    assert "table-friction" in names and "com:cw" not in names
    with pytest.raises(InvalidInput) as err:
        parse_explain({"episode": p.episode, "redecide": {}}, Limits())
    assert err.value.field == "redecide"


def test_explain_with_physical_variables_does_not_depend_on_how_jobs_are_cut():
    from bench.planted import physical_episode
    from stackcause.coordinator.explain import ExplainPlan, parse_explain
    from stackcause.coordinator.local import run_plan
    from stackcause.coordinator.requests import Limits

    p = physical_episode("mass", 0.5)
    req = parse_explain({"episode": p.episode, "samples": 60, "contrast_samples": 40, "grid": 0, "flip_top": 1,
                         "flip_rounds": 2, "seed": 3}, Limits())
    with create_backend("mujoco") as engine:
        a = run_plan(ExplainPlan(req, job_rollouts=7), engine)
        b = run_plan(ExplainPlan(req, job_rollouts=64), engine)
    a.pop("elapsed_s", None), b.pop("elapsed_s", None)
    assert a == b
