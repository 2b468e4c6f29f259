"""Explanations: rollouts and wall time per explanation for 2-, 3- and 5-block
episodes, and how the interval width shrinks with samples.

    python -m bench.bench_explain [--quick] [--farm]

In-process on one MuJoCo backend by default (the cost of the worlds themselves);
``--farm`` runs the same explanations through an embedded farm (one worker per core).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from stackcause.coordinator.explain import ExplainPlan, parse_explain
from stackcause.coordinator.local import run_plan
from stackcause.coordinator.requests import Limits
from stackcause.backends import create_backend

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def cubes(n_observed: int, offsets: list[float]) -> dict:
    return {"blocks": [{"name": f"b{k}", "size": [0.05] * 3, "mass": 0.1,
                        "position": [offsets[k], 0.0, 0.025 + 0.05 * k]} for k in range(n_observed)]}


def episode(n_blocks: int) -> dict:
    """n_blocks in the world: n_blocks - 1 observed cubes plus the placed one; noisy enough to fall often."""
    n = n_blocks - 1
    offsets = [0.0, 0.004, 0.008, 0.006, 0.010][:n]
    return {
        "name": f"{n_blocks}-block",
        "tower": cubes(n, offsets),
        "sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002},
        "actuation_noise": {"sigma_x_m": 0.012, "sigma_y_m": 0.012},
        "block": {"name": "placed", "size": [0.05] * 3, "mass": 0.1, "friction": 0.5},
        "action": {"x": offsets[n - 1] + 0.015, "y": 0.0, "yaw": 0.0},
        "outcome": "fell",
    }


def run(request: dict, backend=None, client=None) -> tuple[dict, float]:
    started = time.perf_counter()
    if client is not None:
        answer = client.query("explain", request)
    else:
        answer = run_plan(ExplainPlan(parse_explain(request, Limits())), backend)
    return answer, time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench.bench_explain")
    parser.add_argument("--quick", action="store_true", help="fewer samples")
    parser.add_argument("--farm", action="store_true", help="through an embedded farm instead of in-process")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    args, _ = parser.parse_known_args(argv)
    samples = 150 if args.quick else 400
    figures: dict = {"per_episode": [], "width": []}
    farm = client = None
    backend = None
    if args.farm:
        from stackcause.coordinator.embedded import EmbeddedFarm
        from stackcause import Client

        farm = EmbeddedFarm(backend="mujoco").__enter__()
        client = Client(farm.endpoint, timeout_s=600).__enter__()
    else:
        backend = create_backend("mujoco")
    try:
        print(f"explanations ({'embedded farm' if farm else 'in-process, 1 core'}), mujoco, "
              f"{samples} abduction + {samples} prior samples, 5x5 action grid x 60")
        print(f"{'episode':10s} {'accepted':>8s} {'rollouts':>9s} {'wall s':>7s} {'rollouts/s':>10s}  top cause (PNS)  worlds")
        for n_blocks in (2, 3, 5):
            request = {"episode": episode(n_blocks), "samples": samples, "grid_samples": 60, "seed": 1}
            answer, wall = run(request, backend, client)
            top = answer["causes"][0]
            row = {"blocks": n_blocks, "accepted": answer["accepted"], "rollouts": answer["rollouts"],
                   "wall_s": wall, "top": top["variable"], "pns": top["pns"]["value"], "worlds": answer["worlds"],
                   "headline": answer["top_cause"]}
            figures["per_episode"].append(row)
            print(f"{n_blocks:>2d} blocks  {row['accepted']:8d} {row['rollouts']:9d} {wall:7.1f} "
                  f"{row['rollouts'] / wall:10.0f}  {top['variable']} ({top['pns']['value']:.2f})  {answer['worlds']}",
                  flush=True)
        print("\ninterval width (95%) against samples, 3-block episode, no action grid, no flips:")
        print(f"{'samples':>7s} {'accepted':>8s} {'rollouts':>8s} {'wall s':>7s}  width of PN / PNS of the top cause")
        for n in ((50, 100, 200) if args.quick else (50, 100, 200, 400, 800)):
            request = {"episode": episode(3), "samples": n, "grid": 0, "flip_top": 0, "seed": 1}
            answer, wall = run(request, backend, client)
            top = answer["causes"][0]
            pn_w = top["pn"]["ci"][1] - top["pn"]["ci"][0]
            pns_w = top["pns"]["ci"][1] - top["pns"]["ci"][0]
            figures["width"].append({"samples": n, "accepted": answer["accepted"], "rollouts": answer["rollouts"],
                                     "wall_s": wall, "top": top["variable"], "pn_width": pn_w, "pns_width": pns_w})
            print(f"{n:7d} {answer['accepted']:8d} {answer['rollouts']:8d} {wall:7.1f}  {top['variable']}: "
                  f"PN {top['pn']['value']:.2f} width {pn_w:.3f} / PNS {top['pns']['value']:.2f} width {pns_w:.3f}",
                  flush=True)
    finally:
        if client is not None:
            client.__exit__(None, None, None)
        if farm is not None:
            farm.__exit__(None, None, None)
        if backend is not None:
            backend.close()
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
