"""Stability prediction where physics might matter: the model against the static rule, per regime.

    .venv/bin/python -m bench.regimes [--towers 100] [--seed 0] [--sensor-sigma 0.001] [--regimes ...] [--json F]
    .venv/bin/python -m bench.regimes --table F.json ...      (the docs' table from --json files)

The populations are the calibration suites' generators (bench/suites.py, not copied): mixed sizes
(``mixed``: the mixed-size columns), ``bridges``, ``levels`` (several blocks per level), ``sides`` (bars and
slabs on their sides or ends), ``frictions`` (frictions 0.15-1.0), and two dynamic regimes on the same
generators, ``drops`` (mixed columns) and ``drops-slippery`` (the low-friction towers), whose last block is
released 5-30 mm above its rest, tilted 0-5 degrees. The protocol and its predictors: evaluation/regimes.py.
At-rest regimes query an embedded farm (model engine, ``physics_only``); drops run the model's engine in
this process on the same belief samples (the request format cannot carry a release).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from bench import suites
from stackcause.backends import create_backend
from stackcause.evaluation.regimes import Population, RegimeConfig, Release, run_regime

AT_REST = ("mixed", "bridges", "levels", "sides", "frictions")
DROPS = ("drops", "drops-slippery")
REGIMES = AT_REST + DROPS
CALIBRATION_SEED_OFFSET = 1000


def _rows(regime: str, count: int, seed: int) -> list[suites.SuiteTower]:
    if regime in ("mixed", "drops"):
        rows = suites.columns(2 * count, seed)
        return [r for r in rows if r.label.startswith("mixed")][:count]
    if regime == "drops-slippery":
        return suites.frictions(count, seed)
    return suites.SUITES[regime](count, seed)


def population(regime: str, count: int, calibration: int, seed: int,
               release_height_m: tuple[float, float] | None = None) -> Population:
    rows = _rows(regime, count, seed)
    cal = _rows(regime, calibration, seed + CALIBRATION_SEED_OFFSET)
    release = None
    if regime in DROPS:
        release = Release() if release_height_m is None else Release(height_m=tuple(release_height_m))  # type: ignore[arg-type]
    return Population(regime, [r.tower for r in rows], [r.tower for r in cal], release=release,
                      labels=[r.label for r in rows])


def row(m: dict) -> str:
    def acc(name: str) -> str:
        return f"{m[name]['accuracy']:.2f}/{m[name]['brier']:.3f}"

    t = m["model_vs_static_rule"]
    b = m["model_vs_rule_on_belief"]
    return (f"model {acc('model')}  rule-on-belief {acc('rule_on_belief')}  static {acc('static_rule')}  "
            f"calibrated {acc('calibrated')}  oracle-on-truth {acc('oracle_on_truth')}  "
            f"lead {m['lead_over_static_rule'] * 100:+.0f} pts (vs static {t['model_only']}-{t['other_only']} "
            f"p {t['p']:.2g}; vs rule on belief {b['model_only']}-{b['other_only']} p {b['p']:.2g})  "
            f"sample disagreement {m['sample_disagreement']:.1f}/tower")


def markdown_table(files: list[Path]) -> str:
    """The docs' table: one row per (regime, seed) of the --json files given."""
    out = ["| regime | seed | towers (stood) | model acc. / Brier | rule on the belief | static rule | calibrated rule | "
           "oracle on the truth | constant (majority / base rate) | model - static rule (pts) | model vs static rule (p) | model vs rule on belief (p) | "
           "samples where simulator and oracle differ (per tower) |", "|" + "---|" * 13]
    rows = []
    for f in files:
        data = json.loads(Path(f).read_text())
        for res in data["results"]:
            rows.append((REGIMES.index(res["population"]), res["config"]["seed"], res))
    for _, seed, res in sorted(rows, key=lambda r: (r[0], r[1])):
        m = res["metrics"]

        def ab(name: str) -> str:
            return f"{m[name]['accuracy']:.2f} / {m[name]['brier']:.3f}"

        t, b = m["model_vs_static_rule"], m["model_vs_rule_on_belief"]
        rate = m["stood"] / m["towers"]
        name = res["population"] + (f" ({res['release']['height_m'][0] * 1000:g}-{res['release']['height_m'][1] * 1000:g} mm)"
                                    if res.get("release") else "")
        out.append(f"| {name} | {seed} | {m['towers']} ({m['stood']}) | {ab('model')} | {ab('rule_on_belief')} | "
                   f"{ab('static_rule')} | {ab('calibrated')} | {ab('oracle_on_truth')} | "
                   f"{max(rate, 1 - rate):.2f} / {rate * (1 - rate):.3f} | "
                   f"{m['lead_over_static_rule'] * 100:+.0f} | {t['model_only']}-{t['other_only']} ({t['p']:.2g}) | "
                   f"{b['model_only']}-{b['other_only']} ({b['p']:.2g}) | {m['sample_disagreement']:.1f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "--table":
        print(markdown_table([Path(f) for f in argv[1:]]))
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--towers", type=int, default=100)
    p.add_argument("--calibration", type=int, default=60, help="towers the calibrated rule is fitted on")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sensor-sigma", type=float, default=0.001)
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--regimes", nargs="+", choices=REGIMES, default=list(REGIMES))
    p.add_argument("--model-backend", default="mujoco")
    p.add_argument("--world-backend", default="pybullet")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--release-height", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="drops: the release height uniform in LO..HI metres (default 0.005 0.03)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    cfg = RegimeConfig(sensor_sigma_m=args.sensor_sigma, samples=args.samples, seed=args.seed,
                       model_backend=args.model_backend, world_backend=args.world_backend)
    results = []
    say = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    need_farm = any(r in AT_REST for r in args.regimes)
    from stackcause import Client
    from stackcause.coordinator.embedded import EmbeddedFarm

    with create_backend(args.world_backend) as world, create_backend(args.model_backend) as engine:
        farm = EmbeddedFarm(workers=args.workers, backend=args.model_backend).__enter__() if need_farm else None
        client = Client(farm.endpoint, timeout_s=900).__enter__() if farm else None
        try:
            print(f"regimes: {args.towers} towers each, seed {args.seed}, sensor {args.sensor_sigma * 1000:g} mm, "
                  f"{args.samples} samples, model {args.model_backend}, world {args.world_backend}", flush=True)
            for regime in args.regimes:
                began = time.monotonic()
                pop = population(regime, args.towers, args.calibration, args.seed, args.release_height)
                res = run_regime(cfg, pop, world, model=client, model_engine=engine, log=say)
                res["elapsed_s"] = time.monotonic() - began
                results.append(res)
                print(f"{regime:15s} {row(res['metrics'])}  ({res['elapsed_s']:.0f} s)", flush=True)
        finally:
            if client:
                client.__exit__(None, None, None)
            if farm:
                farm.__exit__(None, None, None)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"command": "python -m bench.regimes " + " ".join(argv),
                                         "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
