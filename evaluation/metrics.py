"""Metrics of the evaluation's records (pure): accuracy, Brier, calibration, Wilson intervals, paired sign tests."""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from stackcause import stats
from stackcause.stats import sign_test_p

from .model import CALIBRATION_BINS

def brier_score(p: Sequence[float], stood: Sequence[bool]) -> float:
    p_arr, y = np.asarray(p, dtype=float), np.asarray(stood, dtype=float)
    return float(np.mean((p_arr - y) ** 2)) if len(p_arr) else float("nan")


def accuracy(p: Sequence[float], stood: Sequence[bool]) -> float:
    """Share of steps where "stands iff P >= 0.5" matched what happened."""
    p_arr, y = np.asarray(p, dtype=float), np.asarray(stood, dtype=bool)
    return float(np.mean((p_arr >= 0.5) == y)) if len(p_arr) else float("nan")


def calibration(p: Sequence[float], stood: Sequence[bool], bins: int = CALIBRATION_BINS) -> list[dict[str, Any]]:
    """Equal-width bins of P over [0, 1] (the last one closed): count, mean P, observed frequency of standing."""
    p_arr, y = np.asarray(p, dtype=float), np.asarray(stood, dtype=float)
    which = np.minimum((p_arr * bins).astype(int), bins - 1)
    out = []
    for b in range(bins):
        sel = which == b
        n = int(sel.sum())
        out.append({
            "lo": b / bins, "hi": (b + 1) / bins, "count": n,
            "mean_p": float(p_arr[sel].mean()) if n else None,
            "stood_rate": float(y[sel].mean()) if n else None,
        })
    return out


