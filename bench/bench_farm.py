"""Farm throughput against the in-process backend on the same rollouts, coordinator CPU, and query latency.

    python -m bench.bench_farm [--blocks 5 20] [--samples 2000] [--repeats 5] [--latency-queries 30] [--quick]

For each tower (columns of 5 cm cubes, 3 mm sensor noise, MuJoCo, ``physics_only`` so farm and in-process
simulate exactly the same rollouts), measured in one run and **interleaved** (in-process, 1 worker, 2 workers,
two plain processes; again; ... ``--repeats`` rounds, medians quoted):

- in-process: the backend alone (``backend.simulate``) on the plan's own jobs, poses drawn beforehand: the
  physics floor of one core. Plan sampling is not in it.
- two plain processes: two processes each running the backend on half of those jobs (no coordinator, no
  Zenoh): what this machine gives two cores right now, the ceiling a 2-worker farm is held to.
- farm, 1 and 2 workers: the same query through Client -> coordinator -> worker processes (embedded farm,
  started before timing). Efficiency = in-process time / farm time.
- CPU: this process's CPU during a farm query (the coordinator and the client: sampling, certification is
  off, dispatch, encoding, decoding) per rollout, against the in-process physics CPU per rollout, and the
  workers' CPU per rollout (from /proc), so the second core's use by a 1-worker farm is shown, not hidden.

Then the latency of 200-sample stability queries on the 5-block tower through the 2-worker farm, median and
p95, against the physics floor of the rollouts each query simulated (their in-process time over two cores,
measured right after each query): physics only, then with certification on (the CLI's default).
"""

from __future__ import annotations

import argparse
import collections
import json
import multiprocessing
import os
import statistics
import time
from pathlib import Path

from stackcause import Client
from stackcause.backends import create_backend
from stackcause.coordinator.embedded import EmbeddedFarm
from stackcause.coordinator.plans import DEFAULT_JOB_ROLLOUTS
from stackcause.coordinator.queries import BUILDERS
from stackcause.coordinator.requests import Limits, parse_stability
from stackcause.physics import RolloutOutcomes

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def column(n_blocks: int) -> dict:
    offsets = [0.0, 0.006, 0.010, 0.004, -0.002]
    return {"blocks": [{"name": f"b{k}", "size": [0.05, 0.05, 0.05], "mass": 0.1,
                        "position": [offsets[k % 5] * (1.0 if n_blocks <= 5 else 0.3), 0.0, 0.025 + 0.05 * k]}
                       for k in range(n_blocks)]}


def request(n_blocks: int, samples: int, seed: int = 11, physics_only: bool = True) -> dict:
    return {"tower": column(n_blocks), "samples": samples, "seed": seed,
            "sensor_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}, **({"physics_only": True} if physics_only else {})}


def plan_jobs(req: dict) -> list:
    """The jobs the coordinator's plan for ``req`` sends to workers (the same builder, certification as the request
    says), in order, poses drawn: the rollouts the farm simulates. Certified-whole jobs are fed back, not listed."""
    plan = BUILDERS["stability"](parse_stability(req, Limits()), DEFAULT_JOB_ROLLOUTS)
    sent, queue = [], collections.deque()
    step = plan.start()
    while True:
        queue.extend((j, None) for j in step.jobs)
        queue.extend(step.settled)
        if step.answer is not None or not queue:
            return sent
        job, known = queue.popleft()
        if known is None:
            sent.append(job)
            known = RolloutOutcomes.empty(job.rollouts, job.scene.n_blocks)
        step = plan.on_result(job, known)


def simulate_all(backend, jobs) -> tuple[float, float]:
    """Wall and CPU seconds of ``backend.simulate`` over ``jobs``."""
    w0, c0 = time.perf_counter(), time.process_time()
    for job in jobs:
        backend.simulate(job.scene, job.poses, job.settings)
    return time.perf_counter() - w0, time.process_time() - c0


def _plain_process(backend_name: str, jobs, start, out) -> None:
    with create_backend(backend_name) as be:
        be.simulate(jobs[0].scene, jobs[0].poses[:1], jobs[0].settings)
        start.wait()
        out.put(simulate_all(be, jobs))


class PlainPair:
    """Two processes, each running the backend on half of the jobs when told to: the 2-core physics floor."""

    def __init__(self, backend: str):
        self.backend = backend
        self.ctx = multiprocessing.get_context("spawn")

    def run(self, jobs) -> float:
        start, out = self.ctx.Event(), self.ctx.Queue()
        halves = [jobs[0::2], jobs[1::2]]
        procs = [self.ctx.Process(target=_plain_process, args=(self.backend, h, start, out)) for h in halves]
        for p in procs:
            p.start()
        time.sleep(1.5)  # both have imported and warmed their engines (their start-up is not timed)
        t0 = time.perf_counter()
        start.set()
        for _ in procs:
            out.get()
        elapsed = time.perf_counter() - t0
        for p in procs:
            p.join()
        return elapsed


def process_cpu(pids) -> float:
    total = 0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])  # utime + stime
    return total / CLOCK_TICKS


