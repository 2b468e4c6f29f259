"""What the evaluation runs: the strategies' decisions through the API, episodes and stability predictions.

The evaluation is a client of the stackcause API (the model: placement and stability
queries through :class:`stackcause.client.Client` or anything with the same methods)
plus a world (:class:`~stackcause.evaluation.model.World`, an engine in this process).

Strategies (every one gets its P(stands) from the same model query type, so
accuracy and Brier are comparable):

- ``centroid`` (the paper's threshold-centroid) and ``argmax``: a placement
  query over the grid;
- ``centre``, ``com``, ``random``: the baselines of :mod:`.baselines`, whose
  P(stands) is a placement query with the one explicit candidate (``candidates``),
  sampled to the cap with the same common random numbers.

Every placement query's belief is conditioned on the observed tower standing unless
``given_standing`` is off. Stability prediction (``predict_towers``): towers drawn like
the episodes' but with the static margin uniform in ``predict_margin_m`` (below zero they
topple), observed with the sensor noise; the model's P(stands | z0, do(NULL)) (a stability
query) against one world rollout of the true tower, beside the static rule on the observation.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Protocol

import numpy as np

from stackcause import equilibrium
from stackcause.coordinator.requests import MAX_SEED
from stackcause.noise import TowerPrior
from stackcause.tower import Block, Tower

from . import bayes
from .baselines import com_choice, random_choice
from .metrics import choice_difference, comparisons, metrics, prediction_metrics
from .safe_region import safe_region_measure
from .model import (GRID_STRATEGIES, PREDICT_QUERY_STREAM, PREDICT_SENSOR_STREAM, PREDICT_TOWER_STREAM,
                    PRIOR_SENSOR_STREAM, PRIOR_TOWER_STREAM, EvalConfig,
                    Episode, World, _u, actuation_draw, draw_episode, draw_tower, executed_poses, handed_on, observe,
                    query_seed, settle_in_world)

class Model(Protocol):
    def placement(self, tower: Any, block: Any, **kw: Any) -> dict[str, Any]: ...

    def stability(self, tower: Any, **kw: Any) -> dict[str, Any]: ...

    def stability_ensemble(self, tower: Any, backends: list[str], **kw: Any) -> dict[str, Any]: ...



def decide(cfg: EvalConfig, model: Model, strategy: str, observed: Tower, block: Block, e: int, t: int) -> dict[str, Any]:
    """Ask the model for the strategy's placement and its P(stands); returns the placement answer."""
    common = dict(
        threshold=cfg.threshold, samples_per_candidate=cfg.samples_per_candidate,
        sensor_sigma_m=cfg.model_sensor_sigma_m, actuation_sigma_m=cfg.actuation_sigma_m,
        seed=query_seed(cfg, e, t), backend=cfg.model_backend, given_standing=cfg.given_standing,
    )
    block_dict = {k: v for k, v in block.to_dict().items() if k != "position" and k != "orientation"}
    if strategy in GRID_STRATEGIES:
        return model.placement(observed, block_dict, grid=cfg.grid, strategy=strategy, **common)
    if strategy == "centre":
        uv = (0.0, 0.0)
    elif strategy == "com":
        uv = com_choice(observed, block)
    elif strategy == "random":
        uv = random_choice(cfg, observed, block, e, t)
    else:
        raise ValueError(f"unknown strategy {strategy!r}")
    return model.placement(observed, block_dict, grid=1, candidates=[list(uv)], strategy="argmax", impute="none",
                           **common)


