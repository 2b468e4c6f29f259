"""The sequence query (coordinator/sequence/): look-ahead over which block next and where."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest

from stackcause.backends import create_backend
from stackcause.errors import InvalidInput, LimitExceeded
from stackcause.noise import ActuationNoise
from stackcause.tower import parse_block, parse_tower

from coordinator.local import run_plan
from coordinator.placement import PlacementPlan, parse_placement
from coordinator.requests import Limits
from coordinator.sequence import SequencePlan, make_sequence_plan, parse_sequence
from coordinator.sequence.model import MAX_HORIZON, actuation_stream

from .towers import column

NOISE = {"sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002},
         "actuation_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}}
SLAB = {"blocks": [{"name": "slab", "size": [0.12, 0.12, 0.02], "mass": 0.5, "position": [0, 0, 0.01]}]}
SMALL = {"name": "small", "size": [0.04, 0.04, 0.04], "mass": 0.1}
WIDE = {"name": "wide", "size": [0.10, 0.10, 0.02], "mass": 0.4}
CUBE = {"size": [0.05, 0.05, 0.05], "mass": 0.1}


@pytest.fixture(scope="module")
def mujoco():
    with create_backend("mujoco") as be:
        yield be


def seq_request(tower, blocks, **kw):
    return {"tower": tower if isinstance(tower, dict) else tower.to_dict(), "blocks": blocks, "seed": 5, **NOISE, **kw}


def plan_for(req, **kw):
    return make_sequence_plan(parse_sequence(req, Limits()), **kw)


def run_shuffled(plan, backend, seed):
    """Drive a plan feeding results back in a random order, several jobs in flight."""
    rng = random.Random(seed)
    pending = []
    step = plan.start()
    while True:
        pending.extend(step.jobs)
        pending.extend(job for job, _ in step.settled)
        if step.answer is not None:
            return {**step.answer, "backend": backend.name}
        job = pending.pop(rng.randrange(len(pending)))
        step = plan.on_result(job, backend.simulate(job.scene, job.poses, job.settings))


def test_free_order_puts_the_wide_block_lowest_where_greedy_is_painted_into_a_corner(mujoco):
    """Greedy (the paper's: the best pose for the block in hand, blocks as they come) places the small block, and
    then the wide one has no face to rest on; the planner, free to order, puts the wide block first."""
    tower = parse_tower(SLAB)
    first = run_plan(PlacementPlan(parse_placement({"tower": SLAB, "block": SMALL, "grid": 3,
                                                    "samples_per_candidate": 20, **NOISE}, Limits())), mujoco)
    assert first["p_stable"] >= 0.9
    ch = first["chosen"]
    after = tower.with_block(parse_block({**SMALL, "position": [ch["x"], ch["y"], ch["z"]]}))
    with pytest.raises(InvalidInput) as err:
        parse_placement({"tower": after.to_dict(), "block": WIDE, **NOISE}, Limits())
    assert err.value.field == "block.size"

    answer = run_plan(plan_for(seq_request(SLAB, [SMALL, WIDE], order="free", budget=2000)), mujoco)
    assert [s["block"] for s in answer["plan"]] == ["wide", "small"]
    assert answer["execute"]["block"] == "wide"
    assert answer["complete"] and answer["p_complete"] >= 0.9
    # the small block first is ruled out (the wide one could then rest on nothing); the chosen pose is one of
    # the alternatives considered
    assert answer["plan"][0]["ruled_out"] == ["small"]
    alts = answer["plan"][0]["alternatives"]
    assert all(a["block"] == "wide" for a in alts) and sum(a["chosen"] for a in alts) == 1
    # in a fixed order the same blocks are refused up front, naming the block and the face it would rest on
    with pytest.raises(InvalidInput) as err:
        parse_sequence(seq_request(SLAB, [SMALL, WIDE]), Limits())
    assert err.value.field == "blocks[1].size" and err.value.details["limit"] == [pytest.approx(0.04)] * 2


def test_later_steps_start_from_the_engines_outcome_with_common_random_numbers(mujoco):
    req = parse_sequence(seq_request(column([0.0, 0.006]), [CUBE, CUBE], budget=600, beam=2, samples=16,
                                     given_standing=False), Limits())
    plan = SequencePlan(req)
    run_plan(plan, mujoco)
    depth2 = [n for n in plan.nodes.values() if n.depth == 2 and (n.stood[:4] >= 0).all()]
    node = depth2[0].parent
    assert (node.stood[:4] == 1).all()
    kids = [n for n in depth2 if n.parent is node]
    assert len(kids) >= 2
    idx = np.arange(4)
    a, b = (plan._initial(k.key, idx) for k in kids[:2])
    # the world under the second block is the first step's outcome as the engine left it, not the nominal tower
    node.consolidate()
    assert np.array_equal(a[:, :3], node.final[idx]) and np.array_equal(b[:, :3], node.final[idx])
    assert not np.allclose(a[:, 2, :2], node.nominal[2, :2])
    # sample k of both candidates has the same re-observation and actuation draws: the two new blocks differ
    # by exactly the candidates' offset along the (shared) seen support frame
    offset = a[:, 3, :2] - b[:, 3, :2]
    assert np.allclose(offset, offset[0], atol=1e-9)  # up to the support's own (engine-settled) yaw
    wa = ActuationNoise(0.003, 0.003).draw(req.seed, actuation_stream(1), idx, 1)[:, 0, :2]
    assert np.ptp(wa[:, 0]) > 1e-4  # the draws do vary over samples; the offset above does not


def test_answer_does_not_depend_on_arrival_order_or_job_size(mujoco):
    req = seq_request(column([0.0, 0.008]), [CUBE, {**CUBE, "mass": 0.3}], order="free", budget=900, samples=16)
    reference = run_plan(plan_for(req), mujoco)
    for seed, job_rollouts in ((1, 7), (2, 40)):
        assert run_shuffled(plan_for(req, job_rollouts=job_rollouts), mujoco, seed) == reference


def test_budget_is_honoured_and_more_budget_searches_further(mujoco):
    req = seq_request(column([0.0, 0.01]), [CUBE, CUBE, CUBE], given_standing=False)
    answers = {b: run_plan(plan_for({**req, "budget": b}), mujoco) for b in (60, 300, 4000)}
    for budget, answer in answers.items():
        assert answer["search"]["rollouts_search"] <= budget
        assert answer["execute"] is not None  # an answer at any budget: the best so far
    small, mid, big = answers[60], answers[300], answers[4000]
    assert small["search"]["budget_exhausted"] and not small["complete"] and "budget" in small["reason"]
    assert len(mid["search"]["passes"]) >= 1 and mid["complete"]
    assert len(big["search"]["passes"]) > len(mid["search"]["passes"])
    assert not big["search"]["budget_exhausted"]
    assert big["samples"] > mid["samples"]


def test_target_height_and_expected_height_choose_the_tall_block(mujoco):
    short = {"name": "short", "size": [0.05, 0.05, 0.02], "mass": 0.05}
    tall = {"name": "tall", "size": [0.05, 0.05, 0.06], "mass": 0.15}
    tower = column([0.0])
    target = seq_request(tower, [short, dict(short, name="short2"), tall], order="free", target_height=0.11,
                         budget=1500, samples=16)
    answer = run_plan(plan_for(target), mujoco)
    assert answer["objective"] == "target" and [s["block"] for s in answer["plan"]] == ["tall"]
    assert answer["p_target"] >= 0.9 and answer["complete"]
    height = seq_request(tower, [short, tall], order="free", objective="height", horizon=1, budget=600, samples=16)
    answer = run_plan(plan_for(height), mujoco)
    assert answer["plan"][0]["block"] == "tall" and answer["expected_height"] > 0.10


def test_a_step_under_the_threshold_is_said(mujoco):
    # the top block is already near its static limit: with 6 mm actuation noise every step on it is risky (at
    # 3 mm the incumbent's off-grid centroid, over the block's supported side, stands in all 32 samples)
    req = seq_request(column([0.0, 0.023]), [CUBE], step_threshold=0.999, budget=600, samples=32)
    req["actuation_noise"] = {"sigma_x_m": 0.006, "sigma_y_m": 0.006}
    answer = run_plan(plan_for(req), mujoco)
    step = answer["plan"][0]
    assert step["p_step"] < 0.999 and not step["clears_threshold"] and "threshold" in answer["note"]


@pytest.mark.parametrize("changes, error, field, limit", [
    ({"blocks": []}, InvalidInput, "blocks", 1),
    ({"blocks": [CUBE] * 9}, LimitExceeded, "blocks", 8),
    ({"horizon": MAX_HORIZON + 1}, LimitExceeded, "horizon", MAX_HORIZON),
    ({"budget": 3}, InvalidInput, "budget", 36),
    ({"blocks": [{"size": [0.2, 0.2, 0.02], "mass": 0.3}]}, InvalidInput, "blocks[0].size", [0.05, 0.05]),
    ({"order": "any"}, InvalidInput, "order", None),
    ({"objective": "target"}, InvalidInput, "target_height", None),
    ({"target_height": 5.0}, InvalidInput, "target_height", pytest.approx(0.2)),
    ({"blocks": [{"size": [0.05, 0.05], "mass": 0.1}]}, InvalidInput, "blocks[0].size", None),
])
def test_bad_input_names_the_field_and_the_limit(changes, error, field, limit):
    req = {**seq_request(column([0.0, 0.0]), [CUBE, CUBE]), **changes}
    with pytest.raises(error) as err:
        parse_sequence(req, Limits())
    assert err.value.field == field
    if limit is not None:
        assert err.value.details["limit"] == limit


def test_free_order_needs_a_block_that_fits_the_top():
    req = seq_request(column([0.0]), [{"size": [0.08, 0.08, 0.02], "mass": 0.1}] * 2, order="free")
    with pytest.raises(InvalidInput) as err:
        parse_sequence(req, Limits())
    assert err.value.field == "blocks" and "no sequence can start" in err.value.message


@pytest.mark.farm
def test_farm_one_and_two_workers_give_the_identical_answer_and_bad_input_is_answered():
    from stackcause import Client
    from stackcause.coordinator.embedded import EmbeddedFarm

    req = seq_request(column([0.0, 0.006]), [CUBE, {**CUBE, "mass": 0.2}], order="free", budget=700, samples=16)
    answers = []
    for workers in (1, 2):
        with EmbeddedFarm(workers=workers, backend="mujoco") as farm, Client(farm.endpoint, timeout_s=120) as client:
            if workers == 2:
                with pytest.raises(LimitExceeded) as err:
                    client.sequence(column([0.0]).to_dict(), [CUBE], horizon=MAX_HORIZON + 1)
                assert err.value.field == "horizon" and err.value.details["limit"] == MAX_HORIZON
            answer = client.query("sequence", req)
        answer.pop("elapsed_s", None)
        answer.pop("query_id", None)
        answers.append(answer)
    assert answers[0] == answers[1]
    assert answers[0]["search"]["rollouts_search"] <= 700
    assert json.dumps(answers[0])


def test_stopped_early_the_best_plan_so_far_is_returned(mujoco):
    from coordinator.sequence import run_anytime

    req = seq_request(column([0.0, 0.01]), [CUBE, CUBE, CUBE], budget=4000, samples=32)
    full = run_anytime(plan_for(req), mujoco)
    stopped = run_anytime(plan_for(req), mujoco, should_stop=lambda done: done >= 700)
    assert stopped["search"]["stopped"] and not full["search"]["stopped"]
    assert stopped["search"]["rollouts_search"] < full["search"]["rollouts_search"]
    assert stopped["execute"] is not None and len(stopped["plan"]) >= 1


LEDGE = {"blocks": [
    {"name": "base", "size": [0.08, 0.08, 0.03], "mass": 0.4, "position": [0, 0, 0.015]},
    {"name": "shelf", "size": [0.08, 0.08, 0.02], "mass": 0.3, "position": [0.03, 0, 0.04]},
    {"name": "ledge", "size": [0.10, 0.08, 0.01], "mass": 0.05, "position": [0.06, 0, 0.055]}]}
LIGHT = {"name": "light", "size": [0.025, 0.025, 0.02], "mass": 0.004}
STEEL = {"name": "steel", "size": [0.025, 0.025, 0.05], "mass": 0.25}


def _nominal_stands(backend, tower_dict, blocks, xs):
    """Place ``blocks`` at x = ``xs`` (y = 0, yaw 0) one on the other, exactly, and let the engine settle it."""
    from stackcause.physics import SimSettings

    from coordinator.sequence.model import drop_block, scene_for

    tower = parse_tower(tower_dict)
    world, sizes = tower.poses[None], tower.sizes
    for block, x in zip(blocks, xs):
        size = np.array(block["size"], dtype=float)
        world = drop_block(world, sizes, size, np.array([[x, 0.0]]), np.array([0.0]))
        sizes = np.vstack([sizes, size[None]])
    placed = [parse_block({**b, "position": [0, 0, 0]}) for b in blocks]
    return not bool(backend.simulate(scene_for(tower, placed), world, SimSettings()).fell[0])


def test_an_early_pose_matters_greedy_leaves_the_steel_block_no_safe_pose(mujoco):
    """Fixed order, a light block then a steel one, on a light ledge that overhangs the base (held by the heavy
    shelf under it). Greedy puts the light block at the ledge's middle (it stands anywhere there), past the base's
    edge, and then no pose of the steel block on it stands; the planner puts the light block on the ledge's inner
    end, so the steel block sits over the base. Checked on the engine with the poses executed exactly, too."""
    place = {"grid": 5, "threshold": 0.9, "samples_per_candidate": 40, **NOISE}
    first = run_plan(PlacementPlan(parse_placement({"tower": LEDGE, "block": LIGHT, **place}, Limits())), mujoco)
    ch = first["chosen"]
    assert first["p_stable"] >= 0.9 and ch["x"] >= 0.05  # the middle of the ledge (x = 6 cm)
    after = parse_tower(LEDGE).with_block(parse_block({**LIGHT, "position": [ch["x"], ch["y"], ch["z"]]}))
    second = run_plan(PlacementPlan(parse_placement({"tower": after.to_dict(), "block": STEEL, **place}, Limits())),
                      mujoco)
    assert second["chosen"]["p_stable"] < 0.5  # painted into a corner: the best pose left mostly falls

    answer = run_plan(plan_for(seq_request(LEDGE, [LIGHT, STEEL], grid=3, samples=32, beam=3, budget=1500)), mujoco)
    assert answer["complete"] and answer["p_complete"] >= 0.9
    xs = [s["x"] for s in answer["plan"]]
    assert xs[0] <= 0.035 and xs[1] <= 0.035  # the ledge's inner end, over the base (edge at x = 4 cm)
    assert not _nominal_stands(mujoco, LEDGE, [LIGHT, STEEL], [ch["x"], second["chosen"]["x"]])
    assert _nominal_stands(mujoco, LEDGE, [LIGHT, STEEL], xs)
    # it departed from the greedy's plan (the incumbent: the light block at the ledge's middle) on paired evidence
    inc = answer["search"]["incumbent"]
    assert inc["departed"] and inc["first_step"]["u"] == 0.0 and inc["wins"] > 10 * max(1, inc["losses"])
    assert inc["p"] < 0.001


def test_the_search_departs_from_the_greedy_incumbent_only_beyond_sampling_noise():
    """The incumbent is the greedy's choice as the search makes it (the centroid of the candidates whose P(step)
    clears 0.9), and the search's best plan replaces it only on a paired sign test at 5% over the same samples."""
    plan = SequencePlan(parse_sequence(seq_request(SLAB, [SMALL], samples=16, budget=600), Limits()))
    kids = plan.children(plan.root)
    assert len(kids) == 9 and (kids[4].candidate.u, kids[4].candidate.v) == (0.0, 0.0)
    # the threshold centroid: only the right column (u > 0) and the centre stand on the first look's samples
    for k in kids:
        k.stood[:4] = 1 if k.candidate.u > 0 or k is kids[4] else 0
    hu = max(k.candidate.u for k in kids) * 3 / 2  # the grid's cells are at -2/3, 0, 2/3 of the half extent
    centroid = plan._incumbent_child(kids, 4, last_look=False)  # a pose of its own, off the grid
    assert centroid not in kids and centroid.parent is plan.root and centroid.key[0][1] == 9
    assert (centroid.candidate.u, centroid.candidate.v) == (pytest.approx(hu / 2), 0.0)
    assert plan._incumbent_child(kids, 4, last_look=False) is centroid  # the same node again (memoised)
    nearest = plan._incumbent_child(kids, 4, last_look=True)  # no round left to roll it out: the nearest clear cell
    assert nearest in kids and nearest.candidate.u == pytest.approx(2 * hu / 3) and nearest.candidate.v == 0.0
    for k in kids:
        k.stood[:4] = 1
    assert plan._incumbent_child(kids, 4, last_look=False) is kids[4]  # all clear: the centre, a grid cell
    inc, alt = kids[4], kids[0]
    # a corner a little luckier (16/16 against 14/16): within sampling noise, the incumbent is answered
    inc.stood[:16], alt.stood[:16] = 1, 1
    inc.stood[[3, 9]] = 0
    best, d = plan._answer_plan(alt, inc, 16)
    assert best is inc and not d["departed"] and (d["wins"], d["losses"]) == (2, 0)
    # paired, not marginal: 13/16 against 3/16 with every one of the incumbent's stands shared -> departs
    inc.stood[:16] = 0
    inc.stood[:3] = 1
    alt.stood[:16] = 1
    alt.stood[13:] = 0
    best, d = plan._answer_plan(alt, inc, 16)
    assert best is alt and d["departed"] and (d["wins"], d["losses"]) == (10, 0) and d["p"] < 0.01
    # the same margin spread over discordant samples both ways is not enough: 8 wins, 4 losses
    inc.stood[:16] = 0
    inc.stood[12:16] = 1
    alt.stood[:16] = 0
    alt.stood[:8] = 1
    best, d = plan._answer_plan(alt, inc, 16)
    assert best is inc and (d["wins"], d["losses"]) == (8, 4) and d["p"] > 0.05