def farm_query(farm: EmbeddedFarm, client: Client, req: dict) -> tuple[float, float, float, dict]:
    """Wall, this process's CPU (coordinator + client) and the workers' CPU of one query."""
    pids = [p.pid for p in farm.processes]
    wcpu0, c0, w0 = process_cpu(pids), time.process_time(), time.perf_counter()
    answer = client.query("stability", req)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return wall, cpu, process_cpu(pids) - wcpu0, answer


def throughput(n_blocks: int, samples: int, repeats: int, backend_name: str, farms, plain: PlainPair | None,
               seed: int = 11) -> dict:
    req = request(n_blocks, samples, seed=seed)
    jobs = plan_jobs(req)
    rollouts = sum(j.rollouts for j in jobs)
    rows: dict[str, list] = {"in_process": [], "in_process_cpu": [], "plain_pair": [], "farm1": [], "farm2": [],
                             "farm1_coord_cpu": [], "farm2_coord_cpu": [], "farm1_worker_cpu": [], "farm2_worker_cpu": []}
    with create_backend(backend_name) as be:
        be.simulate(jobs[0].scene, jobs[0].poses, jobs[0].settings)
        for (farm, client) in farms.values():
            client.query("stability", request(n_blocks, 50, seed=1))  # warm the workers' model caches
        reference = None
        for _ in range(repeats):
            wall, cpu = simulate_all(be, jobs)
            rows["in_process"].append(wall)
            rows["in_process_cpu"].append(cpu)
            for workers, (farm, client) in farms.items():
                wall, ccpu, wcpu, answer = farm_query(farm, client, req)
                assert answer.get("rollouts_simulated", answer["rollouts"]) == rollouts, (answer, rollouts)
                if reference is None:
                    reference = answer["p_stable"]
                assert answer["p_stable"] == reference, "farms disagree"
                rows[f"farm{workers}"].append(wall)
                rows[f"farm{workers}_coord_cpu"].append(ccpu)
                rows[f"farm{workers}_worker_cpu"].append(wcpu)
            if plain is not None:
                rows["plain_pair"].append(plain.run(jobs))
    med = {k: statistics.median(v) for k, v in rows.items() if v}
    # per pair (same round) ratios, then their median: robust to the machine's drift
    eff1 = statistics.median(a / b for a, b in zip(rows["in_process"], rows["farm1"]))
    eff2 = statistics.median(a / b for a, b in zip(rows["in_process"], rows["farm2"]))
    out = {
        "blocks": n_blocks, "rollouts": rollouts, "jobs": len(jobs), "repeats": repeats,
        "in_process_s": med["in_process"], "farm_1_worker_s": med["farm1"], "farm_2_workers_s": med["farm2"],
        "farm_1_worker_efficiency": eff1, "farm_2_workers_speedup": eff2,
        "physics_ms_per_rollout": 1000 * med["in_process_cpu"] / rollouts,
        "coordinator_ms_per_rollout_1w": 1000 * med["farm1_coord_cpu"] / rollouts,
        "coordinator_ms_per_rollout_2w": 1000 * med["farm2_coord_cpu"] / rollouts,
        "worker_ms_per_rollout_1w": 1000 * med["farm1_worker_cpu"] / rollouts,
        "worker_ms_per_rollout_2w": 1000 * med["farm2_worker_cpu"] / rollouts,
        "p_stable": reference,
    }
    out["coordinator_share_of_physics"] = out["coordinator_ms_per_rollout_2w"] / out["physics_ms_per_rollout"]
    if rows["plain_pair"]:
        out["plain_pair_s"] = med["plain_pair"]
        out["plain_pair_speedup"] = statistics.median(a / b for a, b in zip(rows["in_process"], rows["plain_pair"]))
        out["farm_2_workers_vs_plain_pair"] = statistics.median(
            b / a for a, b in zip(rows["farm2"], rows["plain_pair"]))
    return out


