"""Rollouts per second per backend, beside the bare engine loop on the same rollouts.

    python -m bench.bench_backends [--rollouts 200] [--repeats 3] [--backends mujoco,pybullet]

For 2, 3, 5 and 10-block staircases 4 mm inside their static limit, under 3 mm
sensor noise (so some rollouts fall early and some settle), the same initial poses run
- through the plugin (``create_backend(name).simulate`` in jobs of 25, as a
  worker runs them), and
- through ``bench/bare_<engine>.py``: the plainest loop over the same engine
  with the same model and termination rule, no plugin layers.
The ratio plugin/bare is the plugin's overhead (1.00 = none; above 1 the
plugin is faster, e.g. thanks to batched stepping). Medians over repeats, one
process, one core.
"""

from __future__ import annotations

import argparse
import importlib
import json
import statistics
import time
from pathlib import Path

import numpy as np

from stackcause.backends import create_backend
from stackcause.noise import SensorNoise, sample_true_states
from stackcause.physics import SimSettings
from stackcause.tower import parse_tower

JOB = 25


def tower(n: int, margin_m: float = 0.004, width_m: float = 0.05):
    """A staircase of n cubes whose static margin (at the bottom interface) is ``margin_m``."""
    step = (width_m - 2 * margin_m) / n
    return parse_tower({"blocks": [{"name": f"b{k}", "size": [width_m] * 3, "mass": 0.1,
                                    "position": [step * k, 0.0, width_m / 2 + width_m * k]} for k in range(n)]})


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_backends")
    parser.add_argument("--rollouts", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--backends", default="mujoco,pybullet")
    parser.add_argument("--sizes", default="2,3,5,10")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.quick:
        args.rollouts, args.repeats, args.sizes = 50, 1, "2,5"
    settings = SimSettings()
    results: dict = {}
    print(f"rollouts/s, {args.rollouts} rollouts per size, median of {args.repeats}, 1 core")
    print(f"{'backend':10s} {'blocks':>6s} {'plugin':>10s} {'bare loop':>10s} {'plugin/bare':>12s} {'P(fell)':>8s}")
    for name in args.backends.split(","):
        bare = importlib.import_module(f"bench.bare_{name}")
        with create_backend(name) as backend:
            for n in (int(s) for s in args.sizes.split(",")):
                t = tower(n)
                poses = sample_true_states(t.poses, t.sizes, SensorNoise.isotropic(0.003), 5, np.arange(args.rollouts))
                backend.simulate(t.scene, poses[:2], settings)  # compile / warm caches
                plugin_s, bare_s = [], []
                fell_plugin = fell_bare = None
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    fell_plugin = np.concatenate([backend.simulate(t.scene, poses[lo:lo + JOB], settings).fell
                                                  for lo in range(0, len(poses), JOB)])
                    plugin_s.append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    fell_bare = np.asarray(bare.bare_rollouts(t.scene, poses, settings))
                    bare_s.append(time.perf_counter() - t0)
                agree = bool(np.array_equal(fell_plugin, fell_bare))
                plugin_rate = args.rollouts / statistics.median(plugin_s)
                bare_rate = args.rollouts / statistics.median(bare_s)
                results[f"{name}/{n}"] = {"plugin_rollouts_per_s": plugin_rate, "bare_rollouts_per_s": bare_rate,
                                          "ratio": plugin_rate / bare_rate, "p_fell": float(fell_plugin.mean()),
                                          "same_outcomes": agree}
                print(f"{name:10s} {n:6d} {plugin_rate:10.0f} {bare_rate:10.0f} {plugin_rate / bare_rate:12.2f} "
                      f"{fell_plugin.mean():8.2f}{'' if agree else '  (outcomes differ!)'}", flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    main()