def metrics(episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Metrics of one strategy's episode records (see :func:`run_episode`)."""
    steps = [s for ep in episodes for s in ep["steps"]]
    p = [s["p_stable"] for s in steps]
    y = [s["stood"] for s in steps]
    rollouts = [s["rollouts"] for s in steps]
    times = [s["decision_s"] for s in steps]
    completed = sum(bool(ep["completed"]) for ep in episodes)
    right = sum((pi >= 0.5) == bool(yi) for pi, yi in zip(p, y))
    return {
        "episodes": len(episodes),
        "placements": len(steps),
        "task_success": float(np.mean([ep["completed"] for ep in episodes])) if episodes else float("nan"),
        "task_success_ci": list(stats.wilson_interval(completed, len(episodes))),
        "placement_success": float(np.mean(y)) if y else float("nan"),
        "placement_success_ci": list(stats.wilson_interval(int(sum(map(bool, y))), len(y))),
        "accuracy": accuracy(p, y),
        "accuracy_ci": list(stats.wilson_interval(right, len(y))),
        "brier": brier_score(p, y),
        "mean_p": float(np.mean(p)) if p else float("nan"),
        "calibration": calibration(p, y),
        "rollouts": int(sum(rollouts)),
        "rollouts_per_decision": float(np.mean(rollouts)) if rollouts else float("nan"),
        "seconds_per_decision": float(np.mean(times)) if times else float("nan"),
    }


def prediction_metrics(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stability prediction: the model's P(stands) and the static rule on the observation against the world."""
    p = [r["p_stable"] for r in records]
    y = [r["stood"] for r in records]
    rule = [1.0 if r["static_rule_stands"] else 0.0 for r in records]
    model_right = [(pi >= 0.5) == bool(yi) for pi, yi in zip(p, y)]
    rule_right = [(ri >= 0.5) == bool(yi) for ri, yi in zip(rule, y)]
    wins = sum(a and not b for a, b in zip(model_right, rule_right))
    losses = sum(b and not a for a, b in zip(model_right, rule_right))
    rollouts = [r["rollouts"] for r in records]
    return {
        "towers": len(records),
        "stood": int(sum(map(bool, y))),
        "accuracy": accuracy(p, y),
        "accuracy_ci": list(stats.wilson_interval(int(sum(model_right)), len(y))),
        "brier": brier_score(p, y),
        "mean_p": float(np.mean(p)) if p else float("nan"),
        "calibration": calibration(p, y),
        "static_rule_accuracy": accuracy(rule, y),
        "static_rule_accuracy_ci": list(stats.wilson_interval(int(sum(rule_right)), len(y))),
        "static_rule_brier": brier_score(rule, y),
        "model_vs_static_rule": {"only_model_right": wins, "only_rule_right": losses,
                                 "p_value": sign_test_p(wins, losses)},
        "rollouts_per_prediction": float(np.mean(rollouts)) if rollouts else float("nan"),
        "seconds_per_prediction": float(np.mean([r["decision_s"] for r in records])) if records else float("nan"),
        **baseline_metrics(records, model_right, rule),
    }


def baseline_metrics(records: Sequence[dict[str, Any]], model_right: Sequence[bool],
                     rule: Sequence[float]) -> dict[str, Any]:
    """The Bayes limit, the static rule on the model's belief and the calibrated static rule beside the model
    (records from :func:`stackcause.evaluation.plan.run_predictions` with ``predict_baselines``); the share of
    the static rule's gap to the Bayes limit that the model closes; engine ensembles' disagreement."""
    out: dict[str, Any] = {}
    y = [r["stood"] for r in records]
    if records and all("bayes_p" in r for r in records):
        pb = np.array([r["bayes_p"] for r in records], dtype=float)
        ok = np.isfinite(pb)
        p_model = np.array([r["p_stable"] for r in records])
        rule_acc, model_acc = accuracy(rule, y), accuracy(p_model, y)
        rule_brier, model_brier = brier_score(rule, y), brier_score(p_model, y)
        bayes_acc = float(np.mean(np.maximum(pb[ok], 1 - pb[ok])))
        bayes_brier = float(np.mean(pb[ok] * (1 - pb[ok])))
        out["bayes"] = {
            "expected_accuracy": bayes_acc, "expected_brier": bayes_brier,
            "accuracy": accuracy(pb[ok], np.array(y)[ok]), "brier": brier_score(pb[ok], np.array(y)[ok]),
            "towers": int(ok.sum()), "median_ess": float(np.median([r["bayes_ess"] for r in records])),
        }
        out["gap_closed"] = {
            "accuracy": (model_acc - rule_acc) / (bayes_acc - rule_acc) if bayes_acc != rule_acc else float("nan"),
            "brier": (rule_brier - model_brier) / (rule_brier - bayes_brier) if rule_brier != bayes_brier else float("nan"),
        }
        for name, key in (("static_belief", "static_belief_p"), ("calibrated_rule", "calibrated_rule_p")):
            p = [r[key] for r in records]
            right = [(pi >= 0.5) == bool(yi) for pi, yi in zip(p, y)]
            wins = sum(a and not b for a, b in zip(model_right, right))
            losses = sum(b and not a for a, b in zip(model_right, right))
            out[name] = {"accuracy": accuracy(p, y), "accuracy_ci": list(stats.wilson_interval(sum(right), len(y))),
                         "brier": brier_score(p, y),
                         "model_vs": {"only_model_right": wins, "only_other_right": losses,
                                      "p_value": sign_test_p(wins, losses)}}
        if "calibrated_rule" in records[0]:
            out["calibrated_rule"]["fit"] = records[0]["calibrated_rule"]
    if records and all("ensemble" in r for r in records):
        names = list(records[0]["ensemble"])
        out["ensemble"] = {
            "backends": {b: {"accuracy": accuracy([r["ensemble"][b] for r in records], y),
                             "brier": brier_score([r["ensemble"][b] for r in records], y)} for b in names},
            "towers_where_verdicts_differ": sum(len({r["ensemble"][b] >= 0.5 for b in names}) > 1 for r in records),
            "mean_abs_p_difference": float(np.mean([max(r["ensemble"].values()) - min(r["ensemble"].values())
                                                    for r in records])),
            "disagreeing_samples": int(sum(r["ensemble_disagreeing_samples"] for r in records)),
        }
    return out


def paired_comparison(a: Sequence[dict[str, Any]], b: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Task success of strategy a against b on the same episodes: episodes only a completed (wins), only b
    completed (losses), and the exact sign test's two-sided p-value of that split."""
    done_b = {ep["episode"]: bool(ep["completed"]) for ep in b}
    pairs = [(bool(ep["completed"]), done_b[ep["episode"]]) for ep in a if ep["episode"] in done_b]
    wins = sum(x and not y for x, y in pairs)
    losses = sum(y and not x for x, y in pairs)
    return {"episodes": len(pairs), "wins": wins, "losses": losses, "ties": len(pairs) - wins - losses,
            "p_value": sign_test_p(wins, losses)}


def choice_difference(a: Sequence[dict[str, Any]], b: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """How far two strategies' first placements of each episode lie apart (the same observation, the same
    belief): if the threshold-centroid and argmax never choose differently, the threshold cannot matter.
    Per episode the distance between the commanded (x, y) of step 0; the share of episodes over 1 and 5 mm;
    and where they differ by over 1 mm, the first placement's outcome of each."""
    first_b = {ep["episode"]: ep["steps"][0] for ep in b if ep["steps"]}
    d, outcomes = [], {"only_first_stood": 0, "only_second_stood": 0, "both_stood": 0, "neither": 0}
    for ep in a:
        if not ep["steps"] or ep["episode"] not in first_b:
            continue
        sa, sb = ep["steps"][0], first_b[ep["episode"]]
        dist = math.hypot(sa["commanded"]["x"] - sb["commanded"]["x"], sa["commanded"]["y"] - sb["commanded"]["y"])
        d.append(dist)
        if dist > 1e-3:
            key = ("both_stood" if sa["stood"] and sb["stood"] else "only_first_stood" if sa["stood"]
                   else "only_second_stood" if sb["stood"] else "neither")
            outcomes[key] += 1
    arr = np.array(d)
    return {"episodes": len(d), "median_mm": float(np.median(arr) * 1000) if len(d) else float("nan"),
            "max_mm": float(arr.max() * 1000) if len(d) else float("nan"),
            "share_over_1mm": float(np.mean(arr > 1e-3)) if len(d) else float("nan"),
            "share_over_5mm": float(np.mean(arr > 5e-3)) if len(d) else float("nan"), "where_over_1mm": outcomes}


def comparisons(records: dict[str, Sequence[dict[str, Any]]], reference: str = "centroid") -> dict[str, Any]:
    """The reference strategy (the paper's threshold-centroid) paired against every other strategy."""
    if reference not in records:
        return {}
    return {s: paired_comparison(records[reference], records[s]) for s in records if s != reference}
