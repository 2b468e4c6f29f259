"""Evaluation (evaluation/, stackcause.evaluation): metrics on hand-made records, the episode draws, and small real runs.

The runs use the real embedded farm for the model and a real in-process engine for the world, with a
handful of episodes, 2 x 2 grids and caps of 10 so the file stays short.
"""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from stackcause import evaluation as ev
from stackcause.coordinator.embedded import EmbeddedFarm
from stackcause import equilibrium, stats
from stackcause.backends import create_backend
from stackcause.cli import main
from stackcause.client import Client
from stackcause.tower import parse_tower

SMALL = dict(episodes=2, blocks=(2, 3), place=2, grid=2, samples_per_candidate=10, seed=5)


# --- metrics on hand-made records ------------------------------------------------------


def step(p, stood, rollouts=10, seconds=0.5):
    return {"p_stable": p, "stood": stood, "rollouts": rollouts, "decision_s": seconds}


def test_brier_accuracy_and_calibration_by_hand():
    p = [0.9, 0.8, 0.3, 0.6, 0.1]
    y = [True, False, False, True, True]
    # Brier: (0.01 + 0.64 + 0.09 + 0.16 + 0.81) / 5 = 1.71 / 5
    assert ev.brier_score(p, y) == pytest.approx(0.342)
    # Predicted stands (P >= 0.5): T T F T F against T F F T T -> 3 of 5 right
    assert ev.accuracy(p, y) == pytest.approx(0.6)
    assert ev.accuracy([0.5], [True]) == 1.0  # 0.5 counts as "stands"
    bins = ev.calibration(p, y, bins=5)
    assert [b["count"] for b in bins] == [1, 1, 0, 1, 2]
    assert bins[4]["mean_p"] == pytest.approx(0.85) and bins[4]["stood_rate"] == pytest.approx(0.5)
    assert bins[2]["mean_p"] is None
    assert ev.calibration([1.0], [True], bins=5)[4]["count"] == 1  # the last bin is closed


def test_metrics_of_episode_records():
    episodes = [
        {"completed": True, "steps": [step(1.0, True, 100, 1.0), step(0.9, True, 50, 2.0)]},
        {"completed": False, "steps": [step(0.95, True), step(0.2, False)]},
        {"completed": False, "steps": [step(0.7, False)]},
    ]
    m = ev.metrics(episodes)
    assert m["episodes"] == 3 and m["placements"] == 5
    assert m["task_success"] == pytest.approx(1 / 3)
    assert m["placement_success"] == pytest.approx(3 / 5)
    assert m["accuracy"] == pytest.approx(4 / 5)  # only the 0.7 that fell is wrong
    assert m["brier"] == pytest.approx((0 + 0.01 + 0.0025 + 0.04 + 0.49) / 5)
    assert m["rollouts"] == 180 and m["rollouts_per_decision"] == pytest.approx(36)
    assert m["seconds_per_decision"] == pytest.approx((1.0 + 2.0 + 0.5 * 3) / 5)


def test_metrics_intervals_and_the_paired_sign_test():
    episodes = [{"episode": e, "completed": e < 3, "steps": [step(0.9, e < 3)]} for e in range(5)]
    m = ev.metrics(episodes)
    assert m["task_success_ci"] == pytest.approx(list(stats.wilson_interval(3, 5)))
    assert m["placement_success_ci"] == pytest.approx(list(stats.wilson_interval(3, 5)))
    assert m["accuracy_ci"] == pytest.approx(list(stats.wilson_interval(3, 5)))  # P = 0.9 everywhere: 3 right
    # Exact two-sided sign test: 5 wins, 0 losses -> 2 / 2^5; a tie split -> 1.
    assert ev.sign_test_p(5, 0) == pytest.approx(0.0625)
    assert ev.sign_test_p(1, 4) == pytest.approx(2 * 6 / 32)
    assert ev.sign_test_p(3, 3) == 1.0 and ev.sign_test_p(0, 0) == 1.0
    other = [{"episode": e, "completed": e in (0, 4), "steps": []} for e in range(5)]
    c = ev.paired_comparison(episodes, other)  # only a: episodes 1, 2; only b: 4; both: 0; neither: 3
    assert (c["wins"], c["losses"], c["ties"], c["episodes"]) == (2, 1, 2, 5)
    assert c["p_value"] == pytest.approx(1.0)
    assert set(ev.comparisons({"centroid": episodes, "centre": other, "com": other})) == {"centre", "com"}


