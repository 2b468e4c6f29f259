"""Past one machine, on paper: a discrete-event simulation of the farm around the real dispatcher.

    python -m bench.farm_sim [--workers 8 32 128] [--blocks 5] [--job-rollouts 25 100] [--latency-ms 0.1 1 10]

What is real and what is modelled:

- **Real, and timed as it runs:** the coordinator's own work. The simulation drives the real pure
  :class:`~stackcause.coordinator.dispatch.Dispatcher` with the stimuli the Zenoh shell would give it, runs
  the real query plans (``BUILDERS``, sampling and settling with numpy, certification if asked for) for
  its ``BuildPlan``/``FeedPlan`` instructions, and encodes every job and decodes every result with the real
  wire code (:mod:`stackcause.protocol`). Each of these calls is timed (CPU seconds) while the simulation
  runs, and that measured time is how long the simulated coordinator is busy with it. The coordinator is one
  server (the engine thread and the plan threads share one interpreter lock), taking work first come, first
  served; ``--transport-us`` adds Zenoh's own per-message CPU (a get sent, a reply received), which Python
  cannot time from inside: measured as the real farm's coordinator CPU per job (bench/bench_farm.py) minus
  what this simulation measures per job.
- **Modelled:** workers (one slot each, ``credits_per_slot`` jobs in flight as the dispatcher decides; a
  job takes ``rollouts x rollout cost + per-job overhead``, the rollout cost measured on this machine's
  backend unless ``--rollout-ms`` is given) and links (one-way latency each way plus size / bandwidth).

The load: clients each sending stability queries of ``--samples`` samples back to back, enough of them that
the jobs in flight could fill every credit one and a half times over, so the farm always has work. Reported per configuration: rollouts/s, against the ideal (workers / rollout
cost), the coordinator's busy fraction and its CPU per job, and where the time of a saturated coordinator
goes. A coordinator saturates when its CPU per job times the jobs per second the workers can do reaches
one core: ``workers / (job rollouts x rollout cost) x coordinator CPU per job = 1``. What moves it: larger
jobs (fewer per rollout), cheaper per-job work (dispatch, encoding, plan feeding), several coordinators.
"""

from __future__ import annotations

import argparse
import collections
import heapq
import itertools
import json
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stackcause import protocol
from stackcause.coordinator import dispatch
from stackcause.coordinator.admission import estimate_cost
from stackcause.coordinator.plans import job_size
from stackcause.coordinator.queries import BUILDERS
from stackcause.coordinator.requests import Limits, parse_stability
from stackcause.physics import RolloutOutcomes


def column(n_blocks: int) -> dict:
    offsets = [0.0, 0.006, 0.010, 0.004, -0.002]
    return {"blocks": [{"name": f"b{k}", "size": [0.05, 0.05, 0.05], "mass": 0.1,
                        "position": [offsets[k % 5] * (1.0 if n_blocks <= 5 else 0.3), 0.0, 0.025 + 0.05 * k]}
                       for k in range(n_blocks)]}


@dataclass
class Config:
    workers: int = 8
    blocks: int = 5
    samples: int = 2000
    clients: int = 4
    job_rollouts: int = 25
    rollout_s: float = 0.0007  # physics per rollout on one core
    worker_overhead_s: float = 0.0005  # a worker's own per-job work (decode, encode, Zenoh)
    latency_s: float = 0.0001  # one way, coordinator <-> worker
    bandwidth_bps: float = 1.0e9  # bytes per second of the coordinator's link
    transport_s: float = 0.0  # Zenoh's CPU per message in the coordinator (a get sent, a reply taken)
    credits_per_slot: int = 2
    physics_only: bool = True
    duration_s: float = 5.0  # simulated time
    plan_slots: int = 2


