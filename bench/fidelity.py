"""Engine fidelity: each engine at its defaults against the static-equilibrium oracle and a converged reference.

    python -m bench.fidelity [--seed 0] [--scale 1.0] [--engines mujoco,pybullet] [--jobs 2]
                             [--no-reference] [--config NAME=ENGINE:JSON ...] [--out out/fidelity]

Builds the calibration suites (``bench/suites.py``: columns, yawed, tilted input, bridges, several blocks
per level, blocks on their sides, mixed frictions), runs every conditioned tower once (no noise) on each
engine configuration, and prints per suite and per band of the oracle's relative margin (|margin| / the
critical block's width) the false falls (the oracle balances the tower, the engine lets it fall) and
false stands (the reverse). Towers within ``--clear`` (default 1%) of the limit are listed apart: there the
oracle's verdict is the measure-zero knife edge and no engine is held to it. It also runs the tilted
observations *unconditioned* (what an engine makes of perception's tilts, as information), compares each
default to its converged reference (MuJoCo at 1 ms steps with solref (0.002, 1), PyBullet at 4 kHz with 300
iterations), and
measures rollouts per second of each default against the previous defaults on the same rollouts,
interleaved, as a ratio. ``--scale`` multiplies the suite sizes (1.0: about 1200 towers).

Configurations are ``NAME=ENGINE:{options}``, optionally ``NAME=ENGINE:{options}|{settings}`` with
:class:`~stackcause.physics.SimSettings` overrides; the defaults, references and previous defaults are
built in (``CONFIGS``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import pickle
import statistics
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench import suites
from stackcause.backends import create_backend
from stackcause.noise import SensorNoise, sample_true_states
from stackcause.physics import SimSettings
from stackcause.tower import Tower

SIZES = {"columns": 240, "yawed": 120, "tilted": 30, "bridges": 120, "levels": 80, "sides": 100, "frictions": 100}
BANDS = (0.01, 0.02, 0.05, 0.10, math.inf)
PREVIOUS_SETTINGS = {"rest_tilt_growth_deg": 90.0}  # the rest rule before the tilt-growth check


@dataclass(frozen=True)
class Config:
    name: str
    engine: str
    options: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)

    def sim_settings(self) -> SimSettings:
        return SimSettings.from_dict(self.settings)


CONFIGS = {
    "mujoco": Config("mujoco", "mujoco"),
    "mujoco-reference": Config("mujoco-reference", "mujoco", {"timestep_s": 0.001, "solref": [0.002, 1.0]}),
    "mujoco-previous": Config("mujoco-previous", "mujoco", {"timestep_s": 0.01, "solref": [0.02, 1.0], "snap_tilt_deg": 0,
                                                             "snap_gap_m": 0}, PREVIOUS_SETTINGS),
    "pybullet": Config("pybullet", "pybullet"),
    "pybullet-reference": Config("pybullet-reference", "pybullet", {"timestep_s": 1 / 4000, "solver_iterations": 300}),
    "pybullet-previous": Config("pybullet-previous", "pybullet", {"timestep_s": 1 / 480, "solver_iterations": 100,
                                                                   "contact_erp": 0.3}, PREVIOUS_SETTINGS),
}


def _build_suite(args: tuple[str, int, int]) -> list[suites.SuiteTower]:
    name, count, seed = args
    return suites.SUITES[name](count, seed)


def build_suites(sizes: dict[str, int], seed: int, jobs: int) -> list[suites.SuiteTower]:
    """The suites, generated in ``jobs`` processes (chunks of each suite get their own seeds)."""
    tasks = []
    for name, count in sizes.items():
        if not count:
            continue
        chunk = max(1, math.ceil(count / max(1, jobs)))
        for k, lo in enumerate(range(0, count, chunk)):
            tasks.append((name, min(chunk, count - lo), seed * 1000 + k))
    if jobs <= 1:
        parts = [_build_suite(t) for t in tasks]
    else:
        with ProcessPoolExecutor(jobs) as pool:
            parts = list(pool.map(_build_suite, tasks))
    return [row for part in parts for row in part]


def _simulate(args: tuple[Config, list[tuple[Any, Any]]]) -> list[tuple[bool, float]]:
    config, towers = args
    settings = config.sim_settings()
    out = []
    with create_backend(config.engine, **config.options) as backend:
        for scene, poses in towers:
            o = backend.simulate(scene, np.asarray(poses)[None], settings)
            out.append((bool(o.fell[0]), float(o.sim_time_s[0])))
    return out


def run(config: Config, towers: list[Tower], jobs: int) -> tuple[list[bool], float]:
    """Each tower once on ``config``; returns the verdicts (fell) and the CPU seconds spent."""
    items = [(t.scene, t.poses) for t in towers]
    chunk = max(1, math.ceil(len(items) / max(1, jobs) / 4))
    tasks = [(config, items[lo:lo + chunk]) for lo in range(0, len(items), chunk)]
    began = time.process_time()
    wall = time.monotonic()
    if jobs <= 1:
        parts = [_simulate(t) for t in tasks]
    else:
        with ProcessPoolExecutor(jobs) as pool:
            parts = list(pool.map(_simulate, tasks))
    del began
    return [fell for part in parts for fell, _ in part], time.monotonic() - wall


GAPS_M = (3e-6, 3e-5, 1e-4)


def _opened(poses: np.ndarray, gap_m: float) -> np.ndarray:
    """A column's poses with every block raised ``gap_m`` per block below it."""
    out = poses.copy()
    out[:, 2] += np.arange(len(poses)) * gap_m
    return out