# --- pure episode parts --------------------------------------------------------------------


def test_episode_draws_depend_only_on_seed_and_index():
    cfg = ev.EvalConfig(**SMALL)
    a, b = ev.draw_episode(cfg, 1), ev.draw_episode(cfg, 1)
    assert a.initial == b.initial and a.blocks == b.blocks
    assert ev.draw_episode(cfg, 0).initial != a.initial
    assert 2 <= a.initial.n_blocks <= 3 and len(a.blocks) == 2
    other = ev.EvalConfig(**{**SMALL, "strategies": ("random",), "seed": 5})
    assert ev.draw_episode(other, 1).initial == a.initial  # the strategies do not enter the draws
    np.testing.assert_array_equal(ev.actuation_draw(cfg, 1, 0), ev.actuation_draw(other, 1, 0))
    assert ev.observe(cfg, a.initial, 1, 0) == ev.observe(other, a.initial, 1, 0)
    assert ev.observe(cfg, a.initial, 1, 0) != ev.observe(cfg, a.initial, 1, 1)  # fresh noise per step


def test_near_limit_towers_have_the_drawn_static_margin():
    lo, hi = 0.002, 0.006
    cfg = ev.EvalConfig(**{**SMALL, "blocks": (4, 6), "offset_m": 0.01, "margin_m": (lo, hi)})
    plain = ev.EvalConfig(**{**SMALL, "blocks": (4, 6), "offset_m": 0.01})
    margins = []
    for e in range(4):
        tower = ev.draw_episode(cfg, e).initial
        assert tower == ev.draw_episode(cfg, e).initial  # deterministic
        margin = equilibrium.static_margin(tower)
        assert lo - 1e-6 <= margin <= hi + 1e-6
        margins.append(margin)
        # Same blocks, sizes and offset directions as without margin_m, only the offsets scaled.
        base = ev.draw_episode(plain, e).initial
        assert tower.n_blocks == base.n_blocks
        np.testing.assert_allclose(tower.sizes, base.sizes)
        d, d0 = np.diff(tower.poses[:, :2], axis=0), np.diff(base.poses[:, :2], axis=0)
        scale = np.linalg.norm(d) / np.linalg.norm(d0)
        np.testing.assert_allclose(d, scale * d0, atol=1e-9)
    assert len(set(np.round(margins, 6))) > 1  # the target is drawn per episode
    with pytest.raises(ValueError, match="margin"):
        ev.EvalConfig(margin_m=(0.004, 0.002))


def test_prediction_towers_straddle_the_static_limit_and_the_world_agrees():
    cfg = ev.EvalConfig(**{**SMALL, "blocks": (2, 4), "offset_m": 0.01}, predict_margin_m=(-0.006, 0.006))
    stood, margins = [], []
    with create_backend("mujoco") as world_engine:
        world = ev.World(world_engine)
        for i in range(12):
            tower = ev.draw_tower(cfg, ev.PREDICT_TOWER_STREAM, i, cfg.predict_margin_m)
            assert tower == ev.draw_tower(cfg, ev.PREDICT_TOWER_STREAM, i, cfg.predict_margin_m)
            margin = equilibrium.static_margin(tower)
            assert -0.006 - 1e-6 <= margin <= 0.006 + 1e-6
            fell, _, _ = world.run(tower, tower.poses)
            margins.append(margin)
            stood.append(not fell)
    assert min(margins) < -0.001 and max(margins) > 0.001
    # Away from the limit the world does what the static rule says.
    assert all(s == (m > 0) for s, m in zip(stood, margins) if abs(m) > 0.001)
    with pytest.raises(ValueError, match="prediction margin"):
        ev.EvalConfig(predict_margin_m=(0.004, -0.002))


