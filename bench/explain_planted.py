"""Top-1 accuracy of explanations on episodes whose cause is known by construction (bench/planted.py).

    python -m bench.explain_planted --count 200 --engines mujoco,pybullet [--seed 0] [--samples 150]
        [--contrast-samples 60] [--min-accepted 20] [--max-samples 1200] [--episodes FILE.jsonl] [--json OUT]

Each planted episode is explained on each engine in-process (the same plan the
farm runs, certification included); the answer's headline (``top_cause``: the
first ranked cause with PN >= 0.5, or none) is right when it is one of the
episode's expected causes: ``actuation`` for a release slip, ``perception:<k>``
for block k misperceived (or ``sensor``, the total sensor effect, when k is the
block the command was placed on: its abducted value is that block's
misperception and its sentence names that block), ``action`` for a bad command,
none for a tower that stood. Accuracy is printed per cause type and engine, the
identifiable episodes apart from the others.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from stackcause.backends import create_backend
from stackcause.coordinator.local import run_plan
from stackcause.coordinator.queries import PLANNERS
from stackcause.coordinator.requests import Limits
from stackcause.errors import ContradictoryEvidence

from .planted import CAUSES, generate


def explain_request(episode: dict[str, Any], args: argparse.Namespace, seed: int) -> dict[str, Any]:
    return {"episode": episode, "samples": args.samples, "contrast_samples": args.contrast_samples, "seed": seed,
            "grid": 0, "flip_top": 0, "min_accepted": args.min_accepted, "max_samples": args.max_samples,
            "physics_only": args.physics_only}


def score(planted: list[dict[str, Any]], engine: str, args: argparse.Namespace, seed: int, log=None) -> list[dict]:
    rows = []
    with create_backend(engine) as backend:
        for p in planted:
            started = time.perf_counter()
            try:
                answer = run_plan(PLANNERS["explain"](explain_request(p["episode"], args, seed), Limits(), 64), backend)
                top, error = answer["top_cause"], None
                rollouts, accepted = answer["rollouts"], answer["accepted"]
                ranked = [(c["variable"], c["pn"]["value"], c["pns"]["value"]) for c in answer["causes"][:3]]
            except ContradictoryEvidence as exc:
                top, error, rollouts, accepted, ranked = "error", exc.message, 0, 0, []
            row = {"name": p["name"], "cause": p["cause"], "identifiable": p["identifiable"], "engine": engine,
                   "level": p.get("level"), "blocks": len(p["episode"]["tower"]["blocks"]),
                   "placed_mass_kg": p["episode"]["block"]["mass"],
                   "expected": p["expected"], "top": top, "right": top in p["expected"], "rollouts": rollouts,
                   "accepted": accepted, "ranked": ranked, "error": error,
                   "wall_s": time.perf_counter() - started}
            rows.append(row)
            if log is not None:
                log(f"{engine} {p['name']}: top {top} expected {p['expected']} {'ok' if row['right'] else 'WRONG'} "
                    f"(identifiable {p['identifiable']}, {accepted} accepted, {rollouts} rollouts, "
                    f"{row['wall_s']:.1f} s) {ranked}")
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    engines = sorted({r["engine"] for r in rows})
    lines = ["| cause | engine | identifiable: right / n | top-1 | not identifiable: right / n | top-1 |",
             "|---|---|---|---|---|---|"]

    def cell(sel: list[dict]) -> tuple[str, str]:
        if not sel:
            return "0 / 0", "-"
        right = sum(r["right"] for r in sel)
        return f"{right} / {len(sel)}", f"{right / len(sel):.0%}"

    for cause in CAUSES + ("all",):
        for engine in engines:
            sel = [r for r in rows if r["engine"] == engine and (cause == "all" or r["cause"] == cause)]
            a = cell([r for r in sel if r["identifiable"]])
            b = cell([r for r in sel if not r["identifiable"]])
            lines.append(f"| {cause} | {engine} | {a[0]} | {a[1]} | {b[0]} | {b[1]} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench.explain_planted", description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=200, help="planted episodes (cause types in turn)")
    parser.add_argument("--seed", type=int, default=0, help="generator seed; the explanations use the same seed")
    parser.add_argument("--engines", default="mujoco,pybullet")
    parser.add_argument("--samples", type=int, default=150)
    parser.add_argument("--contrast-samples", type=int, default=60)
    parser.add_argument("--min-accepted", type=int, default=20)
    parser.add_argument("--max-samples", type=int, default=1200)
    parser.add_argument("--physics-only", action="store_true",
                        help="simulate every outcome (by default the static oracle certifies most of them)")
    parser.add_argument("--episodes", type=Path, default=None, help="read planted episodes from this file instead")
    parser.add_argument("--json", type=Path, default=None, help="write every row here")
    args = parser.parse_args(argv)
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    if args.episodes is not None:
        planted = [json.loads(line) for line in args.episodes.read_text().splitlines() if line.strip()]
    else:
        planted = [p.to_dict() for p in generate(args.count, args.seed, log=say)]
    rows = []
    for engine in args.engines.split(","):
        rows += score(planted, engine, args, args.seed, log=say)
    print(f"{len(planted)} planted episodes (seed {args.seed}), {args.samples} samples, {args.contrast_samples} prior "
          f"worlds, min_accepted {args.min_accepted}, max_samples {args.max_samples}"
          + (", physics only" if args.physics_only else ", certified outcomes"))
    print(table(rows))
    for engine in sorted({r["engine"] for r in rows}):
        sel = [r for r in rows if r["engine"] == engine]
        print(f"{engine}: {sum(r['rollouts'] for r in sel)} rollouts, {sum(r['wall_s'] for r in sel):.0f} s")
    wrong = [r for r in rows if not r["right"]]
    for r in wrong:
        print(f"  wrong: {r['engine']} {r['name']} (identifiable {r['identifiable']}): top {r['top']}, expected "
              f"{r['expected']}; ranked {[(v, round(pn or 0, 2), round(pns or 0, 2)) for v, pn, pns in r['ranked']]}")
    if args.json:
        args.json.write_text(json.dumps({"planted": planted, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