def run_episode(cfg: EvalConfig, model: Model, world: World, strategy: str, episode: Episode, start: Tower,
                keep_answers: bool = False) -> dict[str, Any]:
    """One strategy on one episode from the world-settled initial tower ``start``."""
    true_tower = start
    steps: list[dict[str, Any]] = []
    completed = True
    for t, block in enumerate(episode.blocks):
        observed = observe(cfg, true_tower, episode.index, t)
        began = time.monotonic()
        answer = decide(cfg, model, strategy, observed, block, episode.index, t)
        decision_s = time.monotonic() - began
        ch = answer["chosen"]
        wa = actuation_draw(cfg, episode.index, t)
        poses, on_tower = executed_poses(true_tower, block, np.array([ch["x"], ch["y"]]), np.array(ch["orientation"]), wa)
        fell, final, disp = world.run(true_tower, poses, block)
        stood = on_tower and not fell
        step = {
            "step": t,
            "blocks_before": true_tower.n_blocks,
            "block": block.name,
            "commanded": {"x": ch["x"], "y": ch["y"], "yaw": ch["yaw"], "u": ch["u"], "v": ch["v"]},
            "actuation": [float(v) for v in wa],
            "p_stable": float(answer["p_stable"]),
            "ci": [float(v) for v in answer["ci"]],
            "cleared": len(answer["cleared"]) if strategy in GRID_STRATEGIES else None,
            "rollouts": int(answer.get("rollouts_simulated", answer["rollouts"])),  # simulated by the model
            "rollouts_certified": int(answer.get("rollouts_certified", 0)),  # settled by the oracle instead
            "decision_s": decision_s,
            "model_backend": answer.get("backend"),
            "given_standing": answer.get("given_standing"),
            "world_backend": world.name,
            "outcome": "stood" if stood else ("missed" if not on_tower else "fell"),
            "stood": stood,
            "max_displacement_m": disp,
        }
        if keep_answers:
            step["observed"] = observed.to_dict()
            step["answer"] = answer
        steps.append(step)
        if not stood:
            completed = False
            break
        true_tower = handed_on(true_tower.with_block(block).with_poses(final))
    return {"episode": episode.index, "strategy": strategy, "initial_blocks": start.n_blocks,
            "completed": completed, "placed": sum(s["stood"] for s in steps), "steps": steps}


def learned_prior(cfg: EvalConfig) -> TowerPrior:
    """The model's prior learned from ``cfg.prior_towers`` observed towers of the prediction population
    (their own streams, none of them a prediction tower), with the sensor sigma the model is told."""
    seen = []
    for i in range(cfg.prior_towers):
        tower = draw_tower(cfg, PRIOR_TOWER_STREAM, i, cfg.predict_margin_m)
        seen.append(observe(cfg, tower, i, 0, stream=PRIOR_SENSOR_STREAM).poses[:, :2])
    return TowerPrior.learn(seen, cfg.model_sensor_sigma_m)