def test_prediction_metrics_by_hand():
    recs = [
        {"p_stable": 0.9, "stood": True, "static_rule_stands": True, "rollouts": 100, "decision_s": 0.1},
        {"p_stable": 0.4, "stood": False, "static_rule_stands": True, "rollouts": 100, "decision_s": 0.1},
        {"p_stable": 0.6, "stood": False, "static_rule_stands": False, "rollouts": 100, "decision_s": 0.1},
        {"p_stable": 0.2, "stood": True, "static_rule_stands": True, "rollouts": 100, "decision_s": 0.1},
    ]
    m = ev.prediction_metrics(recs)
    assert m["towers"] == 4 and m["stood"] == 2
    assert m["accuracy"] == pytest.approx(0.5)  # right on towers 0 and 1
    assert m["static_rule_accuracy"] == pytest.approx(0.75)  # wrong only on tower 1
    assert m["brier"] == pytest.approx((0.01 + 0.16 + 0.36 + 0.64) / 4)
    assert m["static_rule_brier"] == pytest.approx(0.25)
    assert m["model_vs_static_rule"]["only_model_right"] == 1 and m["model_vs_static_rule"]["only_rule_right"] == 2


def test_com_margins_are_the_static_rule():
    cfg = ev.EvalConfig(**{**SMALL, "blocks": (3, 4)})
    rng = np.random.default_rng(0)
    for e in range(3):
        episode = ev.draw_episode(cfg, e)
        observed = ev.observe(cfg, episode.initial, e, 0)
        block = episode.blocks[0]
        uv = rng.uniform(-0.025, 0.025, (12, 2))
        fast = ev.com_margins(observed, block, uv)
        slow = [equilibrium.static_margin(ev.placed_at(observed, block, tuple(x))) for x in uv]
        np.testing.assert_allclose(fast, slow, atol=1e-12)
        best = ev.com_choice(observed, block)
        best_margin = equilibrium.static_margin(ev.placed_at(observed, block, best))
        assert best_margin >= max(slow) - 1e-9


# --- real runs -----------------------------------------------------------------------------


def test_strategies_see_identical_episodes_and_the_world_backend_is_honoured(tmp_path):
    cfg = ev.EvalConfig(**SMALL, strategies=("centroid", "centre", "random"), model_backend="mujoco",
                        world_backend="pybullet", predict_towers=3, predict_samples=20, predict_baselines=False)
    with create_backend("pybullet") as engine, EmbeddedFarm(workers=1, backend="mujoco") as farm, \
            Client(farm.endpoint) as client:
        world = ev.World(engine)
        results = ev.run_evaluation(cfg, client, world, examples=cfg.episodes)
    assert type(engine).__module__.startswith("stackcause.plugins.pybullet")
    records = results["records"]
    steps = sum(len(ep["steps"]) for eps in records.values() for ep in eps)
    # One world rollout per prediction tower, per drawn initial tower (its settling) and per executed placement.
    assert world.rollouts == cfg.predict_towers + cfg.episodes + steps
    preds = results["predictions"]
    assert [p["tower"] for p in preds] == [0, 1, 2] and all(p["rollouts"] == 20 for p in preds)
    assert results["prediction_metrics"]["towers"] == 3
    for eps in records.values():
        assert [ep["episode"] for ep in eps] == list(range(cfg.episodes))
        for ep in eps:
            for st in ep["steps"]:
                assert st["world_backend"] == "pybullet" and st["model_backend"] == "mujoco"
                assert 0.0 <= st["p_stable"] <= 1.0 and st["rollouts"] + st["rollouts_certified"] > 0
    for e in range(cfg.episodes):
        first = [records[s][e]["steps"][0] for s in cfg.strategies]
        # Same initial tower, same first observation, same block, same actuation draw for every strategy.
        assert all(f["observed"] == first[0]["observed"] for f in first)
        assert all(f["block"] == first[0]["block"] == "p0" for f in first)
        assert all(f["actuation"] == first[0]["actuation"] for f in first)
        assert len({records[s][e]["initial_blocks"] for s in cfg.strategies}) == 1
        # Later steps: the same block sequence and noise draws wherever both strategies got there.
        for s in cfg.strategies:
            for st in records[s][e]["steps"]:
                assert st["block"] == f"p{st['step']}"
                assert st["actuation"] == [float(v) for v in ev.actuation_draw(cfg, e, st["step"])]
    m = results["metrics"]
    assert set(m) == set(cfg.strategies)
    # The baselines' one candidate to the cap, plus the belief samples that conditioning on the observed
    # tower standing rolled out.
    centre_steps = [st for ep in records["centre"] for st in ep["steps"]]
    assert all(st["rollouts"] + st["rollouts_certified"] == cfg.samples_per_candidate + st["given_standing"]["draws"]
               for st in centre_steps)
    assert m["centre"]["rollouts_per_decision"] == np.mean([st["rollouts"] for st in centre_steps])
    report = ev.write_report(results, tmp_path / "report", sweep=[results], examples=1, prediction_sweep=[
        {"sensor_sigma_m": 0.001, "metrics": results["prediction_metrics"]}])
    text = report.read_text()
    assert "| centroid |" in text and "calibration.png" in text and "success_vs_noise.png" in text
    assert "## Stability prediction" in text and (tmp_path / "report" / "prediction_vs_margin.png").exists()
    assert "| 1 | " in text and "| 2 | " in text  # the prediction sweep's rows, the main run's 2 mm among them
    assert (tmp_path / "report" / "calibration.png").stat().st_size > 0
    assert list((tmp_path / "report").glob("example-*.png"))