def latency(n_queries: int, backend_name: str, farm_client, seed: int = 11) -> dict:
    """200-sample queries against the physics floor of what each simulated (its jobs on the backend alone, over two
    cores, measured right after it): physics only, so the floor is every rollout; then the same queries with
    certification on (the CLI's default), whose answers come with fewer rollouts simulated."""
    farm, client = farm_client
    out: dict = {}
    with create_backend(backend_name) as be:
        warm = plan_jobs(request(5, 25))[0]
        be.simulate(warm.scene, warm.poses, warm.settings)
        for label, physics_only in (("physics_only", True), ("certified", False)):
            walls, floors = [], []
            for k in range(n_queries):
                req = request(5, 200, seed=1000 * seed + k, physics_only=physics_only)
                jobs = plan_jobs(req)
                t0 = time.perf_counter()
                answer = client.query("stability", req)
                walls.append(time.perf_counter() - t0)
                assert answer.get("rollouts_simulated", answer["rollouts"]) == sum(j.rollouts for j in jobs)
                wall, _ = simulate_all(be, jobs)
                floors.append(wall / 2)  # two cores
            p95 = lambda xs: sorted(xs)[max(0, int(round(0.95 * len(xs))) - 1)]  # noqa: E731
            row = {"queries": n_queries, "median_s": statistics.median(walls), "p95_s": p95(walls),
                   "floor_median_s": statistics.median(floors), "simulated_median": statistics.median(
                       sum(j.rollouts for j in plan_jobs(request(5, 200, seed=1000 * seed + k, physics_only=physics_only)))
                       for k in range(n_queries))}
            if row["floor_median_s"] > 0.001:
                row["p95_over_floor"] = row["p95_s"] / row["floor_median_s"]
                row["median_over_floor"] = row["median_s"] / row["floor_median_s"]
            out[label] = row
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_farm")
    parser.add_argument("--blocks", type=int, nargs="+", default=[5, 20])
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--latency-queries", type=int, default=30)
    parser.add_argument("--backend", default="mujoco")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--no-plain", action="store_true", help="skip the two plain processes")
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = parser.parse_args(argv)
    if args.quick:
        args.samples, args.repeats, args.latency_queries = 300, 2, 5
    results: dict = {"backend": args.backend, "samples": args.samples, "towers": []}
    plain = None if args.no_plain else PlainPair(args.backend)
    with EmbeddedFarm(workers=1, backend=args.backend) as farm1, Client(farm1.endpoint, timeout_s=900) as c1, \
            EmbeddedFarm(workers=2, backend=args.backend) as farm2, Client(farm2.endpoint, timeout_s=900) as c2:
        farms = {1: (farm1, c1), 2: (farm2, c2)}
        print(f"farm vs in-process backend, {args.backend}, {args.samples} samples, seed {args.seed}, physics only, "
              f"interleaved, median of {args.repeats}; load {os.getloadavg()[0]:.1f}", flush=True)
        for n in args.blocks:
            r = throughput(n, args.samples, args.repeats, args.backend, farms, plain, seed=args.seed)
            results["towers"].append(r)
            print(f"  {n:>2} blocks, {r['rollouts']} rollouts in {r['jobs']} jobs: in-process {r['in_process_s']:.3f} s"
                  f" | farm 1 worker {r['farm_1_worker_s']:.3f} s = {r['farm_1_worker_efficiency']:.2f}x"
                  f" | farm 2 workers {r['farm_2_workers_s']:.3f} s = {r['farm_2_workers_speedup']:.2f}x"
                  + (f" | two plain processes {r['plain_pair_speedup']:.2f}x (farm/plain {r['farm_2_workers_vs_plain_pair']:.2f})"
                     if "plain_pair_speedup" in r else ""), flush=True)
            print(f"      CPU per rollout: physics {r['physics_ms_per_rollout']:.3f} ms; coordinator+client "
                  f"{r['coordinator_ms_per_rollout_1w']:.3f} ms (1 worker) / {r['coordinator_ms_per_rollout_2w']:.3f} ms "
                  f"(2 workers) = {100 * r['coordinator_share_of_physics']:.1f}% of physics; workers "
                  f"{r['worker_ms_per_rollout_1w']:.3f} / {r['worker_ms_per_rollout_2w']:.3f} ms", flush=True)
        if args.latency_queries:
            lat = latency(args.latency_queries, args.backend, farms[2], seed=args.seed)
            results["latency_200"] = lat
            for label, row in lat.items():
                ratio = (f"; p95 / floor {row['p95_over_floor']:.2f}, median / floor {row['median_over_floor']:.2f}"
                         if "p95_over_floor" in row else "")
                print(f"  200-sample queries, 5 blocks, 2 workers, {label} ({row['queries']} queries, "
                      f"{row['simulated_median']:.0f} rollouts simulated): median {1000 * row['median_s']:.0f} ms, "
                      f"p95 {1000 * row['p95_s']:.0f} ms; physics floor {1000 * row['floor_median_s']:.0f} ms{ratio}",
                      flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    main()
