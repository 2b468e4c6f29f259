"""Placement: adaptive versus exhaustive sampling, rollouts and wall time, same run.

    python -m bench.bench_placement [--quick] [--no-farm] [--cap N] [--grid N]
    python -m bench.bench_placement --cli [--repeats 3]      # the CLI against its physics floor

``--cli``: ``stackcause place`` as a whole process (examples/tower5.json and a 5-cube staircase 4 mm inside its
limit; 11 x 11, cap 100, sensor 2 mm, actuation 3 mm, the default certification and conditioning), run cold
(``--cold``: the command starts and ends its own farm), first-use (no warm farm yet: the command starts it)
and warm (the farm found running), interleaved with the physics floor of the rollouts the query simulated:
the same plan run in-process records the jobs it sends (the same seed gives the same jobs), and those jobs
alone on the backend, over two cores, are the floor.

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


STAIRCASE_MARGIN_M = 0.004


def staircase(n: int = 5, margin_m: float = STAIRCASE_MARGIN_M, width_m: float = CUBE) -> dict:
    """n cubes, each shifted the same way, the bottom interface ``margin_m`` inside its static limit."""
    step = (width_m - 2 * margin_m) / n
    return {"blocks": [{"name": f"b{k}", "size": [width_m] * 3, "mass": 0.1,
                        "position": [step * k, 0.0, width_m / 2 + width_m * k]} for k in range(n)]}


def cli_floor(tower_file: str, block_file: str, backend, seed: int = 0,
              physics_only: bool = False) -> tuple[float, int, dict]:
    """The physics floor of what ``stackcause place`` simulates: the same plan in-process, its sent jobs recorded,
    then those jobs alone on the backend (one core), divided by two (the farm's two cores). ``physics_only``: the
    same decision with certification off (every outcome simulated), the floor the command would face without it."""
    import json as _json

    from stackcause.coordinator.queries import PLANNERS

    req = {"tower": _json.load(open(tower_file)), "block": _json.load(open(block_file)),
           "sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002},
           "actuation_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}, "seed": seed}
    if physics_only:
        req["physics_only"] = True
    jobs = []
    real = backend.simulate

    def recording(scene, poses, settings):
        jobs.append((scene, poses, settings))
        return real(scene, poses, settings)

    backend.simulate = recording
    try:
        answer = run_plan(PLANNERS["placement"](req, Limits(), 25), backend)
    finally:
        backend.simulate = real
    t0 = time.perf_counter()
    for scene, poses, settings in jobs:
        backend.simulate(scene, poses, settings)
    return (time.perf_counter() - t0) / 2, sum(len(p) for _, p, _ in jobs), answer


def cli_bench(repeats: int, seed: int = 0) -> list[dict]:
    import os
    import statistics
    import subprocess
    import sys
    import tempfile
    from pathlib import Path as _Path

    stair = _Path(tempfile.mkdtemp(prefix="sc-bench-")) / "staircase5.json"
    stair.write_text(json.dumps(staircase()))
    towers = {"tower5": "examples/tower5.json", "staircase5-4mm": str(stair)}
    exe = str(_Path(sys.executable).parent / "stackcause")
    runtime = tempfile.mkdtemp(prefix="sc-warm-")
    env = {**os.environ, "XDG_RUNTIME_DIR": runtime, "STACKCAUSE_WARM_FARM": "1", "STACKCAUSE_WARM_IDLE_S": "2"}
    rows = []

    def place(tower_file, *extra):
        t0 = time.perf_counter()
        proc = subprocess.run([exe, "place", tower_file, "--block", "examples/block.json", "--sensor-sigma", "0.002",
                               "--actuation-sigma", "0.003", "--workers", "2", "--seed", str(seed), "--json", *extra],
                              env=env, capture_output=True, text=True, timeout=300)
        wall = time.perf_counter() - t0
        if proc.returncode:
            raise RuntimeError(proc.stderr)
        return wall, json.loads(proc.stdout)

    def wait_farm_gone():
        deadline = time.time() + 30
        while time.time() < deadline and list(_Path(runtime).glob("stackcause/*.ready")):
            time.sleep(0.2)

    print(f"stackcause place, 11 x 11, cap 100, sensor 2 mm, actuation 3 mm, 2 workers, seed {seed}; wall of the whole command "
          "against the physics floor of the rollouts it simulated (2 cores)", flush=True)
    with create_backend("mujoco") as backend:
        for name, tower_file in towers.items():
            cold, first, warm, floors, po_floors = [], [], [], [], []
            for _ in range(repeats):
                floor, simulated, ref = cli_floor(tower_file, "examples/block.json", backend, seed)
                floors.append(floor)
                po_floor, _, po_ref = cli_floor(tower_file, "examples/block.json", backend, seed, physics_only=True)
                po_floors.append(po_floor)
                assert po_ref["chosen"] == ref["chosen"], "certified and physics-only decisions differ"
                w, a = place(tower_file, "--cold")
                cold.append(w)
                wait_farm_gone()
                w, b = place(tower_file)  # no warm farm yet: this command starts it
                first.append(w)
                w, c = place(tower_file)  # found running
                warm.append(w)
                for ans in (a, b, c):
                    assert ans["chosen"] == ref["chosen"] and ans["cleared"] == ref["cleared"], "CLI and in-process disagree"
                    assert ans.get("rollouts_simulated") == ref.get("rollouts_simulated")
            med = statistics.median
            row = {"tower": name, "simulated": simulated, "floor_s": med(floors), "cold_s": med(cold),
                   "first_use_s": med(first), "warm_s": med(warm),
                   "cold_over_floor": med(c / f for c, f in zip(cold, floors)),
                   "first_use_over_floor": med(c / f for c, f in zip(first, floors)),
                   "warm_over_floor": med(c / f for c, f in zip(warm, floors)),
                   "physics_only_floor_s": med(po_floors),
                   "warm_over_physics_only_floor": med(c / f for c, f in zip(warm, po_floors)), "repeats": repeats}
            rows.append(row)
            print(f"  {name}: {simulated} rollouts simulated; floor {row['floor_s']:.2f} s; cold {row['cold_s']:.2f} s "
                  f"({row['cold_over_floor']:.1f}x); first use {row['first_use_s']:.2f} s ({row['first_use_over_floor']:.1f}x); "
                  f"warm {row['warm_s']:.2f} s ({row['warm_over_floor']:.1f}x); physics-only floor of the same decision "
                  f"{row['physics_only_floor_s']:.2f} s (warm {row['warm_over_physics_only_floor']:.2f}x of it)", flush=True)
    wait_farm_gone()
    return rows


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
    ap.add_argument("--cli", action="store_true", help="only the CLI against its physics floor")
    ap.add_argument("--repeats", type=int, default=3, help="with --cli: interleaved rounds (medians quoted)")
    ap.add_argument("--seed", type=int, default=0, help="with --cli: the queries' seed")
    args = ap.parse_args(argv)
    if args.cli:
        rows = cli_bench(args.repeats, args.seed)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=1)
        return 0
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
