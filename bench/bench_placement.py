"""Placement: adaptive versus exhaustive sampling, rollouts and wall time, same run.

    python -m bench.bench_placement [--quick] [--no-farm] [--cap N] [--grid N]

For 2, 3, 5 and 10-block towers (5 cm cubes, the top ones slightly offset, the
next block a 5 cm cube), an N x N grid (default 11) with a per-candidate cap
(default 100), sensor noise 2 mm and actuation noise 3 mm: the adaptive plan
and the exhaustive plan (every candidate to the cap) in-process on MuJoCo, and
for the 5-block tower also through the embedded farm (2 workers). Prints one
line per run and whether the decisions (cleared set, chosen pose) matched.
"""

from __future__ import annotations

import argparse
import json
import time

from coordinator.local import run_plan
from coordinator.placement import PlacementPlan, parse_placement
from coordinator.requests import Limits
from stackcause.backends import create_backend
from stackcause.tower import parse_tower

CUBE = 0.05
TOWERS = {  # x offsets per block: nearly aligned columns, as a robot builds them
    2: [0.0, 0.004],
    3: [0.0, 0.004, -0.003],
    5: [0.0, 0.004, -0.003, 0.002, 0.005],
    10: [0.0, 0.003, -0.002, 0.002, 0.0, -0.003, 0.002, 0.001, -0.002, 0.003],
}


def tower(offsets):
    return parse_tower({"blocks": [
        {"name": f"b{k}", "size": [CUBE] * 3, "mass": 0.1, "position": [dx, 0.0, CUBE / 2 + k * CUBE]}
        for k, dx in enumerate(offsets)]})


def request(n_blocks, grid, cap, exhaustive):
    return {
        "tower": tower(TOWERS[n_blocks]).to_dict(),
        "block": {"name": "next", "size": [CUBE] * 3, "mass": 0.1},
        "grid": grid, "samples_per_candidate": cap, "seed": 7, "exhaustive": exhaustive,
        "sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002},
        "actuation_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003},
    }


def simulated(plan, backend):
    """run_plan, also counting the rollouts actually simulated (cancelled jobs are skipped)."""
    count = {"n": 0}
    real = backend.simulate

    def counting(scene, poses, settings):
        count["n"] += len(poses)
        return real(scene, poses, settings)

    backend.simulate = counting
    try:
        answer = run_plan(plan, backend)
    finally:
        backend.simulate = real
    return answer, count["n"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_placement")
    ap.add_argument("--quick", action="store_true", help="7 x 7 grid, cap 40, 2 and 5 blocks only")
    ap.add_argument("--no-farm", action="store_true")
    ap.add_argument("--grid", type=int, default=11)
    ap.add_argument("--cap", type=int, default=100)
    ap.add_argument("--blocks", type=int, nargs="+", default=None)
    ap.add_argument("--json", type=str, default=None, metavar="FILE", help="also write the figures as JSON")
    args = ap.parse_args(argv)
    grid, cap = (7, 40) if args.quick else (args.grid, args.cap)
    sizes = args.blocks or ([2, 5] if args.quick else [2, 3, 5, 10])
    rows = []
    print(f"placement: {grid}x{grid} grid, cap {cap}, sensor 2 mm, actuation 3 mm, threshold 0.9, mujoco in-process")
    print(f"{'blocks':>6} {'adaptive':>9} {'exhaust.':>9} {'ratio':>6} {'t_adapt':>8} {'t_exh':>7} {'t ratio':>7} "
          f"{'cleared':>7} match")
    with create_backend("mujoco") as backend:
        for n in sizes:
            out = {}
            for ex in (False, True):
                plan = PlacementPlan(parse_placement(request(n, grid, cap, ex), Limits()))
                t0 = time.perf_counter()
                answer, sims = simulated(plan, backend)
                out[ex] = (answer, sims, time.perf_counter() - t0)
            (a, sa, ta), (e, se, te) = out[False], out[True]
            match = a["cleared"] == e["cleared"] and a["chosen"] == e["chosen"]
            row = {"blocks": n, "where": "in-process", "grid": grid, "cap": cap, "adaptive_rollouts": a["rollouts"],
                   "adaptive_simulated": sa, "exhaustive_rollouts": e["rollouts"], "rollout_ratio": sa / se,
                   "adaptive_s": ta, "exhaustive_s": te, "time_ratio": ta / te, "cleared": len(a["cleared"]),
                   "decision_matched": match, "chosen_p": a["p_stable"]}
            rows.append(row)
            print(f"{n:>6} {sa:>9} {se:>9} {sa / se:>6.3f} {ta:>7.2f}s {te:>6.1f}s {ta / te:>7.3f} "
                  f"{len(a['cleared']):>7} {match}", flush=True)
    if not args.no_farm and 5 in sizes:
        from coordinator.embedded import EmbeddedFarm
        from stackcause import Client

        with EmbeddedFarm(workers=2, backend="mujoco") as farm, Client(farm.endpoint, timeout_s=900) as client:
            client.query("placement", {**request(2, 3, 10, False)})  # warm the workers
            out = {}
            for ex in (False, True):
                t0 = time.perf_counter()
                out[ex] = (client.query("placement", request(5, grid, cap, ex)), time.perf_counter() - t0)
        (a, ta), (e, te) = out[False], out[True]
        match = a["cleared"] == e["cleared"] and a["chosen"] == e["chosen"]
        row = {"blocks": 5, "where": "embedded farm, 2 workers", "grid": grid, "cap": cap,
               "adaptive_rollouts": a["rollouts"], "exhaustive_rollouts": e["rollouts"],
               "rollout_ratio": a["rollouts"] / e["rollouts"], "adaptive_s": ta, "exhaustive_s": te,
               "time_ratio": ta / te, "cleared": len(a["cleared"]), "decision_matched": match, "chosen_p": a["p_stable"]}
        rows.append(row)
        print(f"farm 5 blocks, 2 workers: adaptive {a['rollouts']} rollouts {ta:.2f} s, exhaustive {e['rollouts']} "
              f"rollouts {te:.1f} s; rollout ratio {row['rollout_ratio']:.3f}, time ratio {row['time_ratio']:.3f}, "
              f"decision matched {match}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
