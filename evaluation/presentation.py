"""The evaluation's presentation: text tables, report.md and its figures (matplotlib, Agg)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .model import CALIBRATION_BINS
from .plan import strip_answers

def format_results(results: dict[str, Any]) -> str:
    cfg = results["config"]
    lines = [
        f"evaluation: {cfg['episodes']} episodes, towers of {cfg['blocks'][0]}..{cfg['blocks'][1]} blocks + {cfg['place']} "
        f"to place (offsets +-{cfg['offset_m'] * 1000:g} mm"
        + (f", static margin {cfg['margin_m'][0] * 1000:g}-{cfg['margin_m'][1] * 1000:g} mm" if cfg.get("margin_m") else "")
        + f"); sensor {cfg['sensor_sigma_m'] * 1000:g} mm, actuation {cfg['actuation_sigma_m'] * 1000:g} mm; "
        f"model {cfg['model_backend']}, world {results['world_backend']}; grid {cfg['grid']}x{cfg['grid']}, cap "
        f"{cfg['samples_per_candidate']}, threshold {cfg['threshold']:g}, seed {cfg['seed']}",
        metrics_table(results["metrics"]),
        *([comparisons_table(results["comparisons"])] if results.get("comparisons") else []),
        *([prediction_line(results)] if results.get("prediction_metrics") else []),
        *(safe_region_lines(results["safe_region"])[2:3] if (results.get("safe_region") or {}).get("episodes") else []),
        f"{results['world_rollouts']} world rollouts; {results['elapsed_s']:.1f} s"
        + (f"; skipped episodes (initial tower fell in the world): {results['skipped_episodes']}" if results["skipped_episodes"] else ""),
    ]
    return "\n".join(lines)


def prediction_line(results: dict[str, Any]) -> str:
    m, cfg = results["prediction_metrics"], results["config"]
    lo, hi = m["accuracy_ci"]
    rlo, rhi = m["static_rule_accuracy_ci"]
    return (f"stability prediction on {m['towers']} towers (static margin {cfg['predict_margin_m'][0] * 1000:g}.."
            f"{cfg['predict_margin_m'][1] * 1000:g} mm, {m['stood']} stood in the world): model accuracy "
            f"{m['accuracy']:.2f} [{lo:.2f}, {hi:.2f}], Brier {m['brier']:.3f}; static rule on the observation "
            f"{m['static_rule_accuracy']:.2f} [{rlo:.2f}, {rhi:.2f}], Brier {m['static_rule_brier']:.3f}"
            + baselines_line(m))


def baselines_line(m: dict[str, Any]) -> str:
    """The Bayes limit, the other static predictors and the share of the rule's gap closed, as text."""
    out = ""
    if "bayes" in m:
        b, g = m["bayes"], m["gap_closed"]
        out += (f"; Bayes limit accuracy {b['expected_accuracy']:.3f}, Brier {b['expected_brier']:.3f}; "
                f"static rule on the model's belief {m['static_belief']['accuracy']:.2f} (Brier "
                f"{m['static_belief']['brier']:.3f}); calibrated static rule {m['calibrated_rule']['accuracy']:.2f} "
                f"(Brier {m['calibrated_rule']['brier']:.3f}); the model closes {g['accuracy']:.2f} of the rule's "
                f"accuracy gap to the Bayes limit and {g['brier']:.2f} of its Brier gap")
    if "ensemble" in m:
        e = m["ensemble"]
        out += ("; ensemble " + ", ".join(f"{k} {v['accuracy']:.2f} (Brier {v['brier']:.3f})" for k, v in e["backends"].items())
                + f", verdicts differ on {e['towers_where_verdicts_differ']} towers, {e['disagreeing_samples']} samples")
    return out


def prediction_table(m: dict[str, Any]) -> str:
    lo, hi = m["accuracy_ci"]
    rlo, rhi = m["static_rule_accuracy_ci"]
    vs = m["model_vs_static_rule"]
    return "\n".join([
        "| predictor | towers (stood) | accuracy [95% CI] | Brier | rollouts/prediction | s/prediction |",
        "|---|---|---|---|---|---|",
        f"| model P(stands \\| z0, do(NULL)) >= 0.5 | {m['towers']} ({m['stood']}) | {m['accuracy']:.2f} [{lo:.2f}, {hi:.2f}] | "
        f"{m['brier']:.3f} | {m['rollouts_per_prediction']:.0f} | {m['seconds_per_prediction']:.2f} |",
        f"| static rule on the observation | {m['towers']} ({m['stood']}) | {m['static_rule_accuracy']:.2f} "
        f"[{rlo:.2f}, {rhi:.2f}] | {m['static_rule_brier']:.3f} | 0 | 0 |",
        *baseline_rows(m),
        "",
        f"Paired: only the model right on {vs['only_model_right']} towers, only the static rule on "
        f"{vs['only_rule_right']} (exact sign test p = {vs['p_value']:.3g}).",
        *baseline_notes(m),
    ])