def run_predictions(cfg: EvalConfig, model: Model, world: World,
                    log: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """Stability prediction on ``cfg.predict_towers`` drawn towers: model P(stands | z0) against the world.

    Beside the model (``predict_baselines``): the static rule on the observation, the Bayes-optimal
    P(stands | z0) under the generator's prior, the static rule on the model's own belief and the calibrated
    static rule (evaluation/bayes.py). With ``cfg.ensemble`` the model's query runs on each of those backends
    on the same samples and the record keeps each one's P and their disagreement."""
    if cfg.predict_towers == 0:
        return []
    sigma = cfg.model_sensor_sigma_m
    options: dict[str, Any] = {}
    prior = learned_prior(cfg) if cfg.model_prior == "learned" else TowerPrior()
    if not prior.is_flat:
        options["tower_prior"] = prior.to_dict()
    if cfg.model_physical:
        options["physical"] = dict(cfg.model_physical)
    calibrated = (bayes.calibrate_static_rule(cfg, cfg.sensor_sigma_m, cfg.calibration_towers)
                  if cfg.predict_baselines else None)
    out = []
    for i in range(cfg.predict_towers):
        tower = draw_tower(cfg, PREDICT_TOWER_STREAM, i, cfg.predict_margin_m)
        fell, _, disp = world.run(tower, tower.poses)
        observed = observe(cfg, tower, i, 0, stream=PREDICT_SENSOR_STREAM)
        seed = int(_u(cfg, PREDICT_QUERY_STREAM, i, 1)[0] * (MAX_SEED - 1))
        began = time.monotonic()
        ensemble = None
        if cfg.ensemble:
            ensemble = model.stability_ensemble(observed, list(cfg.ensemble), samples=cfg.predict_samples,
                                                sensor_sigma_m=sigma, seed=seed, **options)
            answer = ensemble["answers"][cfg.ensemble[0]]
        else:
            answer = model.stability(observed, samples=cfg.predict_samples, sensor_sigma_m=sigma, seed=seed,
                                     backend=cfg.model_backend, **options)
        decision_s = time.monotonic() - began
        observed_margin = equilibrium.static_margin(observed)
        rec: dict[str, Any] = {
            "tower": i,
            "blocks": tower.n_blocks,
            "static_margin_m": equilibrium.static_margin(tower),
            "observed_static_margin_m": observed_margin,
            "static_rule_stands": observed_margin is not None and observed_margin > 0,
            "p_stable": float(answer["p_stable"]),
            "ci": [float(v) for v in answer["ci"]],
            "rollouts": int(answer["rollouts"]),
            "decision_s": decision_s,
            "stood": not fell,
            "max_displacement_m": disp,
        }
        if ensemble is not None:
            rec["ensemble"] = {b: v["p_stable"] for b, v in ensemble["backends"].items()}
            rec["ensemble_disagreeing_samples"] = ensemble["disagreeing_samples"]
        if cfg.predict_baselines:
            b = bayes.bayes_probability(cfg, observed, cfg.sensor_sigma_m, i)
            rec["bayes_p"], rec["bayes_ess"] = b["p"], b["ess"]
            rec["static_belief_p"] = bayes.static_belief_probability(observed, sigma, seed, cfg.predict_samples, prior)
            rec["calibrated_rule_p"] = calibrated.probability(observed_margin)  # type: ignore[union-attr]
        out.append(rec)
        if log and (i + 1) % 10 == 0:
            log(f"prediction: {i + 1}/{cfg.predict_towers} towers")
    if calibrated is not None:
        out[0]["calibrated_rule"] = calibrated.to_dict()
    if "tower_prior" in options:
        out[0]["tower_prior"] = options["tower_prior"]
    return out


def run_evaluation(cfg: EvalConfig, model: Model, world: World, *, examples: int = 0,
                   log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every strategy on the same episodes. ``examples``: keep full answers of the first episodes."""
    started = time.monotonic()
    predictions = run_predictions(cfg, model, world, log=log)
    records: dict[str, list[dict[str, Any]]] = {s: [] for s in cfg.strategies}
    skipped = []
    initial = []
    first: dict[int, tuple[Tower, Block]] = {}  # the true tower and block of each episode's first step
    for e in range(cfg.episodes):
        episode = draw_episode(cfg, e)
        start = settle_in_world(world, episode)
        initial.append({"episode": e, "blocks": episode.initial.n_blocks, "tower": episode.initial.to_dict(),
                        "place": [b.name for b in episode.blocks], "stood_in_world": start is not None})
        if start is None:
            skipped.append(e)
            continue
        first[e] = (start, episode.blocks[0])
        for s in cfg.strategies:
            rec = run_episode(cfg, model, world, s, episode, start, keep_answers=e < examples)
            records[s].append(rec)
            if log:
                last = rec["steps"][-1]
                log(f"episode {e + 1}/{cfg.episodes} {s:8s}: {'completed' if rec['completed'] else 'FAILED'} "
                    f"({rec['placed']}/{cfg.place} placed; last P = {last['p_stable']:.2f}, {last['outcome']})")
    return {
        "config": cfg.to_dict(),
        "world_backend": world.name,
        "world_rollouts": world.rollouts,
        "episodes": initial,
        "skipped_episodes": skipped,
        "metrics": {s: metrics(records[s]) for s in cfg.strategies},
        "comparisons": comparisons(records),
        "centroid_vs_argmax": (choice_difference(records["centroid"], records["argmax"])
                               if "centroid" in records and "argmax" in records else None),
        "safe_region": (safe_region_measure(first, records)
                        if "centroid" in records and "argmax" in records else None),
        "records": records,
        "predictions": predictions,
        "prediction_metrics": prediction_metrics(predictions) if predictions else None,
        "elapsed_s": time.monotonic() - started,
    }


def strip_answers(results: dict[str, Any]) -> dict[str, Any]:
    """The results without the full placement answers (for --json)."""
    out = dict(results)
    out["records"] = {
        s: [{**ep, "steps": [{k: v for k, v in st.items() if k not in ("answer", "observed")} for st in ep["steps"]]}
            for ep in eps]
        for s, eps in results["records"].items()
    }
    return out
