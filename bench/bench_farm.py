"""Farm throughput against the in-process engine loop, and query latency.

    python -m bench.bench_farm [--samples 2000] [--repeats 3] [--backend mujoco]

Measured in one run, on the same rollouts (same tower, seed and noise):
- in-process: the stability plan's jobs run by coordinator.local.run_plan on
  one backend instance in this process (one core) - the bare engine loop;
- farm, 1 worker: the same query through Client -> coordinator -> 1 worker
  process; the ratio to in-process is the farm's overhead;
- farm, 2 workers: the same with two worker processes (scaling on 2 cores,
  with the coordinator sharing them);
- latency of a 200-sample query on a 5-block tower, median and p95.
Worker start-up is excluded (the farm is started before timing).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from stackcause.coordinator.embedded import EmbeddedFarm
from stackcause.coordinator.local import run_plan
from stackcause.coordinator.plans import StabilityPlan
from stackcause.coordinator.requests import Limits, parse_stability
from stackcause import Client
from stackcause.backends import create_backend
from stackcause.tower import parse_tower


def five_block_tower() -> dict:
    offsets = [0.0, 0.006, 0.010, 0.004, -0.002]
    return {"blocks": [{"name": f"b{k}", "size": [0.05, 0.05, 0.05], "mass": 0.1,
                        "position": [dx, 0.0, 0.025 + 0.05 * k]} for k, dx in enumerate(offsets)]}


def request(samples: int, seed: int = 11) -> dict:
    return {"tower": five_block_tower(), "samples": samples, "seed": seed,
            "sensor_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}}


def time_in_process(req: dict, backend: str) -> tuple[float, dict]:
    with create_backend(backend) as be:
        be.simulate(parse_tower(req["tower"]).scene, parse_tower(req["tower"]).poses[None], parse_stability(req, Limits()).settings)
        t0 = time.perf_counter()
        answer = run_plan(StabilityPlan(parse_stability(req, Limits())), be)
        return time.perf_counter() - t0, answer


def time_farm(client: Client, req: dict) -> tuple[float, dict]:
    t0 = time.perf_counter()
    answer = client.query("stability", req)
    return time.perf_counter() - t0, answer


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_farm")
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--latency-queries", type=int, default=30)
    parser.add_argument("--backend", default="mujoco")
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = parser.parse_args(argv)
    if args.quick:
        args.samples, args.repeats, args.latency_queries = 300, 1, 5
    req = request(args.samples)
    inproc, farm1, farm2 = [], [], []
    reference = None
    for _ in range(args.repeats):
        t, reference = time_in_process(req, args.backend)
        inproc.append(t)
    for workers, sink in ((1, farm1), (2, farm2)):
        with EmbeddedFarm(workers=workers, backend=args.backend) as farm, Client(farm.endpoint) as client:
            time_farm(client, request(50, seed=1))  # warm the workers' model caches
            for _ in range(args.repeats):
                t, answer = time_farm(client, req)
                assert answer["p_stable"] == reference["p_stable"], "farm and in-process disagree"
                sink.append(t)
            if workers == 2:
                latencies = []
                for k in range(args.latency_queries):
                    t, _ = time_farm(client, request(200, seed=100 + k))
                    latencies.append(t)
    med = statistics.median
    results = {
        "backend": args.backend,
        "samples": args.samples,
        "in_process_s": med(inproc),
        "farm_1_worker_s": med(farm1),
        "farm_2_workers_s": med(farm2),
        "in_process_rollouts_per_s": args.samples / med(inproc),
        "farm_1_worker_rollouts_per_s": args.samples / med(farm1),
        "farm_2_workers_rollouts_per_s": args.samples / med(farm2),
        "farm_1_worker_efficiency": med(inproc) / med(farm1),
        "farm_2_workers_speedup": med(inproc) / med(farm2),
        "latency_200_median_s": med(latencies),
        "latency_200_p95_s": sorted(latencies)[max(0, int(round(0.95 * len(latencies))) - 1)],
        "p_stable": reference["p_stable"],
    }
    print(f"farm vs in-process engine loop, {args.backend}, 5-block tower, {args.samples} rollouts "
          f"(median of {args.repeats}):")
    print(f"  in-process          {results['in_process_s']:.3f} s  {results['in_process_rollouts_per_s']:.0f} rollouts/s")
    print(f"  farm, 1 worker      {results['farm_1_worker_s']:.3f} s  {results['farm_1_worker_rollouts_per_s']:.0f} rollouts/s"
          f"  = {results['farm_1_worker_efficiency']:.2f} x in-process")
    print(f"  farm, 2 workers     {results['farm_2_workers_s']:.3f} s  {results['farm_2_workers_rollouts_per_s']:.0f} rollouts/s"
          f"  = {results['farm_2_workers_speedup']:.2f} x in-process")
    print(f"  200-sample query latency (2 workers, {len(latencies)} queries): median "
          f"{results['latency_200_median_s'] * 1000:.0f} ms, p95 {results['latency_200_p95_s'] * 1000:.0f} ms")
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    main()
