"""Counterfactual explanations: planted causes are found, PN matches numerical
integration on the 1-D toy, the answer is independent of arrival order and
worker count, and contradictory evidence is an error, not a number.

Real MuJoCo throughout; sample counts are small, so the assertions are about
which cause wins, not about the third digit."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from stackcause.coordinator.episodes import load_episode
from stackcause.coordinator.explain import ExplainPlan, parse_explain
from stackcause.coordinator.local import run_plan
from stackcause.coordinator.queries import PLANNERS
from stackcause.coordinator.requests import Limits
from stackcause import Client
from stackcause.backends import create_backend
from stackcause.errors import ContradictoryEvidence, InvalidInput, LimitExceeded

from .drivers import run_shuffled

CUBE = 0.05


def cube(name: str, x: float = 0.0, level: int = 0, size: float = CUBE) -> dict:
    return {"name": name, "size": [size] * 3, "mass": 0.1, "position": [x, 0.0, size / 2 + level * size]}


def episode(blocks: list[dict], *, action_x: float = 0.0, sensor: float = 0.0, actuation: float = 0.0,
            outcome: str = "fell", size: float = CUBE, sensor_y: float | None = None,
            actuation_y: float | None = None, **extra) -> dict:
    return {
        "tower": {"blocks": blocks},
        "sensor_noise": {"sigma_x_m": sensor, "sigma_y_m": sensor if sensor_y is None else sensor_y},
        "actuation_noise": {"sigma_x_m": actuation, "sigma_y_m": actuation if actuation_y is None else actuation_y},
        "block": {"name": "placed", "size": [size] * 3, "mass": 0.1, "friction": 0.5},
        "action": {"x": action_x, "y": 0.0, "yaw": 0.0},
        "outcome": outcome,
        **extra,
    }


SMALL = {"grid": 0, "flip_top": 1, "flip_samples": 4, "flip_rounds": 3}


@pytest.fixture(scope="module")
def backend():
    with create_backend("mujoco") as be:
        yield be


def explain(backend, ep: dict, **request) -> dict:
    plan = ExplainPlan(parse_explain({"episode": ep, **request}, Limits()))
    return run_plan(plan, backend)


def by_variable(answer: dict) -> dict:
    return {c["variable"]: c for c in answer["causes"]}


# --- planted causes ---------------------------------------------------------------


def test_large_actuation_noise_with_a_centred_command_ranks_actuation_first(backend):
    ep = episode([cube("b0"), cube("b1", level=1)], actuation=0.02, sensor=0.0003)
    answer = explain(backend, ep, samples=50, contrast_samples=30, **SMALL)
    causes = by_variable(answer)
    assert answer["top_cause"] == "actuation"
    assert causes["actuation"]["pn"]["value"] >= 0.9
    assert causes["action"]["trivial"] and causes["action"]["pn"]["value"] == 0.0  # already centred
    assert answer["summary"].startswith("The tower fell because the block was released")
    assert answer["accepted"] == answer["effective_sample_size"] > 0


def test_a_command_past_the_edge_with_no_noise_ranks_the_action_first(backend):
    ep = episode([cube("base")], action_x=0.035)
    answer = explain(backend, ep, samples=4, contrast_samples=4, **{**SMALL, "flip_rounds": 6})
    causes = by_variable(answer)
    assert answer["top_cause"] == "action"
    assert causes["action"]["pn"]["value"] == 1.0 and causes["action"]["pns"]["value"] == 1.0
    assert causes["actuation"]["trivial"] and causes["sensor"]["trivial"]
    assert answer["top_separated"] is True
    # The block tips once its centre passes the edge, 2.5 cm from the centre: 3.5 cm needs about 1 cm less.
    flip = causes["action"]["flip"]
    assert 0.022 <= flip["flips_below_m"]["median"] <= 0.027
    assert "with a centred placement the tower would have stood" in answer["summary"]


def test_a_misperceived_block_ranks_its_misperception_first(backend):
    # The base was seen at x = 0 but the sensor is poor: given that the centred
    # placement fell, the base was really far from where it was seen.
    ep = episode([cube("base")], sensor=0.02, actuation=0.0005)
    answer = explain(backend, ep, samples=40, contrast_samples=30, **SMALL)
    causes = by_variable(answer)
    assert answer["top_cause"] in ("perception:base", "sensor")  # the base is the block placed on: both name it
    for var in ("perception:base", "sensor"):
        assert causes[var]["pn"]["value"] >= 0.9
        assert causes[var]["value"]["magnitude_m"]["mean"] > 0.02  # abducted misperception beyond the 2.5 cm edge
    assert answer["summary"].startswith("The tower fell because block 'base' was misperceived by")  # any direction


# --- the 1-D toy against numerical integration --------------------------------------

H, A, SS, SA = 0.02, 0.008, 0.003, 0.006  # half-width, commanded offset, sensor sd, actuation sd


def toy_probabilities() -> dict[str, float]:
    """P(fall) and PN of the action and of sensor noise by integrating over (Wa, Ws) on a grid."""
    w = np.linspace(-8 * SA, 8 * SA, 1601)[:, None]
    e = np.linspace(-8 * SS, 8 * SS, 801)[None, :]
    density = np.exp(-0.5 * (w / SA) ** 2 - 0.5 * (e / SS) ** 2)
    density /= density.sum()
    fell = np.abs(A + w - e) > H  # the placed block's centre beyond the true base's edge
    p_fell = float(density[fell].sum())
    centred_stands = np.abs(w - e) < H
    replanned_stands = np.broadcast_to(np.abs(A + w) < H, fell.shape)
    return {
        "p_fell": p_fell,
        "pn_action": float(density[fell & centred_stands].sum()) / p_fell,
        "pn_sensor": float(density[fell & replanned_stands].sum()) / p_fell,
        "pn_actuation": float(density[fell & (np.abs(A - e) < H)].sum()) / p_fell,
    }


def test_pn_on_the_one_dimensional_toy_matches_numerical_integration(backend, examples_dir):
    truth = toy_probabilities()
    assert 0.03 < truth["p_fell"] < 0.045  # design.md: P(success) 0.963 at the command
    ep = load_episode(examples_dir / "episode_toy.json")
    answer = explain(backend, ep, samples=1200, contrast_samples=20, grid=0, flip_top=0)
    causes = by_variable(answer)
    assert answer["accepted"] >= 30
    for var in ("action", "sensor", "actuation"):
        lo, hi = causes[var]["pn"]["ci"]
        assert lo <= truth[f"pn_{var}"] <= hi, (var, truth[f"pn_{var}"], causes[var]["pn"])


def test_min_accepted_draws_rounds_until_enough_samples_are_consistent(backend, examples_dir):
    # The toy's fall has probability ~0.037: 100 samples give ~4 consistent ones.
    ep = load_episode(examples_dir / "episode_toy.json")
    fixed = {"contrast_samples": 20, "grid": 0, "flip_top": 0, "grid_samples": 10}
    answer = explain(backend, ep, samples=100, min_accepted=25, max_samples=3000, **fixed)
    assert answer["accepted"] >= 25 and answer["abduction_rounds"] > 1 and answer["samples"] > 100
    assert answer["acceptance_rate"] == answer["accepted"] / answer["samples"]
    # Exactly the answer of one round of that many samples: rounds only decide how many are drawn.
    once = explain(backend, ep, samples=answer["samples"], **fixed)
    assert once["abduction_rounds"] == 1
    assert {**once, "abduction_rounds": None} == {**answer, "abduction_rounds": None}
    # The draw limit holds; job size does not change the answer.
    capped = explain(backend, ep, samples=100, min_accepted=10_000, max_samples=400, **fixed)
    assert capped["samples"] == 400
    request = parse_explain({"episode": ep, "samples": 100, "min_accepted": 25, "max_samples": 3000, **fixed}, Limits())
    assert run_plan(ExplainPlan(request, job_rollouts=9), backend) == answer
    with pytest.raises(InvalidInput) as info:
        parse_explain({"episode": ep, "samples": 100, "max_samples": 50, "min_accepted": 5}, Limits())
    assert info.value.field == "max_samples"
    with pytest.raises(InvalidInput) as info:
        parse_explain({"episode": ep, "max_samples": 500}, Limits())
    assert info.value.field == "max_samples"


# --- determinism --------------------------------------------------------------------




DET = episode([cube("b0"), cube("b1", x=0.004, level=1)], action_x=0.01, sensor=0.003, actuation=0.008)
DET_REQUEST = {"samples": 40, "contrast_samples": 20, "grid": 3, "grid_samples": 8, "flip_samples": 3,
               "flip_rounds": 2, "seed": 7}


def test_the_answer_does_not_depend_on_the_order_results_arrive_in(backend):
    request = parse_explain({"episode": DET, **DET_REQUEST}, Limits())
    reference = run_plan(ExplainPlan(request, job_rollouts=7), backend)
    shuffled = run_shuffled(ExplainPlan(request, job_rollouts=7), backend, seed=3)
    assert shuffled == reference
    # actuation, sensor, action, perception:b0, perception:b1, block:b1
    assert reference["accepted"] > 0 and len(reference["causes"]) == 6


# --- the tower stood before the placement ---------------------------------------------------


def test_worlds_count_only_if_the_tower_stood_before_the_placement(backend):
    # Top pair's centre of mass 2.5 mm inside the bottom block's edge, 3 mm sensor noise: about a quarter
    # of the belief's towers fall on their own. The robot saw this one standing, so those are not
    # explanations of why it fell once the block was placed.
    blocks = [cube("b0"), cube("b1", x=0.015, level=1), cube("b2", x=0.03, level=2)]
    ep = episode(blocks, action_x=0.03, sensor=0.003, actuation=0.004)
    request = {"samples": 80, "contrast_samples": 80, "grid": 3, "grid_samples": 40, **{k: v for k, v in SMALL.items() if k != "grid"}}
    plan = ExplainPlan(parse_explain({"episode": ep, **request}, Limits()))
    given = run_plan(plan, backend)
    plain = explain(backend, ep, given_standing=False, **request)
    g = given["given_standing"]
    assert plain["given_standing"] is None and g["samples"] == 80 and g["prior_worlds"] == 80
    assert 0 < g["samples_stood"] < 80 and 0 < g["prior_stood"] < 80
    # Accepted = consistent with the fall AND standing before it: a subset of the plain answer's.
    assert 0 < given["accepted"] < plain["accepted"] <= 80
    acc = plan.acc
    before = backend.simulate(plan.request.episode.tower.scene, plan.model.tower_poses(acc), plan.request.settings)
    assert not before.fell.any()
    # PNS is over the prior worlds that stood; the contrastive search too.
    c = by_variable(given)["actuation"]
    assert c["pns"]["samples"] == g["prior_stood"]
    assert given["contrastive"]["samples"] == int((~plan.fell[("before", "prior")][:40]).sum())
    # Same answer whatever the job size.
    assert run_plan(ExplainPlan(parse_explain({"episode": ep, **request}, Limits()), job_rollouts=9), backend) == given


def test_given_standing_must_be_a_boolean():
    with pytest.raises(InvalidInput) as info:
        parse_explain({"episode": episode([cube("b0")]), "given_standing": 1}, Limits())
    assert info.value.field == "given_standing"


# --- contradictory evidence and validation ------------------------------------------------


def test_an_episode_that_cannot_happen_is_contradictory_evidence(backend):
    ep = episode([cube("b0"), cube("b1", level=1)], outcome="fell")  # aligned, centred, no noise
    with pytest.raises(ContradictoryEvidence) as info:
        explain(backend, ep, samples=5, contrast_samples=5, grid=0)
    assert "none of 5 samples" in info.value.message


def test_a_logged_release_the_noise_model_cannot_produce_is_contradictory():
    ep = episode([cube("base")], outcome="fell", evidence={"release_pose": {"x": 0.03, "y": 0.0}})
    with pytest.raises(ContradictoryEvidence) as info:  # known before any rollout: the plan refuses to start
        ExplainPlan(parse_explain({"episode": ep}, Limits()))
    assert info.value.field == "episode.evidence.release_pose"


def test_a_logged_release_pins_the_actuation_noise(backend):
    ep = episode([cube("base")], action_x=0.005, actuation=0.01, outcome="fell",
                 evidence={"release_pose": {"x": 0.032, "y": 0.0}})
    answer = explain(backend, ep, samples=6, contrast_samples=6, **SMALL)
    causes = by_variable(answer)
    assert answer["accepted"] == 6  # a release 3.2 cm off a 2.5 cm half-width always falls
    assert causes["actuation"]["value"]["mean"][0] == pytest.approx(0.027)
    assert answer["top_cause"] == "actuation"


@pytest.mark.parametrize(
    "change, field",
    [
        ({"outcome": "wobbled"}, "episode.outcome"),
        ({"action": {"x": "left", "y": 0}}, "episode.action.x"),
        ({"action": {"x": 2.0, "y": 0}}, "episode.action"),
        ({"block": {"size": [0.05, 0.05, -1], "mass": 0.1}}, "episode.block.size[2]"),
        ({"actuation_noise": {"sigma_x_m": -1}}, "episode.actuation_noise.sigma_x_m"),
        ({"evidence": {"final_poses": {"blocks": {"ghost": [0, 0, 0]}}}}, "episode.evidence.final_poses.blocks.ghost"),
        ({"colour": "red"}, "episode.colour"),
    ],
)
def test_episode_validation_names_the_field(change, field):
    ep = {**episode([cube("base")]), **change}
    with pytest.raises(InvalidInput) as info:
        parse_explain({"episode": ep}, Limits())
    assert info.value.field == field


def test_sample_counts_over_the_limit_are_refused():
    with pytest.raises(LimitExceeded) as info:
        parse_explain({"episode": episode([cube("base")]), "samples": 10**6}, Limits())
    assert info.value.field == "samples"


def test_the_example_episodes_are_valid(examples_dir):
    files = sorted(examples_dir.glob("episode_*.json"))
    assert len(files) >= 3
    for path in files:
        load_episode(path)


# --- the farm -----------------------------------------------------------------------------


@pytest.mark.farm
def test_one_and_two_farm_workers_give_the_in_process_answer(backend):
    from stackcause.coordinator.embedded import EmbeddedFarm

    request = {"episode": DET, **DET_REQUEST}
    reference = run_plan(PLANNERS["explain"](copy.deepcopy(request), Limits(), 25), backend)
    answers = []
    with EmbeddedFarm(workers=1, backend="mujoco") as farm:
        with Client(farm.endpoint, timeout_s=120) as client:
            answers.append(client.explain(DET, **{k: v for k, v in DET_REQUEST.items()}))
            farm.add_worker()
            assert farm.service.wait_for_workers(2, "mujoco", 60)
            answers.append(client.explain(DET, **{k: v for k, v in DET_REQUEST.items()}))
            with pytest.raises(ContradictoryEvidence):
                client.explain(episode([cube("b0")], outcome="fell"), samples=3, contrast_samples=3, grid=0)
    for answer in answers:
        got = {k: v for k, v in answer.items() if k not in ("elapsed_s", "query_id")}
        assert json.loads(json.dumps(got)) == json.loads(json.dumps(reference))


# --- planted causes of each type, on both engines (issue 12) ----------------------------------

from stackcause.coordinator.explain import Model  # noqa: E402
from stackcause.coordinator.explain.text import sentence  # noqa: E402
from stackcause.coordinator.episodes import parse_episode  # noqa: E402
from stackcause.physics import SimSettings  # noqa: E402

ENGINES = ["mujoco", "pybullet"]


@pytest.fixture(scope="module", params=ENGINES)
def engine(request):
    with create_backend(request.param) as be:
        yield be


def certified_explain(backend, ep: dict, **request) -> dict:
    return run_plan(PLANNERS["explain"]({"episode": ep, **request}, Limits(), 64), backend)


def seen_world(ep: dict) -> np.ndarray:
    """The tower exactly as seen with the block released exactly at the command, settled."""
    from stackcause import geometry

    model = Model(parse_episode(ep, Limits()), 0)
    placed = np.zeros((1, 7))
    placed[0, :2] = model.command[:2]
    placed[0, 3:7] = geometry.yaw_quat(np.array(model.command[2]))
    return geometry.settle_heights(model.sizes, np.concatenate([model.z0, placed])[None])


def check_story(backend, ep: dict, shift: tuple[int, float]) -> None:
    """The true world (block ``shift[0]`` moved by ``shift[1]`` in x) falls, the seen world stands, here."""
    from stackcause import geometry

    model = Model(parse_episode(ep, Limits()), 0)
    seen = seen_world(ep)
    truth = seen.copy()
    truth[0, shift[0], 0] += shift[1]
    truth = geometry.settle_heights(model.sizes, truth)
    out = backend.simulate(model.scene, np.concatenate([truth, seen]), SimSettings())
    assert list(out.fell) == [True, False]


def test_a_misperceived_bottom_block_is_named_not_the_offset_the_robot_saw(engine):
    # Issue 12's case: the bottom block truly 1 cm left of where it was seen, exact release (logged). The
    # blocks above were seen correctly (b2 sits 2 cm right of b0's seen centre). The old answer blamed b2.
    ep = episode([cube("b0"), cube("b1", x=0.012, level=1), cube("b2", x=0.020, level=2)], action_x=0.020,
                 sensor=0.004, actuation=0.003, evidence={"release_pose": {"x": 0.020, "y": 0.0}})
    check_story(engine, ep, (0, -0.010))
    answer = certified_explain(engine, ep, samples=200, contrast_samples=20, grid=0, flip_top=0, min_accepted=8,
                               max_samples=800)
    causes = by_variable(answer)
    assert answer["top_cause"] == "perception:b0"
    assert causes["perception:b0"]["pn"]["value"] >= 0.9
    assert causes["perception:b0"]["value"]["mean"][0] < -0.005  # abducted: truly left of where it was seen
    assert answer["summary"].startswith("The tower fell because block 'b0' was not where the robot saw it: it really "
                                        "sat")
    assert "It was necessary" in answer["summary"] and "sufficient" in answer["summary"]


def test_a_release_slip_is_named_on_both_engines(engine):
    ep = episode([cube("b0"), cube("b1", level=1)], actuation=0.012, sensor=0.0005)
    answer = certified_explain(engine, ep, samples=40, contrast_samples=20, grid=0, flip_top=0)
    assert answer["top_cause"] == "actuation"
    assert by_variable(answer)["actuation"]["pn"]["value"] >= 0.9
    assert "the block was released" in answer["summary"]


def test_a_bad_command_is_named_and_the_search_covers_the_top_face(engine):
    # A command 2.8 cm off a leaning tower's top centre (past its edge), exact perception and release.
    ep = episode([cube("b0"), cube("b1", x=0.008, level=1)], action_x=0.036, sensor=0.0005, actuation=0.0005)
    model = Model(parse_episode(ep, Limits()), 0)
    centred = seen_world({**ep, "action": {"x": 0.008, "y": 0.0}})
    assert list(engine.simulate(model.scene, np.concatenate([seen_world(ep), centred]), SimSettings()).fell) == [True, False]
    answer = certified_explain(engine, ep, samples=12, contrast_samples=8, grid=5, grid_samples=6, flip_top=0)
    assert answer["top_cause"] == "action"
    con = answer["contrastive"]
    centre = np.array([0.008, 0.0])
    dist = [np.hypot(c["x"] - centre[0], c["y"] - centre[1]) for c in con["candidates"]]
    assert min(dist) < 1e-9  # the top face's centre is searched
    assert max(dist) > 0.015  # and its edges
    near = con["nearest_success"]
    assert near is not None and near["distance_m"] < 0.015  # 2.8 cm off, the edge 2.5 cm: a move back of about 1 cm suffices
    assert "The smallest change of command that would have succeeded" in answer["summary"]
    assert " m " not in answer["summary"] and "cm" in answer["summary"]


def test_a_tower_that_stood_has_no_single_necessary_cause(engine):
    # Issue 12's case: a command 1 cm off-centre that stood. Centring b1 must carry b2 and the block with it.
    ep = episode([cube("b0"), cube("b1", x=0.011, level=1), cube("b2", x=0.011, level=2)], action_x=0.021,
                 sensor=0.002, actuation=0.003, outcome="stood")
    answer = certified_explain(engine, ep, samples=30, contrast_samples=20, grid=0, flip_top=0)
    assert answer["top_cause"] is None and answer["necessary_cause"] is False
    assert answer["summary"].startswith("No single variable was necessary for the tower to stand")
    assert by_variable(answer)["block:b1"]["pn"]["value"] < 0.5


@pytest.mark.parametrize("check", ["released", "fell"])
def test_check_story_can_fail(engine, check):
    # The precondition helper is not vacuous: a seen world that stands is not a falling truth.
    ep = episode([cube("b0"), cube("b1", level=1)])
    with pytest.raises(AssertionError):
        check_story(engine, ep, (0, 0.0) if check == "released" else (1, 0.001))


def test_a_block_contrast_carries_its_load_and_the_release():
    ep = parse_episode(episode([cube("b0"), cube("b1", x=0.011, level=1), cube("b2", x=0.011, level=2)],
                               action_x=0.021, sensor=0.0, actuation=0.0, outcome="stood"), Limits())
    model = Model(ep, 0)
    factual = model.poses(np.array([0]), posterior=True)[0]
    centred = model.poses(np.array([0]), posterior=True, var="block:b1", value=np.zeros((1, 3)))[0]
    shift = centred[:, 0] - factual[:, 0]
    assert shift[0] == 0.0 and shift[1:] == pytest.approx([-0.011] * 3)  # b1, b2 and the placed block moved
    assert centred[:, 2] == pytest.approx(factual[:, 2])  # nothing taken out from under its load
    # Misperception of block k: k where it was seen, the rest where it truly was, the command unchanged.
    noisy = Model(parse_episode(episode([cube("b0"), cube("b1", level=1)], sensor=0.003), Limits()), 0)
    f = noisy.poses(np.arange(3), posterior=True)
    c = noisy.poses(np.arange(3), posterior=True, var="perception:b0", value=np.zeros((3, 3)))
    assert c[:, 0, :2] == pytest.approx(np.zeros((3, 2)))
    assert c[:, 1:, :2] == pytest.approx(f[:, 1:, :2])


def test_the_sentence_is_grammatical_and_the_headline_was_necessary():
    model = Model(parse_episode(episode([cube("b0"), cube("b1", level=1)], sensor=0.003, actuation=0.005), Limits()), 0)

    def cause(var, pn, pns):
        est = lambda v: {"value": v, "ci": [max(0, v - 0.1), min(1, v + 0.1)], "samples": 50}  # noqa: E731
        return {"variable": var, "pn": est(pn), "ps": est(pns), "pns": est(pns),
                "value": {"mean": [0.01, 0.0, 0.0], "magnitude_m": {"mean": 0.01}}}

    from stackcause.coordinator.explain.text import headline, rank_key

    # Issue 12's case: a population-level PNS would put actuation (PN 0.46) above a necessary cause.
    causes = sorted([cause("actuation", 0.46, 0.40), cause("block:b1", 0.61, 0.20)], key=rank_key)
    assert headline(causes)["variable"] == "block:b1"
    causes = sorted([cause("actuation", 0.46, 0.40), cause("sensor", 0.30, 0.10)], key=rank_key)
    assert headline(causes) is None
    text = sentence(causes, None, model)
    assert text.startswith("No single variable was necessary for the tower to fall")
    assert "46%" in text
    text = sentence([cause("actuation", 0.9, 0.5)], None, model)
    assert "would have stood in 90%" in text and "would have fell" not in text
    assert "released 1.0 cm right" in text


def test_the_robot_can_decide_again_on_the_corrected_belief(backend):
    ep = episode([cube("base")], sensor=0.012, actuation=0.0005)
    answer = explain(backend, ep, samples=30, contrast_samples=10, grid=0, flip_top=0,
                     redecide={"grid": 3, "samples_per_candidate": 6, "samples": 3})
    causes = by_variable(answer)
    red = answer["redecide"]
    assert red["samples"] == min(3, answer["accepted"]) and red["rollouts"] > 0
    assert causes["sensor_redecided"]["pn"]["samples"] == red["samples"]
    assert causes["sensor_redecided"]["ps"]["value"] is None and causes["sensor_redecided"]["pns"]["value"] is None
    assert answer["rollouts"] >= red["rollouts"] + answer["worlds"]["necessity"]
    # Re-deciding on the truth puts the block back over the true base: it stands.
    assert causes["sensor_redecided"]["pn"]["value"] >= 0.5
    with pytest.raises(InvalidInput) as info:
        parse_explain({"episode": ep, "redecide": {"grid": 0}}, Limits())
    assert info.value.field == "redecide.grid"


def test_physics_only_simulates_every_outcome(backend):
    ep = episode([cube("b0"), cube("b1", level=1)], actuation=0.012, sensor=0.0005)
    request = {"samples": 12, "contrast_samples": 6, "grid": 0, "flip_top": 0}
    certified = certified_explain(backend, ep, **request)
    simulated = certified_explain(backend, ep, physics_only=True, **request)
    assert certified["certification"]["certified"] > 0
    assert simulated.get("certification") is None
    assert simulated["top_cause"] == certified["top_cause"] == "actuation"