def baseline_rows(m: dict[str, Any]) -> list[str]:
    if "bayes" not in m:
        return []
    b, sb, cr = m["bayes"], m["static_belief"], m["calibrated_rule"]
    fit = cr.get("fit", {})
    return [
        f"| static rule on the model's belief (no simulator) | {m['towers']} | {sb['accuracy']:.2f} "
        f"[{sb['accuracy_ci'][0]:.2f}, {sb['accuracy_ci'][1]:.2f}] | {sb['brier']:.3f} | 0 | - |",
        f"| calibrated static rule (2 parameters, fitted on {fit.get('towers', '?')} other towers) | {m['towers']} | "
        f"{cr['accuracy']:.2f} [{cr['accuracy_ci'][0]:.2f}, {cr['accuracy_ci'][1]:.2f}] | {cr['brier']:.3f} | 0 | 0 |",
        f"| Bayes-optimal under the generator's prior (expected) | {b['towers']} | {b['expected_accuracy']:.3f} | "
        f"{b['expected_brier']:.3f} | - | - |",
        f"| Bayes-optimal, on these towers | {b['towers']} | {b['accuracy']:.2f} | {b['brier']:.3f} | - | - |",
    ]


def baseline_notes(m: dict[str, Any]) -> list[str]:
    out = []
    if "bayes" in m:
        g, sb, cr = m["gap_closed"], m["static_belief"]["model_vs"], m["calibrated_rule"]["model_vs"]
        out += ["",
                f"Gap closed: of the static rule's distance to the Bayes limit the model closes {g['accuracy']:.2f} in "
                f"accuracy and {g['brier']:.2f} in Brier score (1: at the limit; 0: no better than the rule; negative: "
                f"worse). Paired against the static rule on its own belief: only the model right on "
                f"{sb['only_model_right']}, only the belief's static rule on {sb['only_other_right']} (p = "
                f"{sb['p_value']:.3g}); against the calibrated rule {cr['only_model_right']} / {cr['only_other_right']} "
                f"(p = {cr['p_value']:.3g}). Importance sampling's median effective sample size per tower: "
                f"{m['bayes']['median_ess']:.0f}."]
    if "ensemble" in m:
        e = m["ensemble"]
        out += ["", "Engine ensemble (the same samples on each): " + "; ".join(
            f"{k} accuracy {v['accuracy']:.2f}, Brier {v['brier']:.3f}" for k, v in e["backends"].items())
            + f"; verdicts at 0.5 differ on {e['towers_where_verdicts_differ']} towers, the mean |P difference| is "
              f"{e['mean_abs_p_difference']:.3f}, {e['disagreeing_samples']} samples fell on one engine only."]
    return out


def metrics_table(m: dict[str, dict[str, Any]]) -> str:
    rows = ["| strategy | task success [95% CI] (episodes) | placement success [95% CI] (placements) | "
            "accuracy [95% CI] | Brier | mean P | rollouts/decision | s/decision |",
            "|---|---|---|---|---|---|---|---|"]

    def ci(v: dict[str, Any], key: str) -> str:
        lo, hi = v.get(key + "_ci", (float("nan"), float("nan")))
        return f"{v[key]:.2f} [{lo:.2f}, {hi:.2f}]"

    for s, v in m.items():
        rows.append(
            f"| {s} | {ci(v, 'task_success')} ({v['episodes']}) | {ci(v, 'placement_success')} ({v['placements']}) | "
            f"{ci(v, 'accuracy')} | {v['brier']:.3f} | {v['mean_p']:.2f} | {v['rollouts_per_decision']:.0f} | "
            f"{v['seconds_per_decision']:.2f} |"
        )
    return "\n".join(rows)


def comparisons_table(c: dict[str, dict[str, Any]], reference: str = "centroid") -> str:
    rows = [f"| {reference} against | episodes | only {reference} completed | only the other completed | "
            "both or neither | sign test p (two-sided) |", "|---|---|---|---|---|---|"]
    for s, v in c.items():
        rows.append(f"| {s} | {v['episodes']} | {v['wins']} | {v['losses']} | {v['ties']} | {v['p_value']:.3g} |")
    return "\n".join(rows)


# --- the report ------------------------------------------------------------------------