@pytest.mark.farm
def test_farm_cancel_and_time_limit_answer_the_best_plan_so_far_marked_partial():
    """Real workers: a long search cancelled from another thread answers the original query with its best plan
    so far (partial, with the budget used), not ``cancelled``; a time limit in the request does the same."""
    import threading

    from stackcause import Client
    from stackcause.coordinator.embedded import EmbeddedFarm

    long_search = seq_request(column([0.0, 0.01]), [CUBE] * 5, grid=5, samples=64, beam=8, budget=60_000)
    with EmbeddedFarm(workers=2, backend="mujoco") as farm, Client(farm.endpoint, timeout_s=180) as client:
        box: dict = {}
        underway = threading.Event()

        def progress(done: int, planned: int) -> None:
            if done >= 300:
                underway.set()

        def ask() -> None:
            try:
                box["answer"] = client.query("sequence", long_search, progress=progress, client_id="long-search")
            except Exception as exc:  # noqa: BLE001 - reported below
                box["error"] = exc

        thread = threading.Thread(target=ask)
        thread.start()
        assert underway.wait(120)
        assert client.cancel("long-search")
        thread.join(120)
        assert "error" not in box, box.get("error")
        answer = box["answer"]
        assert answer["partial"] and answer["stop_reason"] == "cancelled" and "best plan" in answer["partial_reason"]
        assert 0 < answer["search"]["rollouts_search"] < 60_000  # (progress counts the evidence draws too)
        assert answer["budget_used"] == answer["search"]["rollouts_search"] / 60_000
        assert answer["execute"] is not None and answer["plan"][0] == answer["execute"]

        timed = client.query("sequence", {**long_search, "time_limit_s": 2.0})
        assert timed["partial"] and timed["stop_reason"] == "time_limit" and timed["budget_used"] < 1
        assert timed["execute"] is not None
        with pytest.raises(LimitExceeded) as err:
            client.query("sequence", {**long_search, "time_limit_s": 601})
        assert err.value.field == "time_limit_s" and err.value.details["limit"] == 600
        with pytest.raises(InvalidInput) as err:
            client.query("sequence", {**long_search, "time_limit_s": -1})
        assert err.value.field == "time_limit_s"
        # the farm keeps serving, and an uncancelled search is whole
        whole = client.query("sequence", seq_request(column([0.0]), [CUBE], budget=400, samples=16))
        assert whole["partial"] is False and whole["complete"]


