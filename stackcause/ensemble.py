"""Engine ensembles: the same stability query, the same samples, on several backends, and where they disagree.

A stability query's samples are a function of its seed (the counter-based streams), not of the backend, so
the same request sent to each backend simulates the very same true states (and physical parameters) on
each. :func:`compare` lines the answers up sample by sample (the answers list the samples that fell,
``report_outcomes``): each backend's estimate, and per pair the samples only one of them called fallen,
with the exact sign test of that split (McNemar's test: are the engines' probabilities different?).
:meth:`stackcause.client.Client.stability_ensemble` asks the farm for it; every outcome is simulated
(``physics_only``), since a certified outcome is the oracle's, the same for every engine.
"""

from __future__ import annotations

from itertools import combinations
from typing import Any, Mapping

from .stats import sign_test_p

SHOWN_SAMPLES = 20  # disagreeing sample indices listed per pair (the counts cover all of them)


def compare(answers: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Per-backend estimates and pairwise disagreement of stability answers of one request (same seed)."""
    if len(answers) < 2:
        raise ValueError("an ensemble needs at least two backends")
    samples = {a["samples"] for a in answers.values()}
    seeds = {a["seed"] for a in answers.values()}
    if len(samples) != 1 or len(seeds) != 1:
        raise ValueError("the answers are not of the same samples (different seeds or sample counts)")
    for name, a in answers.items():
        if "fell_samples" not in a:
            raise ValueError(f"the answer of {name!r} does not list its outcomes (ask with report_outcomes)")
    n = samples.pop()
    fell = {name: set(a["fell_samples"]) for name, a in answers.items()}
    pairs = []
    for a, b in combinations(answers, 2):
        only_a, only_b = sorted(fell[a] - fell[b]), sorted(fell[b] - fell[a])
        pairs.append({
            "backends": [a, b],
            "agree": n - len(only_a) - len(only_b),
            "only_first_fell": len(only_a),
            "only_second_fell": len(only_b),
            "p_value": sign_test_p(len(only_a), len(only_b)),
            "samples_only_first_fell": only_a[:SHOWN_SAMPLES],
            "samples_only_second_fell": only_b[:SHOWN_SAMPLES],
        })
    blocks = []
    first = next(iter(answers.values()))
    for i, block in enumerate(first.get("blocks", [])):
        per = {name: a["blocks"][i]["p_fell"] for name, a in answers.items()}
        blocks.append({"name": block["name"], "p_fell": per, "spread": max(per.values()) - min(per.values())})
    p = {name: a["p_stable"] for name, a in answers.items()}
    return {
        "query": "stability-ensemble",
        "samples": n,
        "seed": seeds.pop(),
        "backends": {name: {"p_stable": a["p_stable"], "ci": a["ci"], "stood": a["stood"]} for name, a in answers.items()},
        "p_stable_spread": max(p.values()) - min(p.values()),
        "disagreement": pairs,
        "disagreeing_samples": len(set.union(*fell.values()) - set.intersection(*fell.values())),
        "blocks": blocks,
    }