def band_of(rel: float) -> int:
    a = abs(rel)
    for k, hi in enumerate(BANDS):
        if a < hi:
            return k
    return len(BANDS) - 1


def band_names() -> list[str]:
    lo = 0.0
    names = []
    for hi in BANDS:
        names.append(f"<{hi:.0%}" if lo == 0 else (f">{lo:.0%}" if hi == math.inf else f"{lo:.0%}-{hi:.0%}"))
        lo = hi
    return names


def score(rows: list[suites.SuiteTower], fell: list[bool]) -> dict[str, Any]:
    """False falls / false stands per suite and band against the oracle."""
    table: dict[str, dict[int, list[int]]] = {}
    wrong = []
    for row, f in zip(rows, fell):
        cell = table.setdefault(row.suite, {}).setdefault(band_of(row.relative_margin), [0, 0, 0, 0])
        cell[0 if row.stands else 1] += 1
        if row.stands and f:
            cell[2] += 1
        if not row.stands and not f:
            cell[3] += 1
        if (row.stands == f) and abs(row.relative_margin) >= BANDS[0]:
            wrong.append({"suite": row.suite, "label": row.label, "relative_margin": row.relative_margin,
                          "oracle": "stands" if row.stands else "falls", "engine": "fell" if f else "stood"})
    return {"table": table, "wrong": wrong}


def throughput(config: Config, repeats: int, rollouts: int) -> float:
    """Rollouts per CPU second on noisy 5- and 10-block staircases near their limit (as bench_backends)."""
    from bench.bench_backends import tower as staircase

    settings = config.sim_settings()
    work = []
    for n in (5, 10):
        t = staircase(n)
        work.append((t.scene, sample_true_states(t.poses, t.sizes, SensorNoise.isotropic(0.003), 0, np.arange(rollouts))))
    with create_backend(config.engine, **config.options) as backend:
        times = []
        for _ in range(repeats):
            began = time.process_time()
            for scene, poses in work:
                for lo in range(0, rollouts, 25):
                    backend.simulate(scene, poses[lo:lo + 25], settings)
            times.append(time.process_time() - began)
    return 2 * rollouts / statistics.median(times)


