"""Measure perception: render towers of 2..8 blocks with their markers from several camera poses and distances,
reconstruct them, score every block against the truth, and derive the sensor noise the model should use.

    python -m bench.perception --seed 0 --out out/perception            # errors, sigmas, figures
    python -m bench.perception --seed 0 --predict --out out/perception  # and predictions image vs truth (a farm)

Images come from PyBullet's TinyRenderer on the CPU (stackcause.perception.rendering) at the camera file's
resolution, supersampled 2x, blurred by ``--blur`` px and given ``--noise`` grey levels of pixel noise. A view
whose reconstruction refuses (a block not seen, an ambiguous single marker) counts as a refusal, per distance;
the errors are over the blocks of the views that reconstructed. The sigmas are the RMS errors per axis (x, y)
and of yaw over all those blocks, written as the camera file's ``sensor_noise`` with ``--write-camera``.

``--predict`` asks an embedded farm P(stands) for the tower perceived from each view and for the true tower,
with the derived sensor noise and one seed (common random numbers), and compares them where the true tower's
static margin (stackcause.equilibrium.static_margin) exceeds three sigmas.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from stackcause import geometry
from stackcause.errors import StackcauseError
from stackcause.perception import ReconstructionOptions, SensorNoise, load_camera, load_catalog, perceive
from stackcause.perception import synthetic as syn
from stackcause.perception.rendering import ImageEffects, Renderer, orbit

ROOT = Path(__file__).resolve().parent.parent


def yaw_error_rad(got: Any, want: Any) -> float:
    r = geometry.quat_to_matrix(np.array(got.orientation_xyzw)) @ geometry.quat_to_matrix(np.array(want.orientation_xyzw)).T
    return math.atan2(r[1, 0], r[0, 0])


def run(args: argparse.Namespace) -> dict[str, Any]:
    camera = load_camera(args.camera)
    catalog = load_catalog(args.catalog)
    rng = np.random.default_rng(args.seed)
    towers = [syn.random_tower(catalog, n, rng) for n in range(args.min_blocks, args.max_blocks + 1)
              for _ in range(args.towers_per_size)]
    views = []
    blocks: list[dict[str, Any]] = []
    started = time.monotonic()
    with Renderer(camera.intrinsics, supersample=args.supersample) as renderer:
        for t_index, truth in enumerate(towers):
            top = truth.top_z()
            for distance in args.distances:
                for v in range(args.views):
                    azimuth = float(rng.uniform(-180, 180))
                    elevation = float(rng.uniform(*args.elevation))
                    pose = orbit(distance, azimuth, elevation, (0.0, 0.0, top / 2))
                    effects = ImageEffects(args.blur, args.noise, seed=args.seed * 1000 + len(views))
                    image = renderer.render(truth, catalog, pose, camera.board, effects)
                    record: dict[str, Any] = {"tower": t_index, "blocks": truth.n_blocks, "distance_m": distance,
                                              "azimuth_deg": round(azimuth, 1), "elevation_deg": round(elevation, 1)}
                    try:
                        seen = perceive(image, camera, catalog, ReconstructionOptions(absent=syn.absent(catalog, truth)))
                    except StackcauseError as exc:
                        record.update(outcome=exc.code, message=str(exc)[:200])
                        views.append(record)
                        continue
                    record["outcome"] = "ok"
                    got = {b.name: b for b in seen.tower.blocks}
                    markers = {b.name: len(b.markers) for b in seen.reconstruction.blocks}
                    for want in truth.blocks:
                        b = got[want.name]
                        d = np.array(b.position_m) - np.array(want.position_m)
                        blocks.append({"tower": t_index, "view": len(views), "distance_m": distance, "block": want.name,
                                       "markers": markers[want.name], "dx_m": float(d[0]), "dy_m": float(d[1]),
                                       "dz_m": float(d[2]), "yaw_rad": yaw_error_rad(b, want)})
                    record["perceived"] = seen.tower.to_dict()
                    views.append(record)
                    if args.verbose:
                        print(f"tower {t_index} ({truth.n_blocks} blocks) at {distance} m: ok", file=sys.stderr)
    return {"towers": [t.to_dict() for t in towers], "views": views, "blocks": blocks,
            "render_and_perceive_s": time.monotonic() - started}


def summarise(result: dict[str, Any], distances: list[float]) -> dict[str, Any]:
    out: dict[str, Any] = {"per_distance": []}
    blocks = result["blocks"]
    for d in distances:
        vs = [v for v in result["views"] if v["distance_m"] == d]
        bs = [b for b in blocks if b["distance_m"] == d]
        refused: dict[str, int] = {}
        for v in vs:
            if v["outcome"] != "ok":
                refused[v["outcome"]] = refused.get(v["outcome"], 0) + 1
        row: dict[str, Any] = {"distance_m": d, "views": len(vs), "reconstructed": len(vs) - sum(refused.values()),
                               "refused": refused, "blocks": len(bs)}
        if bs:
            xy = np.hypot([b["dx_m"] for b in bs], [b["dy_m"] for b in bs])
            yaw = np.degrees(np.abs([b["yaw_rad"] for b in bs]))
            row.update(xy_mm_median=float(np.median(xy) * 1000), xy_mm_p95=float(np.percentile(xy, 95) * 1000),
                       xy_mm_max=float(xy.max() * 1000), yaw_deg_median=float(np.median(yaw)),
                       yaw_deg_p95=float(np.percentile(yaw, 95)), yaw_deg_max=float(yaw.max()),
                       within_3mm_1deg=float(np.mean((xy <= 0.003) & (yaw <= 1.0))))
        out["per_distance"].append(row)
    if blocks:
        dx = np.array([b["dx_m"] for b in blocks])
        dy = np.array([b["dy_m"] for b in blocks])
        yaw = np.array([b["yaw_rad"] for b in blocks])
        out["sensor_noise"] = {"sigma_x_m": float(np.sqrt(np.mean(dx**2))), "sigma_y_m": float(np.sqrt(np.mean(dy**2))),
                               "sigma_yaw_rad": float(np.sqrt(np.mean(yaw**2)))}
        out["bias_mm"] = [float(dx.mean() * 1000), float(dy.mean() * 1000)]
    return out


def predictions(result: dict[str, Any], sigma: dict[str, float], samples: int, workers: int, seed: int) -> list[dict[str, Any]]:
    from stackcause.client import Client
    from stackcause.coordinator.embedded import EmbeddedFarm
    from stackcause.equilibrium import static_margin
    from stackcause.tower import parse_tower

    s_xy = max(sigma["sigma_x_m"], sigma["sigma_y_m"])
    rows = []
    with EmbeddedFarm(workers=workers, backend="mujoco") as farm, Client(farm.endpoint) as client:
        for v in result["views"]:
            if v["outcome"] != "ok":
                continue
            truth = parse_tower(result["towers"][v["tower"]])
            margin = static_margin(truth)
            p = []
            for tower in (v["perceived"], result["towers"][v["tower"]]):
                a = client.stability(tower, samples=samples, seed=seed, sensor_sigma_m=s_xy,
                                     sensor_sigma_yaw_rad=sigma["sigma_yaw_rad"])
                p.append(a["p_stable"])
            rows.append({"view": result["views"].index(v), "distance_m": v["distance_m"], "margin_m": margin,
                         "margin_sigmas": margin / s_xy, "p_image": p[0], "p_truth": p[1]})
    return rows


def figures(result: dict[str, Any], summary: dict[str, Any], rows: list[dict[str, Any]] | None, out: Path,
            title: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    blocks = result["blocks"]
    distances = [r["distance_m"] for r in summary["per_distance"]]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    xy = [[math.hypot(x["dx_m"], x["dy_m"]) * 1000 for x in blocks if x["distance_m"] == d] for d in distances]
    yaw = [[abs(math.degrees(x["yaw_rad"])) for x in blocks if x["distance_m"] == d] for d in distances]
    a.boxplot(xy, tick_labels=[f"{d:g} m" for d in distances], whis=(5, 95))
    a.axhline(3.0, color="red", linestyle="--", linewidth=1, label="goal 3 mm")
    a.set_ylabel("horizontal position error per block (mm)")
    a.set_xlabel("camera distance")
    a.legend(fontsize=8)
    b.boxplot(yaw, tick_labels=[f"{d:g} m" for d in distances], whis=(5, 95))
    b.axhline(1.0, color="red", linestyle="--", linewidth=1, label="goal 1 degree")
    b.set_ylabel("|yaw error| per block (degrees)")
    b.set_xlabel("camera distance")
    b.legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    files = [str(out / "errors.png")]
    fig.savefig(files[0], dpi=110)
    plt.close(fig)
    if rows:
        fig, ax = plt.subplots(figsize=(6, 4))
        m = np.array([r["margin_sigmas"] for r in rows])
        dp = np.array([r["p_image"] - r["p_truth"] for r in rows])
        ax.scatter(m, dp, s=12)
        ax.axvline(3, color="red", linestyle="--", linewidth=1, label="3 sigma")
        ax.axvline(-3, color="red", linestyle="--", linewidth=1)
        ax.set_xlabel("true static margin / sensor sigma")
        ax.set_ylabel("P(stands | image) - P(stands | true tower)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        files.append(str(out / "predictions.png"))
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)
    return files


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.perception", description=__doc__.split("\n\n")[0])
    p.add_argument("--camera", type=Path, default=ROOT / "examples/perception/camera.json")
    p.add_argument("--catalog", type=Path, default=ROOT / "examples/perception/catalog.json")
    p.add_argument("--min-blocks", type=int, default=2)
    p.add_argument("--max-blocks", type=int, default=8)
    p.add_argument("--towers-per-size", type=int, default=1)
    p.add_argument("--distances", type=float, nargs="+", default=[0.5, 0.75, 1.0])
    p.add_argument("--views", type=int, default=2, help="camera poses per tower and distance (random azimuth)")
    p.add_argument("--elevation", type=float, nargs=2, default=[25.0, 60.0], metavar=("LO", "HI"))
    p.add_argument("--supersample", type=int, default=2)
    p.add_argument("--blur", type=float, default=0.5, help="Gaussian blur, pixels (default 0.5)")
    p.add_argument("--noise", type=float, default=2.0, help="pixel noise, grey levels (default 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--predict", action="store_true", help="compare predictions from the image and from the truth")
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("out/perception"))
    p.add_argument("--write-camera", type=Path, default=None, metavar="FILE",
                   help="write the camera file with the measured sensor_noise")
    p.add_argument("--verbose", action="store_true")
    args = p.parse_args(argv)
    result = run(args)
    summary = summarise(result, args.distances)
    rows = None
    if args.predict and "sensor_noise" in summary:
        rows = predictions(result, summary["sensor_noise"], args.samples, args.workers, args.seed)
        s = max(summary["sensor_noise"]["sigma_x_m"], summary["sensor_noise"]["sigma_y_m"])
        clear = [r for r in rows if r["margin_m"] > 3 * s]
        summary["predictions"] = {
            "views": len(rows), "margin_over_3_sigma": len(clear),
            "equal_there": sum(r["p_image"] == r["p_truth"] for r in clear),
            "same_decision_there": sum((r["p_image"] > 0.5) == (r["p_truth"] > 0.5) for r in clear),
            "max_abs_difference_there": max((abs(r["p_image"] - r["p_truth"]) for r in clear), default=0.0),
            "same_decision_all": sum((r["p_image"] > 0.5) == (r["p_truth"] > 0.5) for r in rows),
            "samples": args.samples}
    command = "python -m bench.perception " + " ".join(argv if argv is not None else sys.argv[1:])
    summary["command"] = command
    title = f"{args.camera.name}: {load_camera(args.camera).intrinsics.width_px} px wide, seed {args.seed}"
    summary["figures"] = figures(result, summary, rows, args.out, title)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "perception.json").write_text(json.dumps({"summary": summary, "views": result["views"],
                                                          "blocks": result["blocks"], "predictions": rows}, indent=1))
    if args.write_camera is not None and "sensor_noise" in summary:
        data = json.loads(args.camera.read_text())
        data["sensor_noise"] = {**{k: round(v, 6) for k, v in summary["sensor_noise"].items()}, "source": command}
        args.write_camera.write_text(json.dumps(data, indent=1) + "\n")
        SensorNoise(**{k: v for k, v in data["sensor_noise"].items()})  # well-formed
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

