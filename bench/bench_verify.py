"""What result verification costs and what it buys.

    python -m bench.bench_verify [--samples 2000] [--repeats 3] [--seed 11] [--queries 400]

1. Cost, on the real farm (embedded, 2 MuJoCo worker processes): the same stability
   query at ``verify_fraction`` 0, 0.05, 0.25 and 1; wall time (median of repeats),
   rollouts run (answered + checks), and whether the answers are identical (they
   must be: checks never change an answer).
2. What it buys, on the pure dispatcher (coordinator/dispatch.py, no network, a
   stand-in physics that is a function of the poses): three workers, one of which
   answers every job "fell". Queries of 8 jobs run one after another until the liar
   is convicted; per fraction: how many of its lies were accepted unchecked before
   that (the answers they went into are wrong), over ``--queries`` independent
   trials (a fresh verification key each, drawn from ``--seed``), against the geometric expectation
   (1 - f) / f for a worker that lies on every job it runs first.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from stackcause import Client
from stackcause.coordinator import dispatch as d
from stackcause.coordinator.admission import QueryCost
from stackcause.coordinator.embedded import EmbeddedFarm
from stackcause.coordinator.plans import StabilityPlan
from stackcause.coordinator.requests import StabilityRequest
from stackcause.coordinator.service import CoordinatorConfig
from stackcause.noise import SensorNoise
from stackcause.physics import RolloutOutcomes
from stackcause.tower import parse_tower

from .bench_farm import request


def farm_cost(samples: int, repeats: int, seed: int) -> list[dict]:
    rows = []
    reference = None
    for fraction in (0.0, 0.05, 0.25, 1.0):
        config = CoordinatorConfig(dispatch=d.DispatchConfig(verify_fraction=fraction))
        with EmbeddedFarm(workers=2, config=config) as farm, Client(farm.endpoint, timeout_s=600) as client:
            client.query("stability", request(50, seed))  # warm up
            times, answers = [], []
            before = client.status()
            for _ in range(repeats):
                t0 = time.perf_counter()
                answers.append(client.query("stability", request(samples, seed)))
                times.append(time.perf_counter() - t0)
            after = client.status()
        same = {k: v for k, v in answers[0].items() if k not in ("elapsed_s", "query_id")}
        reference = reference or same
        rows.append({
            "fraction": fraction, "median_s": statistics.median(times),
            "rollouts_per_query": (after["rollouts_completed"] - before["rollouts_completed"]
                                   + after["rollouts_checked"] - before["rollouts_checked"]) / repeats,
            "identical_answer": same == reference,
        })
    return rows


def _outcomes(job) -> RolloutOutcomes:
    top_x = job.poses[:, -1, 0] - job.poses[:, 0, 0]
    out = RolloutOutcomes.empty(job.rollouts, job.scene.n_blocks)
    out.fell[:] = top_x > 0.002
    return out


def _lies(job) -> RolloutOutcomes:
    out = RolloutOutcomes.empty(job.rollouts, job.scene.n_blocks)
    out.fell[:] = True
    return out


def lies_before_conviction(fraction: float, key: int, max_queries: int = 2000) -> tuple[int, int]:
    """(unchecked lies accepted, queries run) until the liar is convicted, on the pure dispatcher."""
    disp = d.Dispatcher(d.DispatchConfig(verify_fraction=fraction, verify_seed=key))
    for w in ("honest-1", "honest-2", "liar"):
        disp.handle(d.WorkerJoined(w, "mujoco", 1, 0.0))
    tower = parse_tower({"blocks": [{"name": f"b{k}", "size": [0.05] * 3, "mass": 0.1,
                                     "position": [0, 0, 0.025 + 0.05 * k]} for k in range(2)]})
    plans: dict[str, tuple[int, object]] = {}
    lies_fed: dict[tuple[str, int], int] = {}  # lies fed to each generation of each query's plan
    accepted_lies = 0  # lies in the plans that answered
    now = 0.0
    for q in range(max_queries):
        qid = f"q{q}"
        seed = key * 100_000 + q
        make = (lambda s=seed: StabilityPlan(StabilityRequest(tower, samples=80, seed=s,
                                                              sensor_noise=SensorNoise(0.004, 0.004)), job_rollouts=10))
        pending = disp.handle(d.QueryArrived(qid, make, QueryCost(80, 1.0, 1000, "samples"), now, client="c"))
        while pending:
            ins = pending.pop(0)
            now += 0.001
            if isinstance(ins, d.BuildPlan):
                plans[qid] = (ins.generation, ins.request())
                pending += disp.handle(d.PlanStepped(qid, ins.generation, now, (plans[qid][1].start(),)))
            elif isinstance(ins, d.FeedPlan):
                steps = tuple(plans[qid][1].on_result(job, out) for job, out in ins.results)
                lies = sum(int(out.fell.all() and not _outcomes(job).fell.all()) for job, out in ins.results)
                lies_fed[(qid, ins.generation)] = lies_fed.get((qid, ins.generation), 0) + lies
                pending += disp.handle(d.PlanStepped(qid, ins.generation, now, steps))
            elif isinstance(ins, d.SendJob):
                out = _lies(ins.job) if ins.worker_id == "liar" else _outcomes(ins.job)
                pending += disp.handle(d.AttemptFinished(ins.attempt_id, now, outcomes=out))
            elif isinstance(ins, d.ReplyAnswer):
                accepted_lies += lies_fed.get((qid, plans[qid][0]), 0)
        if "liar" in disp.convicted:
            return accepted_lies, q + 1
    return accepted_lies, max_queries


def what_it_buys(trials: int, seed: int) -> list[dict]:
    rows = []
    for fraction in (0.01, 0.05, 0.25):
        results = [lies_before_conviction(fraction, seed * 10_000 + key) for key in range(1, trials + 1)]
        lies = np.array([r[0] for r in results])
        rows.append({"fraction": fraction, "trials": trials, "mean_unchecked_lies": float(lies.mean()),
                     "median_unchecked_lies": float(np.median(lies)), "expected_geometric": (1 - fraction) / fraction,
                     "median_queries_to_conviction": float(np.median([r[1] for r in results]))})
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_verify")
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--queries", type=int, default=200, help="liar trials per fraction (pure dispatcher)")
    parser.add_argument("--skip-farm", action="store_true")
    args = parser.parse_args(argv)
    out: dict = {}
    if not args.skip_farm:
        out["cost"] = farm_cost(args.samples, args.repeats, args.seed)
        for row in out["cost"]:
            print(f"verify_fraction {row['fraction']:<5}: {row['median_s']:.2f} s median, "
                  f"{row['rollouts_per_query']:.0f} rollouts run per {args.samples}-sample query, "
                  f"answer identical: {row['identical_answer']}", flush=True)
    out["buys"] = what_it_buys(args.queries, args.seed)
    for row in out["buys"]:
        print(f"verify_fraction {row['fraction']:<5}: a liar on every job had {row['mean_unchecked_lies']:.1f} "
              f"unchecked lies accepted on average (median {row['median_unchecked_lies']:.0f}; geometric "
              f"(1-f)/f = {row['expected_geometric']:.1f}) before conviction, after a median of "
              f"{row['median_queries_to_conviction']:.0f} queries of 8 jobs ({row['trials']} trials)", flush=True)
    return out


if __name__ == "__main__":
    main()