def test_cli_evaluate_with_the_model_on_pybullet_and_the_world_on_mujoco():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["evaluate", "--episodes", "1", "--blocks", "2..2", "--margin", "0.008..0.008", "--offset", "0.01",
                     "--place", "1", "--grid", "2",
                     "--samples-per-candidate", "10", "--strategy", "centre", "com", "--model-backend", "pybullet",
                     "--world-backend", "mujoco", "--workers", "1", "--predict-towers", "0", "--json"])
    assert code == 0
    results = json.loads(out.getvalue())
    assert results["world_backend"] == "mujoco" and results["config"]["model_backend"] == "pybullet"
    assert results["config"]["margin_m"] == [0.008, 0.008] and results["config"]["offset_m"] == 0.01
    (drawn,) = results["episodes"]
    assert equilibrium.static_margin(parse_tower(drawn["tower"])) == pytest.approx(0.008, abs=1e-6)
    assert results["comparisons"] == {}  # no centroid to pair against
    for s in ("centre", "com"):
        (ep,) = results["records"][s]
        (st,) = ep["steps"]
        assert st["world_backend"] == "mujoco" and st["model_backend"] == "pybullet"
        assert st["given_standing"]["draws"] == 13 and st["given_standing"]["p_tower_stands"] == 1.0  # 8 mm margin
        # the candidate to the cap, and one round of belief samples: simulated or certified
        assert st["rollouts"] + st["rollouts_certified"] == 10 + 13
    assert results["records"]["centre"][0]["steps"][0]["commanded"]["u"] == pytest.approx(0.0)


def test_the_world_hands_on_its_tower_through_observation_conditioning():
    cfg = ev.EvalConfig(**{**SMALL, "blocks": (4, 4), "offset_m": 0.01, "margin_m": (0.004, 0.004)})
    tower = ev.draw_episode(cfg, 0).initial
    noisy = tower.poses.copy()
    noisy[:, 2] -= np.arange(tower.n_blocks) * 3e-6  # interpenetration of a few um, as a solver leaves it
    tilt = np.array([np.sin(np.radians(0.01) / 2), 0.0, 0.0, np.cos(np.radians(0.01) / 2)])
    x, y, z, w = tilt
    for i in range(tower.n_blocks):  # a 0.01 deg tilt about x on top of each block's yaw
        x2, y2, z2, w2 = noisy[i, 3:7]
        noisy[i, 3:7] = [w * x2 + x * w2 + y * z2 - z * y2, w * y2 - x * z2 + y * w2 + z * x2,
                         w * z2 + x * y2 - y * x2 + z * w2, w * w2 - x * x2 - y * y2 - z * z2]
    rested = ev.handed_on(tower.with_poses(noisy))
    np.testing.assert_allclose(rested.poses, tower.poses, atol=1e-9)  # flat, touching, x, y and yaw kept


