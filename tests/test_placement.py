"""Next-best placement: the plan on the real MuJoCo backend, in-process, plus one farm check.

Grids and caps are small so the file runs quickly; the full-size comparison
(11 x 11, cap 100) is in bench/bench_placement.py and docs/placement.md.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from stackcause.coordinator.local import run_plan
from stackcause.coordinator.lattice import in_hull, in_shadow, lattice_hull
from stackcause.coordinator.placement import PlacementPlan, parse_placement
from stackcause.coordinator.stopping import clopper_pearson, judge
from stackcause.coordinator.requests import Limits
from stackcause.backends import create_backend
from stackcause.errors import InvalidInput, LimitExceeded
from stackcause.physics import RolloutOutcomes

from .drivers import run_shuffled
from .towers import aligned, column

CUBE = {"size": [0.05, 0.05, 0.05], "mass": 0.1, "friction": 0.5}
NOISE = {"sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002},
         "actuation_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}}


@pytest.fixture(scope="module")
def mujoco():
    with create_backend("mujoco") as be:
        yield be


def request(tower, **kw):
    return {"tower": tower.to_dict(), "block": dict(CUBE), "seed": 3, **NOISE, **kw}


def place(backend, req):
    return run_plan(PlacementPlan(parse_placement(req, Limits())), backend)


def decision(answer):
    return answer["cleared"], answer["chosen"]


def test_symmetric_tower_places_at_the_centre(mujoco):
    answer = place(mujoco, request(aligned(2), grid=5, samples_per_candidate=30))
    assert answer["cleared"], answer.get("reason")
    ch = answer["chosen"]
    # The cleared set of a symmetric tower is symmetric up to Monte Carlo noise; one
    # candidate more or less on one side moves its centroid by at most one grid step
    # (1 cm) divided by the set's size, so half a step (5 mm) is a safe bound.
    step = 0.05 / 5
    assert abs(ch["u"]) <= step / 2 and abs(ch["v"]) <= step / 2
    assert ch["p_stable"] >= 0.9 and ch["samples"] == 30 and ch["source"] == "centroid"
    assert answer["grid"]["support"] == "b1" and len(answer["grid"]["candidates"]) == 25


def test_offset_top_block_shifts_the_choice_to_counterbalance(mujoco):
    # Top block 2 cm right of the one below: the COM rule says the pair's centre
    # of mass, (0.02 + x) / 2, must stay within 2.5 cm, so x <= 3 cm (u <= +1 cm on
    # the top face) while the top face allows u >= -2.5 cm: stable u in [-2.5, 1],
    # centre -0.75 cm. The choice must move left (counterbalance), not sit at u = 0.
    answer = place(mujoco, request(column([0.0, 0.02]), grid=7, samples_per_candidate=30))
    ch = answer["chosen"]
    assert answer["cleared"]
    assert ch["u"] < -0.004, ch
    assert abs(ch["v"]) < 0.004
    cleared_u = [answer["grid"]["candidates"][c]["u"] for c in answer["cleared"]]
    assert max(cleared_u) <= 0.0105 and min(cleared_u) < -0.01  # noise keeps the edges out


def test_unreachable_threshold_is_reported(mujoco):
    req = request(aligned(2), grid=3, samples_per_candidate=20, threshold=0.99,
                  actuation_noise={"sigma_x_m": 0.03, "sigma_y_m": 0.03})
    answer = place(mujoco, req)
    assert answer["cleared"] == []
    assert "no candidate cleared the threshold 0.99" in answer["reason"]
    assert answer["chosen"]["source"].startswith("candidate")
    best = max(g["p"] for g in answer["grid"]["candidates"])
    assert answer["chosen"]["p_stable"] == best < 0.99
    assert answer["chosen"]["samples"] == 20  # the best candidate is sampled to the cap


def generated_towers():
    rng = np.random.default_rng(11)
    towers = [aligned(3)]
    for n in (2, 3):
        offsets = [0.0] + list(np.round(rng.uniform(-0.012, 0.012, n - 1), 4))
        towers.append(column(offsets))
    return towers


@pytest.mark.parametrize("impute", ["convex", "none"])
def test_adaptive_and_exhaustive_give_the_same_decision(mujoco, impute):
    total_adaptive = total_exhaustive = 0
    for tower in generated_towers():
        req = request(tower, grid=3, samples_per_candidate=40, impute=impute)
        adaptive = place(mujoco, req)
        exhaustive = place(mujoco, {**req, "exhaustive": True})
        assert decision(adaptive) == decision(exhaustive)
        assert exhaustive["impute"] == "none" and exhaustive["outcomes"]["imputed"] == 0
        assert exhaustive["imputation_conflicts"] == 0  # per-sample convexity holds on the full grid
        assert not exhaustive["adaptive"] and all(g["samples"] == 40 for g in exhaustive["grid"]["candidates"])
        # Common random numbers: a candidate that reached the cap has exactly the exhaustive estimate.
        for a, e in zip(adaptive["grid"]["candidates"], exhaustive["grid"]["candidates"]):
            if a["samples"] == 40:
                assert a["p"] == e["p"]
            assert a["cleared"] == e["cleared"]
        total_adaptive += adaptive["rollouts_simulated"]
        total_exhaustive += exhaustive["rollouts_simulated"]
    # At a cap of 40 per-candidate stopping alone saves nothing on a plateau (at alpha 0.01 a
    # candidate needs 44 straight stands to be called above 0.9, so it runs to the cap); imputation
    # does. The savings at the real size are measured in bench/bench_placement.py.
    if impute == "convex":
        assert total_adaptive < total_exhaustive
    else:
        assert total_adaptive <= total_exhaustive


def generated_towers_5x5():
    rng = np.random.default_rng(5)
    towers = [aligned(2), column([0.0, 0.01])]
    for n in (3, 5):
        towers.append(column([0.0] + list(np.round(rng.uniform(-0.008, 0.008, n - 1), 4))))
    return towers


def test_convex_imputation_matches_exhaustive_on_generated_towers(mujoco):
    """Adaptive with imputation against the exhaustive grid, outcome by outcome."""
    sims = exhaustive_sims = imputed = 0
    for tower in generated_towers_5x5():
        req = parse_placement(request(tower, grid=5, samples_per_candidate=40), Limits())
        plan = PlacementPlan(req)
        adaptive = run_plan(plan, mujoco)
        ex_plan = PlacementPlan(parse_placement({**request(tower, grid=5, samples_per_candidate=40),
                                                 "exhaustive": True}, Limits()))
        exhaustive = run_plan(ex_plan, mujoco)
        assert decision(adaptive) == decision(exhaustive)
        assert exhaustive["imputation_conflicts"] == 0
        mask = (plan._known_mat >= 0) & (plan._sim < 0)
        assert (plan._known_mat[mask] == ex_plan._sim[mask]).all()  # every imputed outcome is right
        known = plan._known_mat >= 0
        assert (plan._known_mat[known & ~mask] == ex_plan._sim[known & ~mask]).all()  # CRN: same draws
        assert adaptive["outcomes"]["imputed"] > 0
        assert adaptive["outcomes"]["simulated"] + adaptive["outcomes"]["imputed"] == adaptive["rollouts"] - 40
        sims += adaptive["rollouts_simulated"]
        exhaustive_sims += exhaustive["rollouts_simulated"]
        imputed += int(mask.sum())
    assert sims < exhaustive_sims / 2 and imputed > 0


def run_synthetic(plan, stands):
    """Drive a plan with outcomes from stands(candidate, sample) instead of physics."""
    step = plan.start()
    pending = list(step.jobs)
    simulated = 0
    while step.answer is None:
        job = pending.pop(0)
        fell = np.array([not stands(c, k) for c, lo, hi in job.tag for k in range(lo, hi)])
        simulated += len(fell)
        outcomes = RolloutOutcomes.empty(len(fell), 3)
        outcomes.fell = fell
        step = plan.on_result(job, outcomes)
        pending.extend(step.jobs)
    return step.answer, simulated


def test_non_convex_outcomes_are_reported_and_stop_imputation():
    # A ring: every odd sample falls at the grid's centre only (not convex: stands all around it).
    req = parse_placement(request(aligned(2), grid=5, samples_per_candidate=30), Limits())
    n = 5

    def stands(c, k):
        return not (c < n * n and k % 2 == 1 and c == 12)

    plan = PlacementPlan(req)
    answer, simulated = run_synthetic(plan, stands)
    assert answer["imputation_conflicts"] > 0 and answer["rollouts_simulated"] == simulated
    # A conflicting sample imputes nothing after the conflict is seen: the centre's falls are all simulated.
    assert (plan._sim[12, :plan.cands[12].used][1::2] == 0).all()
    exhaustive, _ = run_synthetic(PlacementPlan(parse_placement({**request(aligned(2), grid=5, samples_per_candidate=30),
                                                                 "exhaustive": True}, Limits())), stands)
    assert exhaustive["imputation_conflicts"] == 15  # the full-grid check: one per odd sample


def test_lattice_convexity_helpers():
    grid = np.array([(i, j) for j in range(5) for i in range(5)])
    square = lattice_hull(np.array([[1, 1], [3, 1], [1, 3], [3, 3], [2, 2]]))
    assert len(square) == 4 and in_hull(square, grid).sum() == 9
    # Fell at (4, 2), stood on the square: only (4, 2)'s far side, which is off this grid.
    assert not in_shadow(square, np.array([4, 2]), grid).any()
    point = lattice_hull(np.array([[0, 0]]))
    assert grid[in_shadow(point, np.array([1, 1]), grid)].tolist() == [[2, 2], [3, 3], [4, 4]]
    segment = lattice_hull(np.array([[0, 2], [2, 2]]))
    assert grid[in_hull(segment, grid)].tolist() == [[0, 2], [1, 2], [2, 2]]
    assert grid[in_shadow(segment, np.array([3, 2]), grid)].tolist() == [[4, 2]]




@pytest.mark.parametrize("impute, grid", [("convex", 3), ("convex", 5), ("none", 3)])
def test_answer_does_not_depend_on_arrival_order_or_job_size(mujoco, impute, grid):
    req = parse_placement(request(column([0.0, 0.008]), grid=grid, samples_per_candidate=30, impute=impute), Limits())
    reference = run_plan(PlacementPlan(req), mujoco)
    for seed, job_rollouts, lookahead in ((1, 7, 1), (2, 13, 2)):
        answer = run_shuffled(PlacementPlan(req, job_rollouts=job_rollouts, lookahead=lookahead), mujoco, seed)
        assert answer == reference


def test_stopping_rule():
    assert judge(10, 10, 100, 0.9, 0.05) is None  # 10 of 10 is not yet evidence of >= 0.9
    assert judge(29, 29, 100, 0.9, 0.05) == "above"  # CP lower bound 0.05 ** (1/29) = 0.902
    assert judge(43, 43, 100, 0.9, 0.01) is None and judge(44, 44, 100, 0.9, 0.01) == "above"  # 0.01 ** (1/44) = 0.9006
    assert judge(5, 10, 100, 0.9, 0.05) == "below"
    assert judge(90, 95, 100, 0.9, 0.05) == "above"  # exact: the cap's estimate cannot drop below
    assert judge(88, 99, 100, 0.9, 0.05) == "below"  # exact: 11 falls, the cap's estimate cannot reach
    lo, hi = clopper_pearson(8, 10, 0.05)
    assert 0.49 < lo < 0.50 and 0.96 < hi < 0.97


@pytest.mark.parametrize(
    "changes, error, field",
    [
        ({"grid": 0}, InvalidInput, "grid"),
        ({"grid": Limits().max_grid + 1}, LimitExceeded, "grid"),
        ({"threshold": 1.5}, InvalidInput, "threshold"),
        ({"threshold": -0.1}, InvalidInput, "threshold"),
        ({"samples_per_candidate": Limits().max_samples_per_candidate + 1}, LimitExceeded, "samples_per_candidate"),
        ({"block": {"size": [0.06, 0.05, 0.05], "mass": 0.1}}, InvalidInput, "block.size"),
        ({"block": {"size": [0.05, 0.05, 0.05]}}, InvalidInput, "block.mass"),
        ({"strategy": "median"}, InvalidInput, "strategy"),
        ({"impute": "linear"}, InvalidInput, "impute"),
        ({"support": "nope"}, InvalidInput, "support"),
        ({"yaws": []}, InvalidInput, "yaws"),
        ({"colour": "red"}, InvalidInput, "colour"),
    ],
)
def test_bad_input_names_the_field(changes, error, field):
    req = {**request(aligned(2)), **changes}
    with pytest.raises(error) as info:
        parse_placement(req, Limits())
    assert info.value.field == field
    if error is LimitExceeded:
        assert info.value.details["limit"] in (Limits().max_grid, Limits().max_samples_per_candidate)


def test_block_too_large_says_the_limit():
    with pytest.raises(InvalidInput) as info:
        parse_placement({**request(aligned(2)), "block": {"size": [0.08, 0.03, 0.05], "mass": 0.1}}, Limits())
    assert info.value.field == "block.size" and info.value.details["limit"] == [0.05, 0.05]
    # The same block turned to fit a long face is fine.
    long = column([0.0], size=0.05)
    wide = {"blocks": [{"name": "slab", "size": [0.1, 0.05, 0.02], "mass": 0.2, "position": [0, 0, 0.01]}]}
    parse_placement({**request(long), "tower": wide, "block": {"size": [0.03, 0.08, 0.02], "mass": 0.1}}, Limits())


@pytest.mark.farm
def test_farm_one_and_two_workers_give_the_identical_answer():
    from stackcause.coordinator.embedded import EmbeddedFarm
    from stackcause import Client

    req = request(column([0.0, 0.006]), grid=3, samples_per_candidate=20)
    answers = []
    for workers in (1, 2):
        with EmbeddedFarm(workers=workers, backend="mujoco") as farm, Client(farm.endpoint, timeout_s=120) as client:
            answer = client.query("placement", req)
        answer.pop("elapsed_s", None)
        answer.pop("query_id", None)
        answers.append(answer)
    assert answers[0] == answers[1]
    assert json.dumps(answers[0])  # plain data, ready for other clients