def print_table(title: str, result: dict[str, Any]) -> None:
    names = band_names()
    print(f"\n{title}: false falls / false stands against the oracle, per band of |margin| / width (towers stable/unstable)")
    print("| suite | " + " | ".join(names) + " | clear of 1%: wrong |")
    print("|---|" + "---|" * (len(names) + 1))
    total_wrong = 0
    for suite, bands in result["table"].items():
        cells = []
        wrong = 0
        for k in range(len(names)):
            s, u, ff, fs = bands.get(k, [0, 0, 0, 0])
            cells.append(f"{ff}/{fs} ({s}/{u})" if s + u else "-")
            if k > 0:
                wrong += ff + fs
        total_wrong += wrong
        print(f"| {suite} | " + " | ".join(cells) + f" | {wrong} |")
    print(f"wrong where the margin is clear of 1%: {total_wrong}")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m bench.fidelity", description=__doc__.split("\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scale", type=float, default=1.0)
    parser.add_argument("--engines", default="mujoco,pybullet")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--no-reference", action="store_true")
    parser.add_argument("--no-throughput", action="store_true")
    parser.add_argument("--no-unconditioned", action="store_true", help="skip the unconditioned tilted observations")
    parser.add_argument("--config", action="append", default=[], help="NAME=ENGINE:{options}[|{settings}]")
    parser.add_argument("--only", default=None, help="comma-separated configuration names to run")
    parser.add_argument("--throughput-rollouts", type=int, default=200)
    parser.add_argument("--quick", action="store_true", help="a small run (scale 0.1, no reference)")
    parser.add_argument("--out", type=Path, default=Path("out/fidelity"))
    parser.add_argument("--rebuild", action="store_true", help="build the suites again instead of reading the cache")
    args = parser.parse_args(argv)
    if args.quick:
        args.scale, args.no_reference = min(args.scale, 0.1), True
    configs = dict(CONFIGS)
    for spec in args.config:
        name, rest = spec.split("=", 1)
        engine, _, tail = rest.partition(":")
        opts, _, sets = tail.partition("|")
        configs[name] = Config(name, engine, json.loads(opts or "{}"), json.loads(sets or "{}"))
    engines = args.engines.split(",")
    if args.only:
        chosen = args.only.split(",")
    else:
        chosen = [e for e in engines] + ([] if args.no_reference else [f"{e}-reference" for e in engines])
        chosen += [spec.split("=", 1)[0] for spec in args.config]
    sizes = {k: max(1, round(v * args.scale)) for k, v in SIZES.items()}
    began = time.monotonic()
    # the generators are pure functions of the seed, the sizes and their own code: key the cache by all three
    code = hashlib.blake2b(b"".join(Path(m.__file__).read_bytes() for m in (suites, suites.equilibrium,
                                                                          suites.geometry)), digest_size=4).hexdigest()
    cache = args.out / f"suites-seed{args.seed}-scale{args.scale:g}-{code}.pickle"
    if cache.exists() and not args.rebuild:
        rows = pickle.loads(cache.read_bytes())
    else:
        rows = build_suites(sizes, args.seed, args.jobs)
        args.out.mkdir(parents=True, exist_ok=True)
        cache.write_bytes(pickle.dumps(rows))
    print(f"{len(rows)} towers ({', '.join(f'{k} {v}' for k, v in sizes.items())}; tilted: {sizes['tilted']} "
          f"towers x {len(suites.TILTS_DEG)} tilts), seed {args.seed}, built in {time.monotonic() - began:.0f} s; "
          f"{sum(r.stands for r in rows)} stand by the oracle", flush=True)
    towers = [r.tower for r in rows]
    results: dict[str, Any] = {"seed": args.seed, "sizes": sizes, "configs": {}}
    verdicts: dict[str, list[bool]] = {}
    for name in chosen:
        config = configs[name]
        fell, wall = run(config, towers, args.jobs)
        verdicts[name] = fell
        result = score(rows, fell)
        results["configs"][name] = {"config": config.__dict__, "wall_s": wall, **result}
        print_table(f"{name} ({config.engine} {config.options or 'defaults'}{' ' + str(config.settings) if config.settings else ''}; "
                    f"{wall:.0f} s wall)", result)
        for w in result["wrong"][:12]:
            print(f"  {w['suite']}: {w['label']} (margin {w['relative_margin']:+.3f}): oracle {w['oracle']}, engine {w['engine']}")
    # the tilted observations as sent, without conditioning (information: what the engine makes of them)
    tilted = [r for r in rows if r.suite == "tilted"]
    for name in chosen:
        if not tilted or args.no_unconditioned:
            break
        fell, _ = run(configs[name], [r.observed for r in tilted], args.jobs)
        by_tilt: dict[str, list[int]] = {}
        for r, f in zip(tilted, fell):
            tilt = r.label.rsplit("tilt=", 1)[1]
            cell = by_tilt.setdefault(tilt, [0, 0])
            if abs(r.relative_margin) >= BANDS[0]:
                cell[0] += int(r.stands == f)
                cell[1] += 1
        print(f"\n{name} on tilted observations NOT conditioned: wrong / towers clear of 1% per tilt: "
              + ", ".join(f"{k}: {v[0]}/{v[1]}" for k, v in by_tilt.items()))
        results["configs"][name]["unconditioned_tilted"] = by_tilt
    # the conditioned columns with every interface opened by a few microns (a solver's or a float's residue)
    columns = [r for r in rows if r.suite == "columns" and abs(r.relative_margin) >= BANDS[0]]
    for name in chosen:
        if not columns or args.no_unconditioned:
            break
        by_gap = {}
        for gap in GAPS_M:
            gapped = [r.tower.with_poses(_opened(r.tower.poses, gap)) for r in columns]
            fell, _ = run(configs[name], gapped, args.jobs)
            by_gap[f"{gap * 1e6:g} um"] = [sum(int(r.stands == f) for r, f in zip(columns, fell)), len(columns)]
        print(f"{name} on columns with every interface opened by a gap: wrong / towers clear of 1%: "
              + ", ".join(f"{k}: {v[0]}/{v[1]}" for k, v in by_gap.items()))
        results["configs"][name]["gapped_columns"] = by_gap
    # certification (coordinator/certify.py): what the oracle settles without a rollout, against each engine
    from stackcause.coordinator.certify import CERTIFY_BOUND, certify
    from stackcause.coordinator.plans import RolloutJob

    settled = [int(certify(RolloutJob(0, r.tower.scene, r.tower.poses[None], SimSettings()))[0][0]) for r in rows]
    n_cert = sum(v >= 0 for v in settled)
    print(f"\ncertified (tree, |margin| beyond {CERTIFY_BOUND:.0%} of the width): {n_cert} of {len(rows)} towers")
    results["certified"] = n_cert
    for name in chosen:
        wrong = sum(1 for v, f in zip(settled, verdicts[name]) if v >= 0 and (v == 0) != f)
        print(f"  {name}: {wrong} certified verdicts differ from the engine's")
        results["configs"][name]["certified_disagreements"] = wrong
    # each default against its converged reference
    for e in engines:
        ref = f"{e}-reference"
        if e in verdicts and ref in verdicts:
            clear = [abs(r.relative_margin) >= BANDS[0] for r in rows]
            differ = sum(a != b for a, b, c in zip(verdicts[e], verdicts[ref], clear) if c)
            print(f"\n{e} vs {ref}: {differ} of {sum(clear)} towers clear of 1% get another verdict")
            results["configs"][e]["differs_from_reference"] = differ
    if not args.no_throughput:
        print("\nrollouts per CPU second (noisy 5- and 10-block staircases, jobs of 25), defaults / previous defaults, "
              "interleaved, median of 3:")
        for e in engines:
            prev = f"{e}-previous"
            new_rate, old_rate = [], []
            for _ in range(3):
                new_rate.append(throughput(configs[e], 1, args.throughput_rollouts))
                old_rate.append(throughput(configs[prev], 1, args.throughput_rollouts))
            ratio = statistics.median(n / o for n, o in zip(new_rate, old_rate))
            print(f"  {e}: {statistics.median(new_rate):.0f} vs {statistics.median(old_rate):.0f} rollouts/s: "
                  f"cost per rollout {1 / ratio:.2f}x the previous defaults")
            results["configs"][e]["throughput_ratio"] = ratio
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"fidelity-seed{args.seed}.json"
    path.write_text(json.dumps(results, indent=1, default=str))
    print(f"\n(results in {path}; {time.monotonic() - began:.0f} s in all)")
    return results


if __name__ == "__main__":
    main()