# --- the information limit and the static baselines (evaluation/bayes.py) -------------------------------


def test_the_bayes_posterior_knows_what_the_generator_knows():
    from stackcause.evaluation import bayes

    cfg = ev.EvalConfig(**{**SMALL, "blocks": (3, 3), "offset_m": 0.01})
    # Without noise the posterior is the observation's own verdict; a tower seen far inside its margin
    # range stands, one seen past it falls.
    for i in range(3):
        tower = ev.draw_tower(cfg, ev.PREDICT_TOWER_STREAM, i, cfg.predict_margin_m)
        margin = equilibrium.static_margin(tower)
        exact = bayes.bayes_probability(cfg, ev.observe(ev.EvalConfig(**{**SMALL, "blocks": (3, 3), "offset_m": 0.01,
                                                                         "sensor_sigma_m": 1e-5}), tower, i, 0),
                                        1e-5, i, samples=200)
        if abs(margin) > 2e-4:
            assert exact["p"] == (1.0 if margin > 0 else 0.0)
    # The prior's density: zero outside the generator's margin range, and the same for a tower at any
    # distance along one ray only through the margin's slope and r^-(D-1) (direction fixed).
    tower = ev.draw_tower(cfg, ev.PREDICT_TOWER_STREAM, 0, cfg.predict_margin_m)
    xy = tower.poses[None, :, :2]
    far = xy * 40  # offsets 40 times as large: past every margin in range
    m = bayes.margins_of(tower, np.concatenate([xy, far]))
    logp = bayes.log_prior(cfg, tower, np.concatenate([xy, far]), m)
    assert np.isfinite(logp[0]) and logp[1] == -np.inf
    # With 2 mm of noise the posterior is a probability, and reproducible.
    seen = ev.observe(cfg, tower, 0, 0)
    a, b = bayes.bayes_probability(cfg, seen, 0.002, 0, samples=500), bayes.bayes_probability(cfg, seen, 0.002, 0, samples=500)
    assert a == b and 0.0 <= a["p"] <= 1.0 and a["ess"] > 10


def test_the_calibrated_rule_is_a_logistic_fit_and_the_belief_rule_uses_the_query_samples():
    from stackcause.evaluation import bayes

    x = np.linspace(-0.01, 0.01, 200)
    y = x > 0.001  # a threshold at 1 mm: the fit's P crosses 0.5 there
    a, b = bayes.fit_logistic(x, y)
    assert a > 0 and -b / a == pytest.approx(0.001, abs=2e-4)
    cfg = ev.EvalConfig(**{**SMALL, "blocks": (2, 2), "offset_m": 0.01})
    tower = ev.draw_tower(cfg, ev.PREDICT_TOWER_STREAM, 1, (0.008, 0.008))  # 8 mm inside: the belief stands
    assert bayes.static_belief_probability(tower, 0.001, 3, 50) == 1.0
    leaning = ev.draw_tower(cfg, ev.PREDICT_TOWER_STREAM, 1, (-0.008, -0.008))
    assert bayes.static_belief_probability(leaning, 0.001, 3, 50) == 0.0
    rule = bayes.calibrate_static_rule(cfg, 0.002, towers=20)
    assert rule.towers == 20 and rule.probability(0.01) > rule.probability(-0.01)


