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
from stackcause.tower import Block, Tower

from .baselines import com_choice, random_choice
from .metrics import comparisons, metrics, prediction_metrics
from .model import (GRID_STRATEGIES, PREDICT_QUERY_STREAM, PREDICT_SENSOR_STREAM, PREDICT_TOWER_STREAM, EvalConfig,
                    Episode, World, _u, actuation_draw, draw_episode, draw_tower, executed_poses, handed_on, observe,
                    query_seed, settle_in_world)

class Model(Protocol):
    def placement(self, tower: Any, block: Any, **kw: Any) -> dict[str, Any]: ...

    def stability(self, tower: Any, **kw: Any) -> dict[str, Any]: ...



def decide(cfg: EvalConfig, model: Model, strategy: str, observed: Tower, block: Block, e: int, t: int) -> dict[str, Any]:
    """Ask the model for the strategy's placement and its P(stands); returns the placement answer."""
    common = dict(
        threshold=cfg.threshold, samples_per_candidate=cfg.samples_per_candidate,
        sensor_sigma_m=cfg.sensor_sigma_m, actuation_sigma_m=cfg.actuation_sigma_m,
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


def run_predictions(cfg: EvalConfig, model: Model, world: World,
                    log: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """Stability prediction on ``cfg.predict_towers`` drawn towers: model P(stands | z0) against the world."""
    out = []
    for i in range(cfg.predict_towers):
        tower = draw_tower(cfg, PREDICT_TOWER_STREAM, i, cfg.predict_margin_m)
        fell, _, disp = world.run(tower, tower.poses)
        observed = observe(cfg, tower, i, 0, stream=PREDICT_SENSOR_STREAM)
        began = time.monotonic()
        answer = model.stability(observed, samples=cfg.predict_samples, sensor_sigma_m=cfg.sensor_sigma_m,
                                 seed=int(_u(cfg, PREDICT_QUERY_STREAM, i, 1)[0] * (MAX_SEED - 1)),
                                 backend=cfg.model_backend)
        observed_margin = equilibrium.static_margin(observed)
        out.append({
            "tower": i,
            "blocks": tower.n_blocks,
            "static_margin_m": equilibrium.static_margin(tower),
            "observed_static_margin_m": observed_margin,
            "static_rule_stands": observed_margin is not None and observed_margin > 0,
            "p_stable": float(answer["p_stable"]),
            "ci": [float(v) for v in answer["ci"]],
            "rollouts": int(answer["rollouts"]),
            "decision_s": time.monotonic() - began,
            "stood": not fell,
            "max_displacement_m": disp,
        })
        if log and (i + 1) % 10 == 0:
            log(f"prediction: {i + 1}/{cfg.predict_towers} towers")
    return out


def run_evaluation(cfg: EvalConfig, model: Model, world: World, *, examples: int = 0,
                   log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every strategy on the same episodes. ``examples``: keep full answers of the first episodes."""
    started = time.monotonic()
    predictions = run_predictions(cfg, model, world, log=log)
    records: dict[str, list[dict[str, Any]]] = {s: [] for s in cfg.strategies}
    skipped = []
    initial = []
    for e in range(cfg.episodes):
        episode = draw_episode(cfg, e)
        start = settle_in_world(world, episode)
        initial.append({"episode": e, "blocks": episode.initial.n_blocks, "tower": episode.initial.to_dict(),
                        "place": [b.name for b in episode.blocks], "stood_in_world": start is not None})
        if start is None:
            skipped.append(e)
            continue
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
