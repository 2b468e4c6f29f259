"""Conditioning the placement belief on the observed tower standing (coordinator/evidence.py), on real MuJoCo."""

from __future__ import annotations

import random

import numpy as np
import pytest

from stackcause.coordinator.evidence import GivenStanding, StandingEvidence
from stackcause.coordinator.local import run_plan
from stackcause.coordinator.placement import PlacementPlan, make_placement_plan, parse_placement
from stackcause.coordinator.requests import Limits
from stackcause.backends import create_backend
from stackcause.errors import InvalidInput
from stackcause.noise import SensorNoise, sample_true_states
from stackcause.physics import SimSettings

from .towers import aligned, column

CUBE = {"size": [0.05, 0.05, 0.05], "mass": 0.1, "friction": 0.5}
# Top pair's centre of mass 2.25 cm right of the bottom block's centre: 2.5 mm inside its edge.
NEAR_LIMIT = column([0.0, 0.015, 0.03])
SENSOR = {"sigma_x_m": 0.003, "sigma_y_m": 0.003}


@pytest.fixture(scope="module")
def mujoco():
    with create_backend("mujoco") as be:
        yield be


def request(tower, **kw):
    return {"tower": tower.to_dict(), "block": dict(CUBE), "seed": 5, "sensor_noise": SENSOR,
            "actuation_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002}, **kw}


def run_evidence(evidence: StandingEvidence, backend, shuffle_seed: int | None = None) -> np.ndarray:
    rng = random.Random(shuffle_seed)
    pending = list(evidence.start())
    while pending:
        job = pending.pop(rng.randrange(len(pending)) if shuffle_seed is not None else 0)
        pending.extend(evidence.on_result(job, backend.simulate(job.scene, job.poses, job.settings)))
    assert evidence.done
    return evidence.accepted


def test_accepted_samples_are_the_first_standing_ones_whatever_the_rounds(mujoco):
    noise = SensorNoise.from_dict(SENSOR, "sensor_noise")
    make = lambda job_rollouts: StandingEvidence(NEAR_LIMIT, noise, 5, SimSettings(), wanted=40,
                                                 job_rollouts=job_rollouts)
    reference_plan = make(25)
    reference = run_evidence(reference_plan, mujoco)
    summary = reference_plan.summary()
    assert len(reference) == 40 and summary["samples"] == 40
    assert 0.2 < summary["p_tower_stands"] < 0.95, summary  # the belief really is split
    assert summary["draws"] > 40  # more than one round was needed
    for job_rollouts, shuffle in ((7, 1), (13, 2), (100, None)):
        assert np.array_equal(run_evidence(make(job_rollouts), mujoco, shuffle), reference)
    # Every accepted sample stands on its own, and every skipped index below the last one falls.
    poses = sample_true_states(NEAR_LIMIT.poses, NEAR_LIMIT.sizes, noise, 5, np.arange(reference[-1] + 1))
    fell = mujoco.simulate(NEAR_LIMIT.scene, poses, SimSettings()).fell
    assert np.array_equal(np.flatnonzero(~fell), reference)


def test_too_few_standing_samples_end_at_the_draw_limit(mujoco):
    hopeless = column([0.0, 0.03])  # the top block's centre is past the edge: it always falls
    evidence = StandingEvidence(hopeless, SensorNoise.isotropic(0.001), 0, SimSettings(), wanted=10, max_draws=60)
    assert run_evidence(evidence, mujoco).size == 0
    assert evidence.summary()["draws"] == 60 and evidence.summary()["stood"] == 0


def test_without_sensor_noise_one_rollout_decides(mujoco):
    evidence = StandingEvidence(aligned(3), SensorNoise(), 0, SimSettings(), wanted=30)
    assert np.array_equal(run_evidence(evidence, mujoco), np.arange(30))
    assert evidence.summary()["draws"] == 1


def place(backend, req):
    return run_plan(make_placement_plan(parse_placement(req, Limits())), backend)


def test_conditioning_raises_the_estimate_on_a_tower_that_may_not_stand(mujoco):
    req = request(NEAR_LIMIT, candidates=[[0.0, 0.0]], grid=1, samples_per_candidate=60, exhaustive=True)
    given = place(mujoco, req)
    plain = place(mujoco, {**req, "given_standing": False})
    assert "given_standing" not in plain
    g = given["given_standing"]
    assert g["applied"] and g["samples"] == 60 and g["stood"] >= 60
    # A block at the top face's centre moves the top's centre of mass further out, so (up to the
    # actuation noise) the samples that fall with it include those that fell without it: the plain
    # estimate is held under P(tower stands), the conditioned one is not.
    assert plain["p_stable"] <= g["p_tower_stands"] + 0.05
    assert given["p_stable"] > plain["p_stable"] + 0.1, (given["p_stable"], plain["p_stable"])
    assert given["rollouts_simulated"] == plain["rollouts_simulated"] + g["draws"]


def test_a_tower_that_surely_stands_gives_the_plain_answer(mujoco):
    req = request(aligned(2), grid=3, samples_per_candidate=20, sensor_noise={"sigma_x_m": 0.001, "sigma_y_m": 0.001})
    given = place(mujoco, req)
    plain = place(mujoco, {**req, "given_standing": False})
    assert given["given_standing"]["p_tower_stands"] == 1.0
    assert given["given_standing"]["draws"] == 25  # one round: wanted x 1.25
    for key in ("cleared", "chosen", "grid", "p_stable"):
        assert given[key] == plain[key]


def test_a_tower_the_model_thinks_cannot_stand_is_answered_unconditioned_with_a_note(mujoco):
    req = request(column([0.0, 0.03]), grid=3, samples_per_candidate=10,
                  sensor_noise={"sigma_x_m": 0.0005, "sigma_y_m": 0.0005})
    given = place(mujoco, req)
    plain = place(mujoco, {**req, "given_standing": False})
    assert not given["given_standing"]["applied"] and given["given_standing"]["draws"] == 200
    assert "stood in none of 200 belief samples" in given["note"]
    assert given["chosen"] == plain["chosen"]


def test_conditioned_answer_does_not_depend_on_arrival_order_or_job_size(mujoco):
    req = parse_placement(request(NEAR_LIMIT, grid=3, samples_per_candidate=30), Limits())
    reference = run_plan(make_placement_plan(req), mujoco)
    assert isinstance(make_placement_plan(req), GivenStanding)
    for seed, job_rollouts, lookahead in ((1, 7, 1), (2, 13, 2)):
        plan = make_placement_plan(req, job_rollouts=job_rollouts, lookahead=lookahead)
        rng = random.Random(seed)
        step = plan.start()
        pending, cancelled = [], set()
        while True:
            pending.extend(step.jobs)
            cancelled.update(step.cancel)
            if step.answer is not None:
                answer = {**step.answer, "backend": mujoco.name}
                break
            pending = [j for j in pending if j.key not in cancelled]
            job = pending.pop(rng.randrange(len(pending)))
            step = plan.on_result(job, mujoco.simulate(job.scene, job.poses, job.settings))
        assert answer == reference


def test_plain_plan_still_available_and_flag_is_validated():
    req = parse_placement(request(aligned(2), given_standing=False), Limits())
    assert isinstance(make_placement_plan(req), PlacementPlan)
    with pytest.raises(InvalidInput) as info:
        parse_placement(request(aligned(2), given_standing="yes"), Limits())
    assert info.value.field == "given_standing"
