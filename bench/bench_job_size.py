"""What an engine call costs beyond its rollouts: the same 200 rollouts (bench_farm's 200-sample query on a
5-block column, physics only) run as 8 calls of 25 (the farm's jobs), 2 of 100 and 1 of 200, and calls of a
single rollout, in-process on one core, interleaved over rounds.

    python -m bench.bench_job_size --seed 11 --rounds 3
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from bench.bench_farm import plan_jobs, request
from stackcause.backends import create_backend


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_job_size")
    ap.add_argument("--backend", default="mujoco")
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    jobs = plan_jobs(request(args.blocks, 200, seed=args.seed))
    scene, settings = jobs[0].scene, jobs[0].settings
    poses = np.concatenate([j.poses for j in jobs])
    splits = {"8 x 25": 8, "2 x 100": 2, "1 x 200": 1}
    times: dict[str, list[float]] = {k: [] for k in [*splits, "1 rollout"]}
    with create_backend(args.backend) as be:
        be.simulate(scene, poses[:25], settings)
        for _ in range(args.rounds):
            for name, parts in splits.items():
                t0 = time.perf_counter()
                for chunk in np.array_split(poses, parts):
                    be.simulate(scene, chunk, settings)
                times[name].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            for i in range(8):
                be.simulate(scene, poses[25 * i:25 * i + 1], settings)
            times["1 rollout"].append((time.perf_counter() - t0) / 8)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.backend}, {args.blocks} blocks, 200 rollouts of seed {args.seed}, medians of {args.rounds} rounds: "
          + ", ".join(f"{k} {1000 * v:.1f} ms" for k, v in med.items())
          + f"; 8 x 25 / 1 x 200 = {med['8 x 25'] / med['1 x 200']:.2f}")
    return med


if __name__ == "__main__":
    main()