def _calibration_plot(plt: Any, curves: dict[str, list[dict[str, Any]]], xlabel: str, title: str, path: Path) -> None:
    """Observed frequency of standing against the bin-mean prediction, one curve per name, counts annotated."""
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot([0, 1], [0, 1], color="grey", linestyle="--", linewidth=1, label="perfect calibration")
    for name, calibration in curves.items():
        bins = [b for b in calibration if b["count"]]
        ax.plot([b["mean_p"] for b in bins], [b["stood_rate"] for b in bins], marker="o", label=name)
        for b in bins:
            ax.annotate(str(b["count"]), (b["mean_p"], b["stood_rate"]), fontsize=6, xytext=(3, -8),
                        textcoords="offset points")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(f"{xlabel} (bin mean)")
    ax.set_ylabel("observed frequency of standing")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(results: dict[str, Any], out: str | Path, sweep: Sequence[dict[str, Any]] = (),
                 sweep_axis: str = "actuation_sigma_m", examples: int = 2, title: str | None = None,
                 command: str | None = None, prediction_sweep: Sequence[dict[str, Any]] = ()) -> Path:
    """report.md with the metrics table, calibration plot, success-versus-noise plot and example heatmaps.

    ``prediction_sweep``: ``{"sensor_sigma_m", "metrics"}`` of the stability prediction at other sensor sigmas.
    """
    from stackcause.pictures import _pyplot, placement_picture
    from stackcause.tower import parse_tower as _parse

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob("example-*.png"):  # an earlier report's examples, which this one may not have
        stale.unlink()
    (out / "results.json").write_text(json.dumps({"results": strip_answers(results),
                                                  "sweep": [strip_answers(r) for r in sweep],
                                                  "prediction_sweep": list(prediction_sweep)}, indent=1))
    plt = _pyplot()
    cfg = results["config"]
    strategies = list(results["metrics"])

    _calibration_plot(plt, {s: results["metrics"][s]["calibration"] for s in strategies}, "predicted P(stands)",
                      f"calibration, {CALIBRATION_BINS} bins (numbers: placements)", out / "calibration.png")

    pm = results.get("prediction_metrics")
    if pm:
        _calibration_plot(plt, {"model": pm["calibration"]}, "predicted P(tower stands)",
                          f"stability prediction, {CALIBRATION_BINS} bins (numbers: towers)",
                          out / "prediction_calibration.png")
        fig, ax = plt.subplots(figsize=(6, 4))
        preds = results["predictions"]
        xs = np.array([r["static_margin_m"] * 1000 for r in preds])
        ax.scatter(xs, [r["p_stable"] for r in preds], c=["tab:green" if r["stood"] else "tab:red" for r in preds],
                   s=14)
        ax.axvline(0.0, color="grey", linewidth=0.8)
        ax.axhline(0.5, color="grey", linewidth=0.8, linestyle=":")
        ax.set_xlabel("true static margin (mm; below 0 the combined COM is past an edge)")
        ax.set_ylabel("model P(stands)")
        ax.set_title("stability prediction per tower (green: stood in the world, red: fell)", fontsize=10)
        fig.tight_layout()
        fig.savefig(out / "prediction_vs_margin.png", dpi=110)
        plt.close(fig)

    sweep_rows = []
    if sweep:
        fig, ax = plt.subplots(figsize=(6, 4.5))
        xs = [r["config"][sweep_axis] * 1000 for r in sweep]
        for k, s in enumerate(strategies):
            ys = np.array([r["metrics"][s]["task_success"] for r in sweep])
            cis = np.array([r["metrics"][s].get("task_success_ci", (y, y)) for r, y in zip(sweep, ys)])
            dx = (k - (len(strategies) - 1) / 2) * 0.06 * (max(xs) - min(xs) or 1) / max(len(xs), 1)
            yerr = np.clip([ys - cis[:, 0], cis[:, 1] - ys], 0.0, None)  # Wilson ends can round past p
            ax.errorbar(np.array(xs) + dx, ys, yerr=yerr, marker="o", capsize=2,
                        linewidth=1, label=s)
        ax.set_xlabel(f"{sweep_axis.replace('_sigma_m', '')} sigma (mm)")
        ax.set_ylabel("task success (towers completed)")
        ax.set_ylim(-0.02, 1.02)
        counts = sorted({r["metrics"][strategies[0]]["episodes"] for r in sweep})
        ax.set_title(f"success versus noise ({'/'.join(map(str, counts))} episodes per point, 95% Wilson)",
                     fontsize=10)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "success_vs_noise.png", dpi=110)
        plt.close(fig)
        for r in sweep:
            sweep_rows.append((r["config"][sweep_axis], r["metrics"]))

    pictures = []
    for s in [x for x in ("centroid", "argmax") if x in strategies][:1]:
        for ep in results["records"][s]:
            for st in ep["steps"]:
                if "answer" not in st or len(pictures) >= 2 * examples:
                    continue
                name = f"example-e{ep['episode']}-s{st['step']}-{s}.png"
                tower = _parse(st["observed"])
                placement_picture(tower, st["answer"], out / name,
                                  title=f"episode {ep['episode']} step {st['step']} ({s}): world {st['outcome']}")
                pictures.append((ep["episode"], st, name))

    md = [f"# {title or 'stackcause evaluation'}", ""]
    if command:
        md += ["Generated by", "", "```sh", command, "```", ""]
    md += [
        f"- episodes: {cfg['episodes']}, initial towers of {cfg['blocks'][0]}..{cfg['blocks'][1]} blocks "
        f"(5 cm footprint, heights 4.5-5.5 cm, x/y offsets up to {cfg['offset_m'] * 1000:g} mm per level, yaw up to "
        f"{cfg['yaw_offset_rad']:g} rad"
        + (f"; offsets scaled so the static margin is uniform in {cfg['margin_m'][0] * 1000:g}-"
           f"{cfg['margin_m'][1] * 1000:g} mm" if cfg.get("margin_m") else "")
        + f"), {cfg['place']} blocks to place per episode",
        f"- noise: sensor {cfg['sensor_sigma_m'] * 1000:g} mm, actuation {cfg['actuation_sigma_m'] * 1000:g} mm (x and y)",
        f"- model: {cfg['model_backend']} on the farm; world: {results['world_backend']} in-process "
        f"({results['world_rollouts']} world rollouts)",
        f"- placement query: {cfg['grid']}x{cfg['grid']} grid, cap {cfg['samples_per_candidate']} samples per candidate, "
        f"threshold {cfg['threshold']:g}; seed {cfg['seed']}; wall time {results['elapsed_s']:.0f} s",
        "- accuracy: predict *stands* iff P >= 0.5; Brier: mean (P - stood)^2; task success: towers completed; "
        "rollouts and seconds per decision are the model's (the COM baseline's search is in its seconds)",
        "",
        "## Metrics per strategy",
        "",
        metrics_table(results["metrics"]),
        "",
        "Intervals: 95% Wilson score intervals. Every strategy sees the same episodes, so the comparison below "
        "pairs them episode by episode (exact sign test on the episodes where exactly one of the two completed).",
        "",
    ]
    if results.get("comparisons"):
        md += ["## Paired comparison (task success)", "", comparisons_table(results["comparisons"]), ""]
    if results.get("centroid_vs_argmax"):
        c = results["centroid_vs_argmax"]
        w = c["where_over_1mm"]
        md += ["## Does the threshold matter? (centroid against argmax)", "",
               f"On the first placement of each of {c['episodes']} episodes (the same observation and belief for both) "
               f"the threshold-centroid's and argmax's commanded positions lie a median {c['median_mm']:.1f} mm apart "
               f"(at most {c['max_mm']:.1f} mm); {c['share_over_1mm']:.0%} of episodes over 1 mm, "
               f"{c['share_over_5mm']:.0%} over 5 mm. Where they differ by over 1 mm: only the centroid's placement "
               f"stood {w['only_first_stood']} times, only argmax's {w['only_second_stood']}, both {w['both_stood']}, "
               f"neither {w['neither']}.", ""]
    if results.get("safe_region") and results["safe_region"].get("episodes"):
        md += safe_region_lines(results["safe_region"])
    if pm:
        md += ["## Stability prediction", "",
               f"{pm['towers']} towers of {cfg['blocks'][0]}..{cfg['blocks'][1]} blocks drawn like the episodes' but with "
               f"the static margin uniform in {cfg['predict_margin_m'][0] * 1000:g}..{cfg['predict_margin_m'][1] * 1000:g} "
               f"mm (below zero they topple), observed with the same sensor noise; the model's P(stands | z0, do(NULL)) "
               f"from {cfg['predict_samples']} rollouts against one world rollout of the true tower. The static rule "
               "(stands iff the observed tower's static margin is positive) is what a user without the model would do.",
               "", prediction_table(pm), "",
               "![prediction calibration](prediction_calibration.png) ![prediction versus margin](prediction_vs_margin.png)",
               ""]
        if prediction_sweep:
            rows = sorted([{"sensor_sigma_m": cfg["sensor_sigma_m"], "metrics": pm}, *prediction_sweep],
                          key=lambda r: r["sensor_sigma_m"])
            md += ["The same towers observed with other sensor noise (same model, same world); Bayes: the expected "
                   "accuracy and Brier of the Bayes-optimal predictor under the generator's prior; gap closed: the share "
                   "of the static rule's distance to the Bayes limit the model closes (accuracy / Brier):", "",
                   "| sensor sigma (mm) | model accuracy [95% CI] | model Brier | static rule accuracy [95% CI] | "
                   "static rule Brier | rule on the belief acc. / Brier | calibrated rule acc. / Brier | Bayes acc. / Brier "
                   "| gap closed |", "|---|---|---|---|---|---|---|---|---|"]
            for r in rows:
                m = r["metrics"]
                extra = "| - | - | - | - |"
                if "bayes" in m:
                    extra = (f"| {m['static_belief']['accuracy']:.2f} / {m['static_belief']['brier']:.3f} | "
                             f"{m['calibrated_rule']['accuracy']:.2f} / {m['calibrated_rule']['brier']:.3f} | "
                             f"{m['bayes']['expected_accuracy']:.3f} / {m['bayes']['expected_brier']:.3f} | "
                             f"{m['gap_closed']['accuracy']:.2f} / {m['gap_closed']['brier']:.2f} |")
                md.append(f"| {r['sensor_sigma_m'] * 1000:g} | {m['accuracy']:.2f} [{m['accuracy_ci'][0]:.2f}, "
                          f"{m['accuracy_ci'][1]:.2f}] | {m['brier']:.3f} | {m['static_rule_accuracy']:.2f} "
                          f"[{m['static_rule_accuracy_ci'][0]:.2f}, {m['static_rule_accuracy_ci'][1]:.2f}] | "
                          f"{m['static_rule_brier']:.3f} " + extra)
            md.append("")
    if results["skipped_episodes"]:
        md += [f"Skipped (the drawn initial tower fell in the world): {results['skipped_episodes']}", ""]
    md += ["## Calibration", "", "![calibration](calibration.png)", ""]
    if sweep_rows:
        md += ["## Success versus noise", "", "![success versus noise](success_vs_noise.png)", "",
               "Task success on episodes 0..N-1 of the same seed (N per point in the second column; a point at the "
               "main run's sigma is the main run), 95% Wilson interval in brackets.", "",
               "| " + sweep_axis + " (mm) | episodes | " + " | ".join(strategies) + " |",
               "|---|---|" + "---|" * len(strategies)]
        for x, m in sweep_rows:
            md.append(f"| {x * 1000:g} | {m[strategies[0]]['episodes']} | " + " | ".join(
                f"{m[s]['task_success']:.2f} [{m[s]['task_success_ci'][0]:.2f}, {m[s]['task_success_ci'][1]:.2f}]"
                for s in strategies) + " |")
        md.append("")
    if pictures:
        md += ["## Example episodes", ""]
        for e, st, name in pictures:
            md += [f"Episode {e}, step {st['step']}: P(stands) = {st['p_stable']:.3f}, "
                   f"{st['rollouts']} rollouts, world: **{st['outcome']}**.", "", f"![{name}]({name})", ""]
    (out / "report.md").write_text("\n".join(md))
    return out / "report.md"


