"""Where the threshold-centroid and argmax part: the exact safe region of a first placement (pure).

For the true tower of an episode's first step and the block to place, the *exact safe region* is the set of
positions (u, v) on the support's top face, block aligned with the face, at which the tower with the block
added balances (:func:`.baselines.com_margins` > 0: the static oracle's closed form, no noise). On a column or
a tree every interface's condition is linear in (u, v) (the combined centre of mass of what it carries inside a
fixed contact region), so this region is an intersection of convex polygons: **convex**. With Gaussian sensor
and actuation noise the joint condition stays linear in (true positions, noise, u, v), so by Prekopa's theorem
P(stands | u, v) is log-concave and every threshold set (the cleared set) is convex too: the centroid of cleared
candidates lies inside the cleared region up to Monte Carlo noise and the grid. What the centroid gives up is
depth: in an asymmetric region (a wedge between a yawed support's edges) the centroid sits nearer an edge than
the deepest point. This module measures that, per episode:

- the region's share of the top face, the static margin at its centroid and at its deepest point (a fine grid);
- the static margin on the *true* tower at each strategy's commanded first position (the command, before the
  actuation noise): below zero means the command itself is outside the exact safe region.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from stackcause.tower import Block, Tower

from .baselines import com_margins, support_grid

RESOLUTION = 81
NEAR_EDGE_M = 0.002


def exact_region(tower: Tower, block: Block, resolution: int = RESOLUTION) -> dict[str, Any]:
    """The exact safe region on a ``resolution`` x ``resolution`` grid of the top face: share, centroid (u, v)
    and its margin, the deepest point and its margin (metres)."""
    g = support_grid(tower, block)
    hu, hv = g.half_extents
    uv = np.stack(np.meshgrid(np.linspace(-hu, hu, resolution), np.linspace(-hv, hv, resolution)), -1).reshape(-1, 2)
    m = com_margins(tower, block, uv)
    safe = m > 0
    if not safe.any():
        return {"share": 0.0, "centroid_uv": None, "centroid_margin_m": None, "deepest_margin_m": float(m.max())}
    c = uv[safe].mean(axis=0)
    return {"share": float(safe.mean()), "centroid_uv": [float(v) for v in c],
            "centroid_margin_m": float(com_margins(tower, block, c[None])[0]),
            "deepest_uv": [float(v) for v in uv[int(np.argmax(m))]], "deepest_margin_m": float(m.max())}


def commanded_margin(tower: Tower, block: Block, xy: Sequence[float]) -> float:
    """The static margin on ``tower`` with the block at the commanded world (x, y), aligned with the face."""
    g = support_grid(tower, block)
    return float(com_margins(tower, block, g.to_local(np.asarray(xy, dtype=float))[None])[0])


def safe_region_measure(first: dict[int, tuple[Tower, Block]], records: dict[str, Sequence[dict[str, Any]]],
                        strategies: Sequence[str] = ("centroid", "argmax")) -> dict[str, Any]:
    """Per episode (``first``: episode -> (true tower at step 0, block)) the exact region and each strategy's
    commanded margin; summaries: how often a command is outside the region or within NEAR_EDGE_M of its edge,
    the median margins, and the paired first-placement outcomes of the first two strategies."""
    rows = []
    by = {s: {ep["episode"]: ep["steps"][0] for ep in records.get(s, []) if ep["steps"]} for s in strategies}
    for e, (tower, block) in sorted(first.items()):
        if not all(e in by[s] for s in strategies):
            continue
        region = exact_region(tower, block)
        row: dict[str, Any] = {"episode": e, **region}
        for s in strategies:
            step = by[s][e]
            row[s] = {"margin_m": commanded_margin(tower, block, (step["commanded"]["x"], step["commanded"]["y"])),
                      "p_stable": step["p_stable"], "stood": step["stood"]}
        rows.append(row)
    out: dict[str, Any] = {"episodes": len(rows), "rows": rows}
    if not rows:
        return out
    cm = np.array([r["centroid_margin_m"] if r["centroid_margin_m"] is not None else np.nan for r in rows])
    dm = np.array([r["deepest_margin_m"] for r in rows])
    out["region"] = {"median_share": float(np.median([r["share"] for r in rows])),
                     "median_centroid_margin_mm": float(np.nanmedian(cm) * 1000),
                     "median_deepest_margin_mm": float(np.median(dm) * 1000),
                     "centroid_outside": int(np.sum(cm <= 0)),
                     "centroid_within_2mm_of_edge": int(np.sum(cm < NEAR_EDGE_M))}
    for s in strategies:
        m = np.array([r[s]["margin_m"] for r in rows])
        out[s] = {"median_margin_mm": float(np.median(m) * 1000), "outside": int(np.sum(m <= 0)),
                  "within_2mm_of_edge": int(np.sum(m < NEAR_EDGE_M)),
                  "first_placement_stood": int(sum(r[s]["stood"] for r in rows)),
                  "mean_p_stable": float(np.mean([r[s]["p_stable"] for r in rows]))}
    a, b = strategies[:2]
    deeper = int(sum(r[b]["margin_m"] > r[a]["margin_m"] + 1e-4 for r in rows))
    shallower = int(sum(r[b]["margin_m"] < r[a]["margin_m"] - 1e-4 for r in rows))
    out[f"{b}_deeper_than_{a}"] = deeper
    out[f"{b}_shallower_than_{a}"] = shallower
    return out
