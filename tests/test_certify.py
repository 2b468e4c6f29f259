"""Certified outcomes: what the static-equilibrium oracle settles is not simulated, and never wrong."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stackcause.backends import create_backend
from stackcause.coordinator.certify import CERTIFY_BOUND, CertifyingPlan, certify
from stackcause.coordinator.local import run_plan
from stackcause.coordinator.plans import RolloutJob, StabilityPlan
from stackcause.coordinator.queries import PLANNERS
from stackcause.coordinator.requests import Limits, parse_stability
from stackcause.noise import SensorNoise, sample_true_states
from stackcause.physics import SimSettings
from stackcause.tower import load_tower

from .towers import column

ENGINES = ("mujoco", "pybullet")


@pytest.fixture(scope="module", params=ENGINES)
def backend(request):
    with create_backend(request.param) as b:
        yield b


def job_of(tower, poses, settings=SimSettings()):
    return RolloutJob(0, tower.scene, poses, settings)


def test_certified_outcomes_never_disagree_with_the_engine(backend):
    # noisy near-limit columns: states on both sides of the limit and far from it
    towers = [column([0, 0.01, 0.018, 0.012, 0.0]), column([0, 0.02, 0.04]), column([0, 0.015, 0.0, -0.015]),
              column([0.0] * 6)]
    certified = disagree = 0
    for k, tower in enumerate(towers):
        poses = sample_true_states(tower.poses, tower.sizes, SensorNoise.isotropic(0.006, 0.05), k, np.arange(60))
        verdict, _ = certify(job_of(tower, poses))
        known = verdict >= 0
        fell = backend.simulate(tower.scene, poses[known], SimSettings()).fell
        certified += int(known.sum())
        disagree += int(np.sum(fell != (verdict[known] == 0)))
    assert certified > 100 and disagree == 0


def test_bridges_and_blocks_side_by_side_are_simulated(examples_dir):
    bridge = load_tower(examples_dir / "bridge.json")
    verdict, _ = certify(job_of(bridge, bridge.poses[None]))
    assert verdict.tolist() == [-1]


def test_states_near_the_limit_are_simulated():
    # a top cube 1 mm (2% of the width) inside its support's edge: within the bound, so simulated
    near = column([0, 0.024])
    verdict, _ = certify(job_of(near, near.poses[None]))
    assert verdict.tolist() == [-1]
    clear = column([0, 0.020])  # 5 mm inside: 10% of the width, beyond the bound
    assert certify(job_of(clear, clear.poses[None]))[0].tolist() == [1]
    assert CERTIFY_BOUND == pytest.approx(0.05)


def test_a_certified_fall_names_the_blocks_the_rule_says_fall(examples_dir, backend):
    tower = load_tower(examples_dir / "toppling.json")
    verdict, out = certify(job_of(tower, tower.poses[None]))
    assert verdict.tolist() == [0]
    sim = backend.simulate(tower.scene, tower.poses[None], SimSettings())
    assert sim.fell[0]
    # the certified falling blocks are among those the engine lets fall
    assert not np.any(out.block_fell[0] & ~sim.block_fell[0])
    assert out.block_fell[0].any()


@pytest.mark.parametrize("tower_file", ["tower5.json", "leaning3.json"])
def test_a_certified_placement_decides_as_the_physics_only_one(examples_dir, tower_file, backend):
    tower = json.loads((examples_dir / tower_file).read_text())
    block = json.loads((examples_dir / "block.json").read_text())
    request = {"tower": tower, "block": block, "grid": 5, "samples_per_candidate": 30, "seed": 3,
               "sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002},
               "actuation_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}}
    certified = run_plan(PLANNERS["placement"](dict(request), Limits(), 25), backend)
    physics = run_plan(PLANNERS["placement"]({**request, "physics_only": True}, Limits(), 25), backend)
    for key in ("chosen", "cleared", "p_stable", "ci"):
        assert certified[key] == physics[key], key
    assert [c["p"] for c in certified["grid"]["candidates"]] == [c["p"] for c in physics["grid"]["candidates"]]
    cert = certified["certification"]
    assert cert["certified"] > 0 and certified["rollouts_simulated"] == cert["simulated"]
    assert certified["rollouts_simulated"] < physics["rollouts_simulated"]
    assert "certification" not in physics


def test_a_certified_stability_query_gives_the_physics_only_estimate(backend):
    request = {"tower": column([0, 0.01, 0.018, 0.012, 0.0]).to_dict(), "samples": 200, "seed": 5,
               "sensor_noise": {"sigma_x_m": 0.004, "sigma_y_m": 0.004}}
    certified = run_plan(PLANNERS["stability"](dict(request), Limits(), 25), backend)
    physics = run_plan(PLANNERS["stability"]({**request, "physics_only": True}, Limits(), 25), backend)
    assert certified["p_stable"] == physics["p_stable"] and certified["stood"] == physics["stood"]
    assert certified["certification"]["certified"] + certified["certification"]["simulated"] == 200


def test_stability_reports_which_blocks_fell_as_physics_does(examples_dir, backend):
    # Which blocks a collapse takes with it is not static: a stability query has its stands certified, its
    # falls simulated, so its per-block fall probabilities are the physics-only ones.
    tower = json.loads((examples_dir / "toppling.json").read_text())
    request = {"tower": tower, "samples": 60, "seed": 2, "sensor_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}}
    certified = run_plan(PLANNERS["stability"](dict(request), Limits(), 25), backend)
    physics = run_plan(PLANNERS["stability"]({**request, "physics_only": True}, Limits(), 25), backend)
    assert certified["blocks"] == physics["blocks"] and certified["p_stable"] == physics["p_stable"]
    assert certified["certification"]["outcomes"] == "stood only"
    assert certified["certification"]["simulated"] >= 60 - certified["stood"] > 0  # every fall was simulated


def test_jobs_that_record_final_poses_are_always_simulated(backend):
    request = parse_stability({"tower": column([0, 0.0]).to_dict(), "samples": 30,
                               "sensor_noise": {"sigma_x_m": 0.001, "sigma_y_m": 0.001},
                               "settings": {"record_final_poses": True}}, Limits())
    plan = CertifyingPlan(StabilityPlan(request))
    answer = run_plan(plan, backend)
    assert answer["certification"]["certified"] == 0 and answer["certification"]["simulated"] == 30
