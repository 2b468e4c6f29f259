"""The prediction protocol in regimes where physics might matter (evaluation/regimes.py, bench/regimes.py) and
the exact safe region of first placements (evaluation/safe_region.py), on real engines and a real farm."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import regimes as bench_regimes
from bench import suites
from stackcause import Client, equilibrium, geometry
from stackcause.backends import create_backend
from stackcause.coordinator.embedded import EmbeddedFarm
from stackcause.evaluation import EvalConfig, draw_episode
from stackcause.evaluation.baselines import com_margins, support_grid
from stackcause.evaluation.regimes import (Population, RegimeConfig, belief_samples, drop_settings,
                                           fit_logistic_multi, logistic, observe, regime_metrics, released,
                                           run_regime, static_verdicts)
from stackcause.evaluation.safe_region import commanded_margin, exact_region, safe_region_measure
from stackcause.physics import SimSettings


def test_static_verdicts_follow_the_oracle_on_trees_and_on_several_blocks_per_level():
    for row in suites.levels(3, seed=2) + suites.columns(3, seed=2) + suites.bridges(2, seed=2):
        samples = belief_samples(row.tower, 0.002, 5, 12)
        verdicts = static_verdicts(row.tower, samples)
        expected = [equilibrium.margin_exceeds(row.tower.with_poses(p), 0.0) for p in samples]
        assert verdicts.tolist() == expected


def test_a_release_raises_the_last_block_clear_of_its_rest_by_the_height():
    t = suites.columns(1, seed=4)[0].tower
    for tilt in (0.0, 4.0):
        p = released(t.poses, t.sizes, 0.02, tilt, 0.3)
        assert np.allclose(p[:-1], t.poses[:-1])
        rest_bottom = t.poses[-1, 2] - geometry.half_height(t.sizes[-1], t.poses[-1, 3:7])
        bottom = p[-1, 2] - geometry.half_height(t.sizes[-1], p[-1, 3:7])
        assert bottom == pytest.approx(rest_bottom + 0.02, abs=1e-9)
        assert math.degrees(float(geometry.tilt_from_vertical_rad(p[-1, 3:7]))) == pytest.approx(tilt, abs=1e-6)


def test_a_drop_topples_towers_the_static_rule_calls_standing_in_both_engines():
    rows = [r for r in suites.columns(40, seed=3) if r.stands]
    fell = {}
    for name in ("mujoco", "pybullet"):
        with create_backend(name) as engine:
            fell[name] = [bool(engine.simulate(r.tower.scene, released(r.tower.poses, r.tower.sizes, 0.03, 0.0, 0.0)[None],
                                               drop_settings()).fell[0]) for r in rows]
            at_rest = [bool(engine.simulate(r.tower.scene, r.tower.poses[None], SimSettings()).fell[0]) for r in rows]
            assert sum(at_rest) <= 1  # at rest the engines follow the static rule
    both = [a and b for a, b in zip(fell["mujoco"], fell["pybullet"])]
    assert sum(both) >= 2  # statically standing, toppled by the release in both engines


def test_the_observation_keeps_side_by_side_blocks_and_is_counter_based():
    t = suites.levels(1, seed=1)[0].tower
    a, b = observe(t, 0.002, 3, 17), observe(t, 0.002, 3, 17)
    assert np.array_equal(a.poses, b.poses)
    assert not np.array_equal(a.poses, observe(t, 0.002, 3, 18).poses)
    assert np.abs(a.poses[:, :2] - t.poses[:, :2]).max() < 0.02


def test_the_calibrated_rule_with_two_features_recovers_a_logistic():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4000, 2))
    p = 1 / (1 + np.exp(-(2.0 * x[:, 0] - 1.0 * x[:, 1] + 0.5)))
    y = rng.random(4000) < p
    coef = fit_logistic_multi(x, y)
    assert coef == pytest.approx([2.0, -1.0, 0.5], abs=0.2)
    assert logistic(coef, [0.0, 0.0]) == pytest.approx(1 / (1 + math.exp(-coef[2])))


def test_regime_metrics_by_hand():
    recs = [{"stood": s, "p_model": pm, "p_rule_on_belief": pr, "p_static_rule": ps, "p_calibrated": 0.5,
             "p_oracle_on_truth": float(s), "samples_simulator_vs_static_disagree": 2}
            for s, pm, pr, ps in ((True, 0.9, 0.4, 0.0), (False, 0.2, 0.2, 1.0), (True, 0.6, 0.7, 1.0))]
    m = regime_metrics(recs)
    assert m["model"]["accuracy"] == 1.0 and m["static_rule"]["accuracy"] == pytest.approx(1 / 3)
    assert m["model_vs_static_rule"] == {"model_only": 2, "other_only": 0, "p": 0.5}
    assert m["model_vs_rule_on_belief"]["model_only"] == 1
    assert m["lead_over_static_rule"] == pytest.approx(2 / 3)
    assert m["model"]["brier"] == pytest.approx((0.01 + 0.04 + 0.16) / 3)


def test_drops_run_the_model_engine_on_the_belief_and_the_world_on_the_truth():
    pop = bench_regimes.population("drops", 6, 6, seed=0)
    assert pop.release is not None and len(pop.towers) == 6
    cfg = RegimeConfig(samples=16, seed=0)
    with create_backend("pybullet") as world, create_backend("mujoco") as engine:
        out = run_regime(cfg, pop, world, model_engine=engine)
        again = run_regime(cfg, pop, world, model_engine=engine)
    assert [r["p_model"] for r in out["records"]] == [r["p_model"] for r in again["records"]]
    for r in out["records"]:
        assert 0.0 <= r["p_model"] <= 1.0 and r["release"][0] >= 0.005
        assert r["p_static_rule"] == float(r["observed_margin_m"] > 0)
    assert out["metrics"]["towers"] == 6
    with pytest.raises(ValueError, match="model_engine"):
        run_regime(cfg, pop, world=None)  # type: ignore[arg-type]


def test_at_rest_regimes_query_a_real_farm_every_sample_simulated():
    pop = Population("bridges", [r.tower for r in suites.bridges(3, seed=5)], [r.tower for r in suites.bridges(3, seed=6)])
    cfg = RegimeConfig(samples=20, seed=1)
    with create_backend("pybullet") as world, EmbeddedFarm(workers=1, backend="mujoco") as farm, \
            Client(farm.endpoint, timeout_s=300) as client:
        out = run_regime(cfg, pop, world, model=client)
    for r in out["records"]:
        # the model's P and the rule on the same belief differ only on the samples where the verdicts differ
        assert abs(r["p_model"] - r["p_rule_on_belief"]) <= r["samples_simulator_vs_static_disagree"] / 20 + 1e-12
    assert out["metrics"]["towers"] == 3


# --- the exact safe region ----------------------------------------------------------------


def _yawed_episode(e: int):
    cfg = EvalConfig(episodes=10, blocks=(2, 4), margin_m=(0.001, 0.004), yaw_offset_rad=0.8, offset_m=0.01, place=1)
    ep = draw_episode(cfg, e)
    return ep.initial, ep.blocks[0]


def test_the_exact_safe_region_is_convex_so_its_centroid_is_inside_it():
    for e in range(8):
        tower, block = _yawed_episode(e)
        region = exact_region(tower, block, resolution=41)
        assert region["share"] > 0
        assert 0 < region["centroid_margin_m"] <= region["deepest_margin_m"] + 1e-12
        # convexity on the grid: the midpoint of any two safe points is safe
        g = support_grid(tower, block)
        hu, hv = g.half_extents
        uv = np.stack(np.meshgrid(np.linspace(-hu, hu, 21), np.linspace(-hv, hv, 21)), -1).reshape(-1, 2)
        safe = uv[com_margins(tower, block, uv) > 0]
        rng = np.random.default_rng(e)
        i, j = rng.integers(0, len(safe), (2, 200))
        assert np.all(com_margins(tower, block, 0.5 * (safe[i] + safe[j])) > -1e-12)


def test_commanded_margin_is_the_static_margin_with_the_block_at_the_command():
    tower, block = _yawed_episode(1)
    g = support_grid(tower, block)
    uv = np.array([0.004, -0.003])
    xy = g.centre + uv[0] * np.array([math.cos(g.frame_yaw), math.sin(g.frame_yaw)]) \
        + uv[1] * np.array([-math.sin(g.frame_yaw), math.cos(g.frame_yaw)])
    assert commanded_margin(tower, block, xy) == pytest.approx(float(com_margins(tower, block, uv[None])[0]), abs=1e-12)


def test_the_safe_region_measure_counts_commands_outside_and_near_the_edge():
    tower, block = _yawed_episode(2)
    region = exact_region(tower, block)
    g = support_grid(tower, block)

    def record(uv, stood):
        c, s = math.cos(g.frame_yaw), math.sin(g.frame_yaw)
        xy = g.centre + uv[0] * np.array([c, s]) + uv[1] * np.array([-s, c])
        return [{"episode": 0, "steps": [{"commanded": {"x": xy[0], "y": xy[1]}, "p_stable": 0.9, "stood": stood}]}]

    inside = region["centroid_uv"]
    outside = [g.half_extents[0], g.half_extents[1]]  # a corner of the face
    out = safe_region_measure({0: (tower, block)}, {"centroid": record(inside, True), "argmax": record(outside, False)})
    margin_out = float(com_margins(tower, block, np.array([outside]))[0])
    assert out["centroid"]["outside"] == 0 and out["centroid"]["first_placement_stood"] == 1
    assert out["argmax"]["outside"] == int(margin_out <= 0)
    assert out["argmax_shallower_than_centroid"] == 1