class FarmSim:
    """The event loop: a heap of (time, seq, kind, data); the coordinator is one FIFO server of measured work."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.dispatcher = dispatch.Dispatcher(dispatch.DispatchConfig(
            verify_fraction=0.0, credits_per_slot=cfg.credits_per_slot, plan_slots=cfg.plan_slots,
            max_active_queries=1024, max_queries_per_client=64, query_timeout_s=1e9, job_timeout_s=1e9))
        self.now = 0.0
        self.heap: list = []
        self.seq = itertools.count()
        self.coord_free_at = 0.0
        self.coord_busy = 0.0
        self.cpu = collections.Counter()  # measured coordinator CPU by kind of work
        self.count = collections.Counter()
        self.plans: dict[str, object] = {}
        self.worker_queue: dict[str, collections.deque] = {}
        self.worker_busy_until: dict[str, float] = {}
        self.worker_busy: collections.Counter = collections.Counter()
        self.rollouts_done = 0
        self.queries_done = 0
        self.query_latency: list[float] = []
        self._query_started: dict[str, float] = {}
        self._qid = itertools.count()
        self._client_of: dict[str, int] = {}
        self._sent: dict[str, dispatch.SendJob] = {}

    # -- scheduling ---------------------------------------------------------------------

    def at(self, t: float, kind: str, data: object) -> None:
        heapq.heappush(self.heap, (t, next(self.seq), kind, data))

    def coordinator(self, kind: str, fn, arrival: float):
        """Run ``fn`` on the coordinator when it is free (no earlier than ``arrival``), timed; returns (result, done)."""
        start = max(arrival, self.coord_free_at)
        c0 = time.thread_time()
        result = fn()
        cost = time.thread_time() - c0
        if kind in ("send", "result"):
            cost += self.cfg.transport_s
        self.cpu[kind] += cost
        self.count[kind] += 1
        self.coord_free_at = start + cost
        self.coord_busy += cost
        return result, self.coord_free_at

    def handle(self, event: object, arrival: float) -> None:
        instructions, done = self.coordinator("dispatch", lambda: self.dispatcher.handle(event), arrival)
        for ins in instructions:
            self.execute(ins, done)

    def execute(self, ins: object, t: float) -> None:
        cfg = self.cfg
        if isinstance(ins, dispatch.SendJob):
            job = ins.job
            payload, done = self.coordinator("send", lambda: protocol.encode_job(
                ins.job_id, ins.backend, job.scene, job.poses, job.settings), t)
            self._sent[ins.attempt_id] = ins
            self.at(done + cfg.latency_s + len(payload) / cfg.bandwidth_bps, "job_at_worker", ins.attempt_id)
        elif isinstance(ins, (dispatch.BuildPlan, dispatch.FeedPlan)):
            self.at(t, "plan", ins)
        elif isinstance(ins, dispatch.ReplyAnswer):
            self.queries_done += 1
            self.query_latency.append(t - self._query_started.pop(ins.query_id))
        elif isinstance(ins, dispatch.QueryEnded):
            self.plans.pop(ins.query_id, None)
            client = self._client_of.pop(ins.query_id)
            self.at(t + cfg.latency_s, "new_query", client)  # the client sends its next query

    def run_plan(self, task) -> dispatch.PlanStepped:
        steps = []
        if isinstance(task, dispatch.BuildPlan):
            name, parsed = task.request
            plan = BUILDERS[name](parsed, self.cfg.job_rollouts)
            self.plans[task.query_id] = plan
            steps.append(plan.start())
        else:
            plan = self.plans.get(task.query_id)
            if plan is not None:
                for job, outcomes in task.results:
                    step = plan.on_result(job, outcomes)
                    steps.append(step)
                    if step.answer is not None:
                        break
        return dispatch.PlanStepped(task.query_id, task.generation, 0.0, tuple(steps), None, None)

    # -- the run ------------------------------------------------------------------------

    def run(self) -> dict:
        cfg = self.cfg
        for k in range(cfg.workers):
            wid = f"sim{k}/1-{k:032x}"
            self.worker_queue[wid] = collections.deque()
            self.worker_busy_until[wid] = 0.0
            self.handle(dispatch.WorkerJoined(wid, "mujoco", 1, 0.0, zid=f"{k:032x}"), 0.0)
        for c in range(cfg.clients):
            self.at(0.0, "new_query", c)
        wall0 = time.perf_counter()
        while self.heap:
            t, _, kind, data = heapq.heappop(self.heap)
            if t > cfg.duration_s:
                break
            self.now = t
            if kind == "new_query":
                self.new_query(data, t)
            elif kind == "plan":
                stepped, done = self.coordinator("plan", lambda: self.run_plan(data), t)
                self.handle(dataclass_replace_now(stepped, done), done)
            elif kind == "job_at_worker":
                ins = self._sent[data]
                wid = ins.worker_id
                self.worker_queue[wid].append(ins)
                self.start_worker(wid, t)
            elif kind == "worker_done":
                wid, ins = data
                self.worker_busy_until[wid] = t
                outcomes = RolloutOutcomes.empty(ins.job.rollouts, ins.job.scene.n_blocks)
                outcomes.sim_time_s[:] = 1.0
                body = protocol.encode_result(ins.job_id, ins.worker_id, outcomes, 0.01)
                self.at(t + cfg.latency_s + len(body) / cfg.bandwidth_bps, "result", (ins, body))
                self.start_worker(wid, t)
            elif kind == "result":
                ins, body = data
                result, done = self.coordinator("result", lambda: protocol.decode_result(body), t)
                self.rollouts_done += ins.job.rollouts
                del self._sent[ins.attempt_id]
                self.handle(dispatch.AttemptFinished(ins.attempt_id, done, outcomes=result.outcomes), done)
        wall = time.perf_counter() - wall0
        horizon = min(cfg.duration_s, self.now)
        ideal = cfg.workers / cfg.rollout_s
        jobs = max(1, self.count["send"])
        rate = self.rollouts_done / horizon
        return {
            "workers": cfg.workers, "blocks": cfg.blocks, "job_rollouts": cfg.job_rollouts,
            "rollouts_per_job": self.rollouts_done / max(1, self.count["result"]),
            "latency_ms": 1000 * cfg.latency_s, "transport_us": 1e6 * cfg.transport_s,
            "rollouts_per_s": rate, "ideal_rollouts_per_s": ideal, "efficiency": rate / ideal,
            "coordinator_busy": min(1.0, self.coord_busy / horizon),
            "coordinator_ms_per_job": 1000 * sum(self.cpu.values()) / jobs,
            "coordinator_ms_by_kind_per_job": {k: 1000 * v / jobs for k, v in self.cpu.items()},
            "worker_busy": statistics.mean(self.worker_busy[w] for w in self.worker_queue) / horizon,
            "queries_done": self.queries_done,
            "query_latency_median_s": statistics.median(self.query_latency) if self.query_latency else None,
            "simulated_s": horizon, "wall_s": wall,
        }

    def start_worker(self, wid: str, t: float) -> None:
        if self.worker_busy_until[wid] > t or not self.worker_queue[wid]:
            return
        ins = self.worker_queue[wid].popleft()
        took = ins.job.rollouts * self.cfg.rollout_s + self.cfg.worker_overhead_s
        self.worker_busy_until[wid] = t + took
        self.worker_busy[wid] += took
        self.at(t + took, "worker_done", (wid, ins))

    def new_query(self, client: int, t: float) -> None:
        cfg = self.cfg
        req = {"tower": column(cfg.blocks), "samples": cfg.samples, "seed": next(self._qid),
               "sensor_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}, "physics_only": cfg.physics_only}
        parsed = parse_stability(req, Limits())
        qid = f"q{req['seed']}"
        self._client_of[qid] = client
        self._query_started[qid] = t
        self.handle(dispatch.QueryArrived(qid, ("stability", parsed), estimate_cost("stability", parsed), t,
                                          client=f"client{client}", backend="mujoco"), t)


def dataclass_replace_now(stepped: dispatch.PlanStepped, now: float) -> dispatch.PlanStepped:
    return dispatch.PlanStepped(stepped.query_id, stepped.generation, now, stepped.steps, stepped.error, stepped.progress)


def measure_rollout_s(blocks: int, rollouts: int = 200) -> float:
    """This machine's physics per rollout on the tower the simulation sends (MuJoCo, one core)."""
    from stackcause.backends import create_backend
    from stackcause.noise import SensorNoise, sample_true_states
    from stackcause.tower import parse_tower

    tower = parse_tower(column(blocks))
    poses = sample_true_states(tower.poses, tower.sizes, SensorNoise.isotropic(0.003), 1, np.arange(rollouts))
    settings = parse_stability({"tower": column(blocks)}, Limits()).settings
    with create_backend("mujoco") as be:
        be.simulate(tower.scene, poses[:25], settings)
        times = []
        for _ in range(3):
            t0 = time.process_time()
            be.simulate(tower.scene, poses, settings)
            times.append(time.process_time() - t0)
    return statistics.median(times) / rollouts


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(prog="python -m bench.farm_sim")
    ap.add_argument("--workers", type=int, nargs="+", default=[8, 32, 128])
    ap.add_argument("--blocks", type=int, nargs="+", default=[5])
    ap.add_argument("--job-rollouts", type=int, nargs="+", default=[25, 100])
    ap.add_argument("--latency-ms", type=float, nargs="+", default=[0.1, 1.0])
    ap.add_argument("--rollout-ms", type=float, default=None, help="physics per rollout (default: measured here)")
    ap.add_argument("--transport-us", type=float, default=0.0, help="Zenoh's CPU per coordinator message")
    ap.add_argument("--worker-overhead-ms", type=float, default=0.5)
    ap.add_argument("--credits", type=int, default=2, help="jobs in flight per worker slot")
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--clients", type=int, default=4,
                    help="at least this many (more if needed to keep 1.5 x the credits in jobs in flight)")
    ap.add_argument("--duration", type=float, default=3.0, help="simulated seconds per configuration")
    ap.add_argument("--certify", action="store_true", help="certification on (default physics only)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = []
    for blocks in args.blocks:
        rollout_s = args.rollout_ms / 1000 if args.rollout_ms else measure_rollout_s(blocks)
        print(f"{blocks} blocks: physics {1000 * rollout_s:.3f} ms per rollout; {args.samples}-sample stability queries "
              f"from {args.clients}+ clients; transport {args.transport_us:g} us per message; {args.credits} credits per slot",
              flush=True)
        print(f"{'workers':>7} {'job':>5} {'lat ms':>6} {'rollouts/s':>10} {'ideal':>8} {'eff':>5} {'coord busy':>10} "
              f"{'coord ms/job':>12}  breakdown (ms/job)", flush=True)
        for workers in args.workers:
            for job in args.job_rollouts:
                for lat in args.latency_ms:
                    per_job = job_size(args.samples, job)
                    jobs_per_query = min(math.ceil(args.samples / per_job), 64)  # 64: a plan's window
                    # enough clients that the jobs in flight can fill every credit one and a half times over
                    clients = max(args.clients, math.ceil(1.5 * workers * args.credits / jobs_per_query))
                    cfg = Config(workers=workers, blocks=blocks, samples=args.samples, clients=clients,
                                 job_rollouts=job, rollout_s=rollout_s, worker_overhead_s=args.worker_overhead_ms / 1000,
                                 latency_s=lat / 1000, transport_s=args.transport_us / 1e6,
                                 physics_only=not args.certify, duration_s=args.duration,
                                 credits_per_slot=args.credits)
                    r = FarmSim(cfg).run()
                    rows.append(r)
                    kinds = ", ".join(f"{k} {v:.3f}" for k, v in sorted(r["coordinator_ms_by_kind_per_job"].items()))
                    print(f"{workers:>7} {r['rollouts_per_job']:>5.0f} {lat:>6g} {r['rollouts_per_s']:>10.0f} {r['ideal_rollouts_per_s']:>8.0f} "
                          f"{r['efficiency']:>5.2f} {r['coordinator_busy']:>10.2f} {r['coordinator_ms_per_job']:>12.3f}  {kinds}",
                          flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