def test_prediction_metrics_report_the_gap_closed_by_hand():
    recs = [{"p_stable": p, "stood": s, "static_rule_stands": r, "rollouts": 10, "decision_s": 0.1,
             "bayes_p": bp, "bayes_ess": 100.0, "static_belief_p": sb, "calibrated_rule_p": cr}
            for p, s, r, bp, sb, cr in [(0.9, True, True, 0.9, 1.0, 0.8), (0.6, False, True, 0.3, 0.6, 0.7),
                                        (0.2, False, False, 0.1, 0.0, 0.2), (0.4, True, False, 0.6, 0.4, 0.3)]]
    m = ev.prediction_metrics(recs)
    # rule accuracy 0.5, model 0.5; Bayes expected accuracy mean(0.9, 0.7, 0.9, 0.6) = 0.775
    assert m["bayes"]["expected_accuracy"] == pytest.approx(0.775)
    assert m["bayes"]["expected_brier"] == pytest.approx((0.09 + 0.21 + 0.09 + 0.24) / 4)
    assert m["gap_closed"]["accuracy"] == pytest.approx(0.0)
    rule_brier, model_brier = 0.5, (0.01 + 0.36 + 0.04 + 0.36) / 4
    assert m["gap_closed"]["brier"] == pytest.approx((rule_brier - model_brier) / (rule_brier - 0.1575))
    assert m["static_belief"]["accuracy"] == pytest.approx(0.5)
    assert m["calibrated_rule"]["model_vs"]["only_model_right"] == 0


def test_mismatch_conditions_change_the_world_or_the_observation_and_nothing_else():
    cfg = ev.EvalConfig(**{**SMALL, "blocks": (3, 3)})
    tower = ev.draw_episode(cfg, 0).initial
    biased = ev.EvalConfig(**{**SMALL, "blocks": (3, 3)}, perception_bias_m=0.001)
    a, b = ev.observe(cfg, tower, 0, 0), ev.observe(biased, tower, 0, 0)
    np.testing.assert_allclose(b.poses[:, 0] - a.poses[:, 0], [0.0, 0.001, 0.002], atol=1e-12)  # a shear
    np.testing.assert_array_equal(b.poses[:, 1], a.poses[:, 1])
    assert ev.EvalConfig(**SMALL, model_sensor_scale=2.0).model_sensor_sigma_m == pytest.approx(2 * SMALL.get(
        "sensor_sigma_m", 0.002))
    with create_backend("mujoco") as engine:
        plain = ev.World(engine)
        off = ev.World.for_config(engine, ev.EvalConfig(**SMALL, world_mass_error=0.3, world_friction_error=0.3))
        assert plain.parameters(tower.scene.bodies) is None
        p = off.parameters(tower.scene.bodies)
        ratio = p.mass_kg[0] / tower.masses
        assert np.all((ratio >= 0.7) & (ratio <= 1.3)) and len(set(np.round(ratio, 9))) == 3
        # fixed per block name: the same block is as heavy in the next tower (with a block added)
        again = off.parameters(tower.with_block(ev.draw_episode(cfg, 0).blocks[0]).scene.bodies)
        np.testing.assert_array_equal(again.mass_kg[0, :3], p.mass_kg[0])
        fell, _, _ = off.run(tower, tower.poses)  # the world runs with them
        assert off.rollouts == 1 and isinstance(fell, bool)
    with pytest.raises(ValueError, match="ensemble"):
        ev.EvalConfig(**SMALL, ensemble=("mujoco",))


def test_the_centroid_and_argmax_choices_are_compared_on_the_same_first_step():
    a = [{"episode": 0, "steps": [{"commanded": {"x": 0.0, "y": 0.0}, "stood": True}]},
         {"episode": 1, "steps": [{"commanded": {"x": 0.01, "y": 0.0}, "stood": True}]}]
    b = [{"episode": 0, "steps": [{"commanded": {"x": 0.0, "y": 0.0005}, "stood": True}]},
         {"episode": 1, "steps": [{"commanded": {"x": 0.0, "y": 0.0}, "stood": False}]}]
    c = ev.choice_difference(a, b)
    assert c["episodes"] == 2 and c["max_mm"] == pytest.approx(10.0) and c["share_over_1mm"] == 0.5
    assert c["where_over_1mm"]["only_first_stood"] == 1 and c["share_over_5mm"] == 0.5
