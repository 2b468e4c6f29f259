"""Per-rollout engine cost: the lean per-check code against the former code and the pre-issue-11 defaults.

    python -m bench.bench_engines [--seed 0] [--repeats 3] [--engines mujoco,pybullet]
                                  [--rollouts 200] [--pybullet-rollouts 10] [--quick] [--out FILE]
                                  [--pybullet-residuals 1e-7 1e-6 1e-5]

For examples/tower5.json, a 5-cube staircase 4 mm inside its limit and an aligned 20-cube column, under
2 mm sensor noise (``--seed`` draws it), each engine runs the same rollouts in jobs of 25 (as a worker
does), in one process on one core, three ways, **interleaved** (the order rotates every round; medians of
the per-round ratios are quoted):

- ``new``: the current code at the current defaults (issue 11's settings);
- ``old code``: the same defaults on the former per-check code (bench/engine_reference.py: MuJoCo's
  ``ReferenceTermination``, PyBullet one ``stepSimulation`` per step);
- ``pre-11``: the defaults before issue 11 (bench/fidelity.py's ``<engine>-previous``: MuJoCo without
  snapping and without the rest rule's tilt check, PyBullet at 480 Hz / 100 iterations) on the former code.

Cost is CPU seconds per rollout; ``old/new`` > 1 means the new code is cheaper, ``pre-11/new`` >= 1 means
the correct settings cost no more than the old ones did. ``new`` and ``old code`` must give bit-identical
outcomes (checked, every field). A last pass splits ``new``'s time into the engine's stepping calls (C) and
everything else (Python and numpy: the checks, snapping, building worlds). ``--pybullet-residuals``
also times one PyBullet step at other solver residual thresholds (what the solver's work costs).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from bench.bench_placement import staircase
from bench.engine_reference import reference_path
from bench.fidelity import CONFIGS
from stackcause.backends import create_backend
from stackcause.noise import SensorNoise, sample_true_states
from stackcause.physics import RolloutOutcomes, SimSettings
from stackcause.tower import Tower, load_tower, parse_tower

JOB = 25
REPO = Path(__file__).resolve().parents[1]
FIELDS = ("fell", "block_fell", "max_displacement_m", "max_tilt_deg", "sim_time_s", "final_poses")


def towers() -> dict[str, Tower]:
    column = {"blocks": [{"name": f"b{k}", "size": [0.05] * 3, "mass": 0.1, "position": [0.0, 0.0, 0.025 + 0.05 * k]}
                         for k in range(20)]}
    return {"tower5": load_tower(REPO / "examples" / "tower5.json"),
            "staircase5-4mm": parse_tower(staircase()),
            "column20": parse_tower(column)}


def run_jobs(backend, tower: Tower, poses: np.ndarray, settings: SimSettings) -> RolloutOutcomes:
    return RolloutOutcomes.concatenate([backend.simulate(tower.scene, poses[lo:lo + JOB], settings)
                                        for lo in range(0, len(poses), JOB)])


def identical(a: RolloutOutcomes, b: RolloutOutcomes) -> bool:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if (x is None) != (y is None) or (x is not None and not np.array_equal(x, y)):
            return False
    return True


def stepping_share(engine: str, work: Callable[[], Any]) -> float:
    """The share of ``work``'s CPU time spent inside the engine's stepping calls."""
    spent = [0.0]
    if engine == "mujoco":
        from mujoco import batch as mjbatch

        owner, name = mjbatch.Batch, "step"
    else:
        import pybullet

        owner, name = pybullet, "stepSimulation"
    real = getattr(owner, name)

    def timed(*args, **kwargs):
        t0 = time.process_time()
        try:
            return real(*args, **kwargs)
        finally:
            spent[0] += time.process_time() - t0

    setattr(owner, name, timed)
    try:
        t0 = time.process_time()
        work()
        total = time.process_time() - t0
    finally:
        setattr(owner, name, real)
    return spent[0] / total


def bench_engine(engine: str, rollouts: int, repeats: int, seed: int) -> dict:
    previous = CONFIGS[f"{engine}-previous"]
    arms = {"new": (create_backend(engine), SimSettings(), False),
            "old code": (create_backend(engine), SimSettings(), True),
            "pre-11": (create_backend(engine, **previous.options), previous.sim_settings(), True)}
    results: dict = {}
    try:
        for label, tower in towers().items():
            poses = sample_true_states(tower.poses, tower.sizes, SensorNoise.isotropic(0.002), seed,
                                       np.arange(rollouts))
            for backend, settings, old in arms.values():  # compile models, warm caches
                with reference_path() if old else _nothing():
                    backend.simulate(tower.scene, poses[:2], settings)
            times: dict[str, list[float]] = {a: [] for a in arms}
            outs: dict[str, RolloutOutcomes] = {}
            order = list(arms)
            for r in range(repeats):
                for name in order[r % len(order):] + order[:r % len(order)]:
                    backend, settings, old = arms[name]
                    with reference_path() if old else _nothing():
                        t0 = time.process_time()
                        outs[name] = run_jobs(backend, tower, poses, settings)
                        times[name].append((time.process_time() - t0) / rollouts)
            ratio_old = statistics.median(o / n for o, n in zip(times["old code"], times["new"]))
            ratio_pre = statistics.median(p / n for p, n in zip(times["pre-11"], times["new"]))
            share = stepping_share(engine, lambda: run_jobs(arms["new"][0], tower, poses, SimSettings()))
            row = {"new_ms": 1e3 * statistics.median(times["new"]),
                   "old_code_ms": 1e3 * statistics.median(times["old code"]),
                   "pre11_ms": 1e3 * statistics.median(times["pre-11"]),
                   "old_over_new": ratio_old, "pre11_over_new": ratio_pre,
                   "identical": identical(outs["new"], outs["old code"]),
                   "p_fell": float(outs["new"].fell.mean()), "p_fell_pre11": float(outs["pre-11"].fell.mean()),
                   "mean_sim_time_s": float(outs["new"].sim_time_s.mean()),
                   "stepping_share": share}
            results[label] = row
            print(f"{engine:9s} {label:15s} {row['new_ms']:8.2f} {row['old_code_ms']:8.2f} {row['pre11_ms']:8.2f}"
                  f" {ratio_old:8.2f} {ratio_pre:8.2f} {'yes' if row['identical'] else 'NO':>9s}"
                  f" {share:8.0%} {row['p_fell']:6.2f}", flush=True)
    finally:
        for backend, _, _ in arms.values():
            backend.close()
    return results


def pybullet_step_cost(thresholds: list[float], steps: int = 400, repeats: int = 3) -> dict:
    """CPU microseconds per PyBullet step of the resting tower5 and staircase at the default settings but
    the solver's residual threshold (Bullet stops iterating below it, so it, not the iteration cap, sets
    the solver's work), and at 1 and 50 iterations (the default cap is 150), best of ``repeats``;
    information for docs/engines-pybullet.md, not a default."""
    import pybullet as pb

    from stackcause.plugins.pybullet_engine import EngineSettings, RolloutPlan, build_world

    client = pb.connect(pb.DIRECT)
    out: dict = {}
    try:
        for label, tower in list(towers().items())[:2]:
            plan, pose = RolloutPlan.for_scene(tower.scene), np.asarray(tower.poses, dtype=float)
            variants = [(f"residual threshold {t:g}", {"solver_residual_threshold": t}) for t in thresholds]
            variants += [(f"{i} iterations", {"solver_iterations": i}) for i in (1, 50)]
            for name, options in variants:
                best = math.inf
                for _ in range(repeats):
                    build_world(client, plan, pose, EngineSettings(**options))
                    t0 = time.process_time()
                    for _ in range(steps):
                        pb.stepSimulation(physicsClientId=client)
                    best = min(best, (time.process_time() - t0) / steps)
                out[f"{label}/{name}"] = 1e6 * best
                print(f"pybullet  {label:15s} {name}: {1e6 * best:6.1f} us per step", flush=True)
    finally:
        pb.disconnect(physicsClientId=client)
    return out


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_engines")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--engines", default="mujoco,pybullet")
    parser.add_argument("--rollouts", type=int, default=200, help="MuJoCo rollouts per tower and arm")
    parser.add_argument("--pybullet-rollouts", type=int, default=10, help="PyBullet rollouts per tower and arm")
    parser.add_argument("--pybullet-residuals", type=float, nargs="*", default=None,
                        help="also time a PyBullet step at these solver residual thresholds (e.g. 1e-7 1e-6 1e-5)")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=None)
    args, _ = parser.parse_known_args(argv)
    if args.quick:
        args.rollouts, args.pybullet_rollouts, args.repeats = 50, 5, 1
    print(f"CPU ms per rollout, jobs of {JOB}, interleaved, medians of {args.repeats} rounds, seed {args.seed}")
    print(f"{'engine':9s} {'tower':15s} {'new':>8s} {'old code':>8s} {'pre-11':>8s} {'old/new':>8s} {'pre/new':>8s}"
          f" {'identical':>9s} {'stepping':>8s} {'P(fell)':>6s}")
    results = {"seed": args.seed, "repeats": args.repeats}
    for engine in [e for e in args.engines.split(",") if e]:
        n = args.rollouts if engine == "mujoco" else args.pybullet_rollouts
        results[engine] = bench_engine(engine, n, args.repeats, args.seed)
    if args.pybullet_residuals:
        results["pybullet_step_us"] = pybullet_step_cost(args.pybullet_residuals)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    main()