def test_clear_falls_and_last_step_stands_are_certified_with_the_same_plan(mujoco):
    """The oracle settles a search's clear falls (any step) and clear stands at the last step (objective complete);
    a stand before the last step is simulated (the next step needs the engine's outcome pose). On a case clear
    of the limit the plan is the physics-only plan."""
    req = seq_request(column([0.0, 0.012]), [CUBE, {**CUBE, "mass": 0.2}], grid=5, budget=3000, samples=32,
                      given_standing=False)
    physics = run_plan(plan_for({**req, "physics_only": True}), mujoco)
    certified_run = run_plan(plan_for(req), mujoco)
    assert physics["search"]["certified"] == 0 and certified_run["search"]["certified"] > 0
    assert certified_run["rollouts_simulated"] == certified_run["search"]["rollouts_search"] - certified_run["search"]["certified"]
    assert [(s["block"], s["u"], s["v"]) for s in certified_run["plan"]] == [(s["block"], s["u"], s["v"]) for s in physics["plan"]]
    assert certified_run["p_complete"] == physics["p_complete"]
    plan = make_sequence_plan(parse_sequence(req, Limits()))
    run_plan(plan, mujoco)
    search = plan
    for node in search.nodes.values():
        if 0 < node.depth < search.request.steps:  # before the last step: every stand has the engine's poses
            known = np.flatnonzero(node.stood == 1)
            node.consolidate()
            assert not np.isnan(node.final[known]).any()
