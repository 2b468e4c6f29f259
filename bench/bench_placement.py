"""Placement: adaptive versus exhaustive sampling, rollouts and wall time, same run.

    python -m bench.bench_placement [--quick] [--no-farm] [--cap N] [--grid N]

For 2, 3, 5 and 10-block towers (5 cm cubes, the top ones slightly offset, the
next block a 5 cm cube), an N x N grid (default 11) with a per-candidate cap
(default 100), sensor noise 2 mm and actuation noise 3 mm: the adaptive plan
and the exhaustive plan (every candidate to the cap) in-process on MuJoCo, and
for the 5-block tower also through the embedded farm (2 workers). Prints one
line per run and whether the decisions (cleared set, chosen pose) matched.

The adaptive plan runs with convex imputation (the default) and, with
``--impute none`` added to the modes, without. Per tower it also reports the
imputation check against the exhaustive run of the same seed: how many imputed
outcomes differ from the simulated ones ("violations"), and how many simulated
falls in the exhaustive grid lie inside the convex hull of the same sample's
stood candidates ("hull conflicts": what would make any convex imputation wrong).
"""

from __future__ import annotations

import argparse
import json
import time

from stackcause.coordinator.local import run_plan
from stackcause.coordinator.placement import PlacementPlan, parse_placement
from stackcause.coordinator.requests import Limits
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


def request(n_blocks, grid, cap, exhaustive, impute="convex"):
    return {
        "tower": tower(TOWERS[n_blocks]).to_dict(),
        "block": {"name": "next", "size": [CUBE] * 3, "mass": 0.1},
        "grid": grid, "samples_per_candidate": cap, "seed": 7, "exhaustive": exhaustive, "impute": impute,
        # The plan itself is measured: the conditioning on the tower standing (its own NULL rollouts,
        # about 1.25 x cap on these towers, which always stand) is the same for both modes.
        "given_standing": False,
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
    ap.add_argument("--impute", nargs="+", default=["convex"], choices=["convex", "none"],
                    help="adaptive modes to run against the exhaustive grid")
    args = ap.parse_args(argv)
    grid, cap = (7, 40) if args.quick else (args.grid, args.cap)
    sizes = args.blocks or ([2, 5] if args.quick else [2, 3, 5, 10])
    rows = []
    print(f"placement: {grid}x{grid} grid, cap {cap}, sensor 2 mm, actuation 3 mm, threshold 0.9, mujoco in-process")
    print(f"{'blocks':>6} {'impute':>6} {'adaptive':>9} {'exhaust.':>9} {'ratio':>6} {'t_adapt':>8} {'t_exh':>7} "
          f"{'t ratio':>7} {'cleared':>7} match {'imputed':>7} {'violations':>10} {'hull conflicts':>14}")
    with create_backend("mujoco") as backend:
        for n in sizes:
            out = {}
            for mode in [*args.impute, "exhaustive"]:
                ex = mode == "exhaustive"
                plan = PlacementPlan(parse_placement(request(n, grid, cap, ex, "none" if ex else mode), Limits()))
                t0 = time.perf_counter()
                answer, sims = simulated(plan, backend)
                out[mode] = (answer, sims, time.perf_counter() - t0, plan)
            e, se, te, eplan = out["exhaustive"]
            for mode in args.impute:
                a, sa, ta, aplan = out[mode]
                match = a["cleared"] == e["cleared"] and a["chosen"] == e["chosen"]
                imputed = (aplan._known_mat >= 0) & (aplan._sim < 0)
                violations = int((aplan._known_mat[imputed] != eplan._sim[imputed]).sum())
                row = {"blocks": n, "where": "in-process", "impute": mode, "grid": grid, "cap": cap,
                       "adaptive_rollouts": a["rollouts"], "adaptive_simulated": sa, "exhaustive_rollouts": e["rollouts"],
                       "rollout_ratio": sa / se, "adaptive_s": ta, "exhaustive_s": te, "time_ratio": ta / te,
                       "cleared": len(a["cleared"]), "decision_matched": match, "chosen_p": a["p_stable"],
                       "imputed_outcomes": int(imputed.sum()), "imputation_violations": violations,
                       "hull_conflicts_exhaustive": e["imputation_conflicts"],
                       "exhaustive_falls": int((eplan._sim == 0).sum())}
                rows.append(row)
                print(f"{n:>6} {mode:>6} {sa:>9} {se:>9} {sa / se:>6.3f} {ta:>7.2f}s {te:>6.1f}s {ta / te:>7.3f} "
                      f"{len(a['cleared']):>7} {match!s:>5} {int(imputed.sum()):>7} {violations:>10} "
                      f"{e['imputation_conflicts']:>7}/{row['exhaustive_falls']}", flush=True)
    if not args.no_farm and 5 in sizes:
        from stackcause.coordinator.embedded import EmbeddedFarm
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
               "adaptive_rollouts": a["rollouts_simulated"], "exhaustive_rollouts": e["rollouts_simulated"],
               "rollout_ratio": a["rollouts_simulated"] / e["rollouts_simulated"], "adaptive_s": ta, "exhaustive_s": te,
               "time_ratio": ta / te, "cleared": len(a["cleared"]), "decision_matched": match, "chosen_p": a["p_stable"]}
        rows.append(row)
        print(f"farm 5 blocks, 2 workers: adaptive {a['rollouts_simulated']} rollouts {ta:.2f} s, exhaustive {e['rollouts_simulated']} "
              f"rollouts {te:.1f} s; rollout ratio {row['rollout_ratio']:.3f}, time ratio {row['time_ratio']:.3f}, "
              f"decision matched {match}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