def safe_region_lines(sr: dict[str, Any]) -> list[str]:
    """The report's paragraph on the exact safe region of the first placements (evaluation/safe_region.py)."""
    r, c, a = sr["region"], sr["centroid"], sr["argmax"]
    return ["## The exact safe region of the first placement", "",
            f"Over {sr['episodes']} episodes, the true tower's exact safe region (static oracle, no noise) covers a "
            f"median {r['median_share']:.0%} of the top face; its centroid has a median static margin of "
            f"{r['median_centroid_margin_mm']:.1f} mm against {r['median_deepest_margin_mm']:.1f} mm at its deepest "
            f"point (centroid outside the region: {r['centroid_outside']}, within 2 mm of its edge: "
            f"{r['centroid_within_2mm_of_edge']}). Commanded first positions on the true tower: threshold-centroid "
            f"median margin {c['median_margin_mm']:.1f} mm (outside {c['outside']}, within 2 mm {c['within_2mm_of_edge']}), "
            f"argmax {a['median_margin_mm']:.1f} mm (outside {a['outside']}, within 2 mm {a['within_2mm_of_edge']}); "
            f"argmax deeper in {sr['argmax_deeper_than_centroid']}, shallower in {sr['argmax_shallower_than_centroid']}. "
            f"First placements that stood: centroid {c['first_placement_stood']}, argmax {a['first_placement_stood']}.",
            ""]
