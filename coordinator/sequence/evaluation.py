"""The sequence task: build towers of 3-8 blocks in a world engine, planning with a model engine.

Each episode is a base tower on the table and a list of 3-8 blocks of mixed footprints, heights and densities.
A robot places them one at a time: it observes the world's tower (sensor noise), decides a pose, executes it
(actuation noise), and the *world* engine settles it. The episode succeeds if every block is placed and the
tower stands after each step. Methods (every decision planned with the *model* engine, in this process, through
the same query plans the farm runs):

- ``greedy``: the paper's rule, one block at a time in the listed order: the placement query's centroid of the
  candidates that clear the threshold (coordinator/placement.py);
- ``greedy-widest``: the same, but in the free-order task the blocks are taken widest footprint first (then
  heaviest): the obvious order heuristic (in the fixed-order task it is the greedy);
- ``planner``: the sequence query (this package) with the blocks left; the first step of its plan is executed,
  then it is asked again (receding horizon). At equal rollouts its search's budget per decision is the greedy's
  mean rollouts per decision in the same run less its standing evidence's samples (so its outcomes, evidence
  included, are about the greedy's); at equal wall time (``planner-wall``) it is stopped, with its best plan
  so far, when it has used the greedy's mean wall time per decision (not reproducible: wall time is not).

Orders: ``fixed`` episodes list the blocks in an order that can be built (every block fits on the one before),
and every method must keep it; ``free`` episodes list them in a random order and the planner (and
``greedy-widest``) may choose. A decision that finds no pose (the block fits no face it could rest on) ends the
episode as a failure.

World noise comes from counter-based streams of its own seed (``eval-observe-<step>``, ``eval-execute-<step>``,
sample index = episode), disjoint from the model's, so every method meets the same world draws.

    python -m coordinator.sequence.evaluation --model mujoco --world pybullet --episodes 20 --seed 1
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stackcause import geometry
from stackcause.backends import create_backend
from stackcause.errors import InvalidInput
from stackcause.noise import ActuationNoise, SensorNoise, perturb_poses, uniforms
from stackcause.physics import SimSettings
from stackcause.stats import sign_test_p
from stackcause.tower import Block, Tower

from ..local import run_plan
from ..queries import PLANNERS
from ..requests import Limits
from . import run_anytime
from .model import drop_block

WORLD_SEED_OFFSET = 5_000_003
SIDES_M = (0.03, 0.04, 0.05, 0.06, 0.07)
HEIGHTS_M = (0.02, 0.03, 0.04)
DENSITY_KG_M3 = (250.0, 1500.0)


FAMILIES = ("mixed", "ledge")


@dataclass(frozen=True)
class TaskConfig:
    family: str = "mixed"
    episodes: int = 20
    min_blocks: int = 3
    max_blocks: int = 8
    order: str = "free"
    seed: int = 1
    sensor_sigma_m: float = 0.002
    actuation_sigma_m: float = 0.003
    greedy_grid: int = 5
    greedy_samples: int = 40
    threshold: float = 0.9
    planner_grid: int = 3
    planner_samples: int = 32
    planner_beam: int = 3
    methods: tuple[str, ...] = ("greedy", "greedy-widest", "planner", "planner-wall")


@dataclass
class Episode:
    index: int
    tower: Tower
    blocks: list[dict[str, Any]]


@dataclass
class Outcome:
    method: str
    episode: int
    success: bool
    placed: int
    blocks: int
    height_m: float
    failure: str | None
    decisions: list[dict[str, Any]] = field(default_factory=list)


def make_episode(cfg: TaskConfig, index: int) -> Episode:
    """An episode of the configured family (:func:`mixed_episode`, :func:`ledge_episode`)."""
    return ledge_episode(cfg, index) if cfg.family == "ledge" else mixed_episode(cfg, index)


def _r(x: float, digits: int = 4) -> float:
    return float(round(float(x), digits))


def ledge_episode(cfg: TaskConfig, index: int) -> Episode:
    """The family where an early pose matters (fixed order). The tower: an 8 x 8 x 3 cm base, a heavy 8 x 8 x 2 cm
    shelf offset 2.5-3.5 cm towards +x or -x, and on it a light 1 cm plate (the ledge) 9-10 cm long, offset
    2.5-3.2 cm further out, past the base's edge, held up by the shelf's weight. The blocks: first a light one
    (2.5-3 cm footprint, 2 cm high, 3-6 g), then a dense one (its footprint no larger, 4-5 cm high, 0.2-0.3 kg: a
    steel block), then up to 6 more (2-2.5 cm footprints, 2-3 cm high, densities 250-1500 kg/m^3), each
    footprint no larger than the one before (an order that can be built).

    The light block stands anywhere on the ledge, so the greedy puts it at the ledge's middle, past the base's
    edge; from there the dense block can reach only about 1 cm inwards, still past the edge, and the whole tower
    tips. Placed first on the ledge's inner end, the light block lets the dense one sit over the base. Whether
    the trap bites depends on the draw (offsets, masses, widths): some episodes leave the greedy room."""
    u = uniforms(cfg.seed, "eval-ledge", np.array([index]), 64)[0]
    span = cfg.max_blocks - cfg.min_blocks + 1
    m = cfg.min_blocks + int(u[0] * span) % span
    sign = 1.0 if u[1] < 0.5 else -1.0
    shelf_x = 0.025 + 0.01 * u[2]
    shelf_mass = 0.25 + 0.1 * u[3]
    ledge_w = 0.09 + 0.01 * u[4]
    ledge_mass = 0.04 + 0.02 * u[5]
    ledge_x = shelf_x + 0.025 + 0.007 * u[6]
    # the shelf and the ledge together stay at least 4 mm inside the base's edge (the tower as given stands)
    limit = 0.04 - 0.004
    com = (shelf_mass * shelf_x + ledge_mass * ledge_x) / (shelf_mass + ledge_mass)
    if com > limit:
        ledge_x = (limit * (shelf_mass + ledge_mass) - shelf_mass * shelf_x) / ledge_mass
    base = [{"name": "base", "size": [0.08, 0.08, 0.03], "mass": 0.4, "position": [0.0, 0.0, 0.015]},
            {"name": "shelf", "size": [0.08, 0.08, 0.02], "mass": _r(shelf_mass, 4),
             "position": [sign * shelf_x, 0.0, 0.04]},
            {"name": "ledge", "size": [_r(ledge_w, 4), 0.08, 0.01], "mass": _r(ledge_mass, 4),
             "position": [sign * ledge_x, 0.0, 0.055]}]
    side = 0.025 + 0.005 * u[7]
    blocks = [{"name": "k0", "size": [_r(side, 4)] * 2 + [0.02], "mass": _r(0.003 + 0.003 * u[8], 4),
               "friction": 0.5}]
    heavy_side = min(side, 0.025)
    blocks.append({"name": "k1", "size": [heavy_side, heavy_side, _r(0.04 + 0.01 * u[9], 4)],
                   "mass": _r(0.2 + 0.1 * u[10], 4), "friction": 0.5})
    prev = heavy_side
    for k in range(2, m):
        side_k = min(prev, 0.02 + 0.005 * u[11 + 3 * k])
        height = 0.02 + 0.01 * u[12 + 3 * k]
        density = DENSITY_KG_M3[0] + u[13 + 3 * k] * (DENSITY_KG_M3[1] - DENSITY_KG_M3[0])
        blocks.append({"name": f"k{k}", "size": [_r(side_k, 4)] * 2 + [_r(height, 4)],
                       "mass": max(_r(side_k * side_k * height * density, 4), 0.005), "friction": 0.5})
        prev = side_k
    from stackcause.tower import parse_tower

    return Episode(index, parse_tower({"blocks": base}), blocks)


def mixed_episode(cfg: TaskConfig, index: int) -> Episode:
    """A base tower (a slab, sometimes with an offset block on it) and 3-8 blocks, from counter-based uniforms."""
    u = uniforms(cfg.seed, "eval-episode", np.array([index]), 64)[0]
    m = cfg.min_blocks + int(u[0] * (cfg.max_blocks - cfg.min_blocks + 1)) % (cfg.max_blocks - cfg.min_blocks + 1)
    base = [{"name": "base", "size": [0.08, 0.08, 0.03], "mass": 0.4, "position": [0.0, 0.0, 0.015]}]
    if u[1] < 0.5:  # an offset block already on the base: where the next blocks go matters more
        dx = (u[2] - 0.5) * 0.03
        base.append({"name": "top", "size": [0.07, 0.07, 0.03], "mass": 0.3, "position": [dx, 0.0, 0.045]})
    blocks = []
    for k in range(m):
        side = SIDES_M[int(u[3 + 3 * k] * len(SIDES_M)) % len(SIDES_M)]
        height = HEIGHTS_M[int(u[4 + 3 * k] * len(HEIGHTS_M)) % len(HEIGHTS_M)]
        density = DENSITY_KG_M3[0] + u[5 + 3 * k] * (DENSITY_KG_M3[1] - DENSITY_KG_M3[0])
        mass = round(side * side * height * density, 4)
        blocks.append({"name": f"k{k}", "size": [side, side, height], "mass": max(mass, 0.005), "friction": 0.5})
    if cfg.order == "fixed":
        blocks.sort(key=lambda b: -b["size"][0])  # an order that can be built: each fits on the one before
    from stackcause.tower import parse_tower

    return Episode(index, parse_tower({"blocks": base}), blocks)


def _observe(cfg: TaskConfig, world: np.ndarray, sizes: np.ndarray, episode: int, step: int) -> np.ndarray:
    sensor = SensorNoise(cfg.sensor_sigma_m, cfg.sensor_sigma_m)
    noisy = perturb_poses(world[None], sensor.draw(cfg.seed + WORLD_SEED_OFFSET, f"eval-observe-{step}",
                                                   np.array([episode]), len(world)))
    return geometry.settle_heights(sizes, noisy)[0]


def _execute(cfg: TaskConfig, backend: Any, world: np.ndarray, sizes: np.ndarray, scene_blocks: list[Block],
             block: dict[str, Any], pose: dict[str, Any], episode: int, step: int) -> tuple[bool, np.ndarray]:
    act = ActuationNoise(cfg.actuation_sigma_m, cfg.actuation_sigma_m)
    wa = act.draw(cfg.seed + WORLD_SEED_OFFSET, f"eval-execute-{step}", np.array([episode]), 1)[0, 0]
    size = np.array(block["size"], dtype=float)
    poses = drop_block(world[None], sizes, size, np.array([[pose["x"] + wa[0], pose["y"] + wa[1]]]),
                       np.array([pose["yaw"] + wa[2]]))
    from stackcause.physics import BlockBody, Scene

    scene = Scene(tuple(b.body for b in scene_blocks) + (BlockBody(block["name"], tuple(block["size"]),
                                                                   float(block["mass"]), float(block["friction"])),))
    out = backend.simulate(scene, poses, SimSettings(record_final_poses=True))
    assert out.final_poses is not None
    return (not bool(out.fell[0])), out.final_poses[0]


def _tower_dict(blocks: list[Block], poses: np.ndarray) -> dict[str, Any]:
    return {"blocks": [dict(b.to_dict(), position=[float(v) for v in p[:3]], orientation=[float(v) for v in p[3:7]])
                       for b, p in zip(blocks, poses)]}


def _noise(cfg: TaskConfig) -> dict[str, Any]:
    return {"sensor_noise": {"sigma_x_m": cfg.sensor_sigma_m, "sigma_y_m": cfg.sensor_sigma_m},
            "actuation_noise": {"sigma_x_m": cfg.actuation_sigma_m, "sigma_y_m": cfg.actuation_sigma_m}}


def run_episode(cfg: TaskConfig, ep: Episode, method: str, model: Any, world_engine: Any,
                budget: int | None = None, wall_s: float | None = None) -> Outcome:
    blocks_world = list(ep.tower.blocks)
    world = ep.tower.poses.copy()
    left = list(ep.blocks)
    if method == "greedy-widest" and cfg.order == "free":  # a fixed order is kept as listed
        left.sort(key=lambda b: (-b["size"][0] * b["size"][1], -b["mass"]))
    decisions = []
    departure: dict[str, Any] = {}
    failure = None
    step = 0
    while left:
        sizes = np.array([b.size_m for b in blocks_world])
        seen = _observe(cfg, world, sizes, ep.index, step)
        tower = _tower_dict(blocks_world, seen)
        seed = 1000 * ep.index + step
        t0 = time.perf_counter()
        try:
            if method.startswith("greedy"):
                block = left[0]
                req = {"tower": tower, "block": block, "grid": cfg.greedy_grid, "threshold": cfg.threshold,
                       "samples_per_candidate": cfg.greedy_samples, "seed": seed, **_noise(cfg)}
                answer = run_plan(PLANNERS["placement"](req, Limits(), 25), model)
                pose = answer["chosen"]
                rollouts = answer["rollouts_simulated"] + answer.get("rollouts_certified", 0)
            else:
                req = {"tower": tower, "blocks": left, "order": cfg.order, "grid": cfg.planner_grid,
                       "samples": cfg.planner_samples, "beam": cfg.planner_beam, "seed": seed,
                       "budget": int(budget or 4000), **_noise(cfg)}
                try:
                    plan = PLANNERS["sequence"](req, Limits(), 25)
                except InvalidInput as exc:
                    if exc.field != "budget":
                        raise
                    plan = PLANNERS["sequence"]({**req, "budget": int(exc.details["limit"])}, Limits(), 25)
                if wall_s is not None:
                    start = time.perf_counter()
                    answer = run_anytime(plan, model, lambda done: time.perf_counter() - start >= wall_s)
                else:
                    answer = run_plan(plan, model)
                pose = answer["execute"]
                block = next(b for b in left if b["name"] == pose["block"])
                rollouts = (answer["rollouts_simulated"] + answer.get("rollouts_certified", 0)
                            + answer["search"].get("certified", 0))
                departure = answer["search"].get("incumbent") or {}
        except InvalidInput as exc:
            failure = f"step {step + 1}: no pose ({exc.field}: {exc.message[:80]})"
            break
        wall = time.perf_counter() - t0
        stood, final = _execute(cfg, world_engine, world, sizes, blocks_world, block, pose, ep.index, step)
        decisions.append({"block": block["name"], "rollouts": rollouts, "wall_s": wall, "stood": stood,
                          "x": pose["x"], "y": pose["y"],
                          "departed": bool(departure.get("departed")) if not method.startswith("greedy") else None})
        if not stood:
            failure = f"step {step + 1}: the world's tower fell"
            break
        blocks_world.append(Block(block["name"], tuple(block["size"]), float(block["mass"]), (0.0, 0.0, 0.0),
                                  friction=float(block["friction"])))
        world = final
        left.remove(block)
        step += 1
    sizes = np.array([b.size_m for b in blocks_world])
    height = float(np.max(world[:, 2] + geometry.half_height(sizes, world[:, 3:7]))) if failure is None else 0.0
    return Outcome(method, ep.index, failure is None, step, len(ep.blocks), height, failure, decisions)


def evaluate(cfg: TaskConfig, model_name: str, world_name: str, log: Any = None) -> dict[str, Any]:
    episodes = [make_episode(cfg, i) for i in range(cfg.episodes)]
    results: dict[str, list[Outcome]] = {}
    with create_backend(model_name) as model, create_backend(world_name) as world:
        for method in cfg.methods:
            budget = wall = None
            if method.startswith("planner"):
                greedy = [d for o in results.get("greedy", []) for d in o.decisions]
                # equal outcomes, the planner's own standing evidence included: its search gets the greedy's mean
                # outcomes per decision less the evidence's samples (the fewest draws the evidence can take)
                budget = (int(statistics.mean(d["rollouts"] for d in greedy)) - cfg.planner_samples) if greedy else None
                if method == "planner-wall":
                    wall = statistics.mean(d["wall_s"] for d in greedy) if greedy else None
                    budget = 250_000  # the wall clock stops it
            outs = []
            for ep in episodes:
                outs.append(run_episode(cfg, ep, method, model, world, budget=budget, wall_s=wall))
                if log:
                    o = outs[-1]
                    log(f"{method} episode {ep.index}: {'ok' if o.success else o.failure} ({o.placed}/{o.blocks})")
            results[method] = outs
    return summarise(cfg, model_name, world_name, results)


def summarise(cfg: TaskConfig, model_name: str, world_name: str, results: dict[str, list[Outcome]]) -> dict[str, Any]:
    out: dict[str, Any] = {"model": model_name, "world": world_name, "config": cfg.__dict__ | {"methods": list(cfg.methods)},
                           "methods": {}}
    for method, outs in results.items():
        decisions = [d for o in outs for d in o.decisions]
        n = len(outs)
        out["methods"][method] = {
            "success": sum(o.success for o in outs) / n,
            "successes": sum(o.success for o in outs),
            "episodes": n,
            "blocks_placed": sum(o.placed for o in outs) / max(1, sum(o.blocks for o in outs)),
            "no_pose_failures": sum(1 for o in outs if o.failure and "no pose" in o.failure),
            "fell_failures": sum(1 for o in outs if o.failure and "fell" in o.failure),
            "mean_height_m": statistics.mean(o.height_m for o in outs),
            "rollouts_per_decision": statistics.mean(d["rollouts"] for d in decisions) if decisions else 0,
            "median_wall_s_per_decision": statistics.median(d["wall_s"] for d in decisions) if decisions else 0,
            "per_episode": [int(o.success) for o in outs],
            "departures": sum(1 for d in decisions if d.get("departed")),  # planner: decisions off the incumbent
            "decisions": len(decisions),
        }
    if "greedy" in results:
        g = results["greedy"]
        for method, outs in results.items():
            if method == "greedy":
                continue
            wins = sum(1 for a, b in zip(outs, g) if a.success and not b.success)
            losses = sum(1 for a, b in zip(outs, g) if b.success and not a.success)
            out["methods"][method]["vs_greedy"] = {"wins": wins, "losses": losses,
                                                   "sign_test_p": sign_test_p(wins, losses)}
    return out


def format_summary(summary: dict[str, Any]) -> str:
    cfg = summary["config"]
    lines = [f"family {cfg.get('family', 'mixed')}, model {summary['model']}, world {summary['world']}, {cfg['episodes']} episodes of "
             f"{cfg['min_blocks']}-{cfg['max_blocks']} blocks, order {cfg['order']}, seed {cfg['seed']}",
             "| method | success | blocks placed | no pose | fell | rollouts/decision | median s/decision | vs greedy (wins/losses, p) |",
             "|---|---|---|---|---|---|---|---|"]
    for method, m in summary["methods"].items():
        vs = m.get("vs_greedy")
        lines.append(f"| {method} | {m['successes']}/{m['episodes']} | {m['blocks_placed']:.2f} | {m['no_pose_failures']} "
                     f"| {m['fell_failures']} | {m['rollouts_per_decision']:.0f} | {m['median_wall_s_per_decision']:.2f} | "
                     + (f"{vs['wins']}/{vs['losses']}, {vs['sign_test_p']:.3f}" if vs else "-") + " |")
    for method, m in summary["methods"].items():
        if method.startswith("planner") and m.get("decisions"):
            lines.append(f"{method}: departed from the incumbent (the greedy's centroid plan) in {m['departures']} of "
                         f"{m['decisions']} decisions")
    return "\n".join(lines)


def counterweight_case(model_name: str, seed: int, offset_m: float = 0.023, heavy_kg: float = 0.09) -> dict[str, Any]:
    """A constructed case for pose look-ahead: a light 2 cm block, then a dense 2 cm block, on a top block
    ``offset_m`` off its support (5 cm cubes). Greedy: each block's centroid pose, one after the other (its
    P(complete) estimated as the product of the two steps' P(stands) on the model); planner: the sequence
    query's P(complete) on the same model. Both at 2 mm / 3 mm noise."""
    from stackcause.tower import parse_block, parse_tower

    noise = {"sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002},
             "actuation_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}}
    tower = {"blocks": [{"name": "b0", "size": [0.05, 0.05, 0.05], "mass": 0.1, "position": [0, 0, 0.025]},
                        {"name": "t", "size": [0.05, 0.05, 0.05], "mass": 0.05, "position": [offset_m, 0, 0.075]}]}
    light = {"name": "L", "size": [0.02, 0.02, 0.02], "mass": 0.005}
    heavy = {"name": "H", "size": [0.02, 0.02, 0.02], "mass": heavy_kg}
    with create_backend(model_name) as be:
        first = run_plan(PLANNERS["placement"]({"tower": tower, "block": light, "grid": 5, "samples_per_candidate": 60,
                                                "seed": seed, **noise}, Limits(), 25), be)
        ch = first["chosen"]
        after = parse_tower(tower, check_physics=False).with_block(parse_block({**light, "position": [ch["x"], ch["y"], ch["z"]]}))
        second = run_plan(PLANNERS["placement"]({"tower": after.to_dict(), "block": heavy, "grid": 5,
                                                 "samples_per_candidate": 60, "seed": seed, **noise}, Limits(), 25), be)
        plan = run_plan(PLANNERS["sequence"]({"tower": tower, "blocks": [light, heavy], "grid": 5, "samples": 64,
                                              "budget": 6000, "seed": seed, **noise}, Limits(), 25), be)
    return {"greedy_x": [ch["x"], second["chosen"]["x"]],
            "greedy_p": [ch["p_stable"], second["chosen"]["p_stable"]],
            "greedy_p_complete": ch["p_stable"] * second["chosen"]["p_stable"],
            "planner_x": [s["x"] for s in plan["plan"]], "planner_p_complete": plan["p_complete"],
            "planner_rollouts": plan["search"]["rollouts_search"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m coordinator.sequence.evaluation", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="mujoco")
    p.add_argument("--world", default="pybullet")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--min-blocks", type=int, default=3)
    p.add_argument("--max-blocks", type=int, default=8)
    p.add_argument("--order", choices=("fixed", "free"), default="free")
    p.add_argument("--family", choices=FAMILIES, default="mixed",
                   help="mixed: towers of mixed blocks (default); ledge: an early pose matters (use --order fixed)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--greedy-samples", type=int, default=40)
    p.add_argument("--greedy-grid", type=int, default=5)
    p.add_argument("--sensor-sigma", type=float, default=0.002)
    p.add_argument("--actuation-sigma", type=float, default=0.003)
    p.add_argument("--planner-samples", type=int, default=32)
    p.add_argument("--methods", nargs="+", default=list(TaskConfig.methods))
    p.add_argument("--json", type=str, default=None, metavar="FILE")
    p.add_argument("-v", "--verbose", action="store_true")
    p.add_argument("--counterweight", action="store_true", help="only the constructed counterweight case")
    args = p.parse_args(argv)
    if args.counterweight:
        print(json.dumps(counterweight_case(args.model, args.seed)))
        return 0
    cfg = TaskConfig(family=args.family, episodes=args.episodes, min_blocks=args.min_blocks, max_blocks=args.max_blocks, order=args.order,
                     seed=args.seed, greedy_samples=args.greedy_samples, greedy_grid=args.greedy_grid,
                     sensor_sigma_m=args.sensor_sigma, actuation_sigma_m=args.actuation_sigma,
                     planner_samples=args.planner_samples,
                     methods=tuple(args.methods))
    log = (lambda line: print(line, file=sys.stderr, flush=True)) if args.verbose else None
    t0 = time.perf_counter()
    summary = evaluate(cfg, args.model, args.world, log)
    summary["elapsed_s"] = time.perf_counter() - t0
    print(format_summary(summary))
    print(f"({summary['elapsed_s']:.0f} s)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(summary, fh)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
