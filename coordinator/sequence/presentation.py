"""The sequence query's answer (a plain dict) and its text for a terminal."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from stackcause import stats

if TYPE_CHECKING:
    from .plan import Node, SequencePlan

MAX_ALTERNATIVES = 8
RECEDING_HORIZON = ("execute the first step only, observe the tower, and ask again with the blocks left "
                    "(the plan is re-made after every observation)")


def _yaw(q: np.ndarray) -> float:
    return float(2.0 * math.atan2(q[2], q[3]))


def _step_dict(plan: "SequencePlan", node: "Node", n: int) -> dict[str, Any]:
    req = plan.request
    parent = node.parent
    assert parent is not None and node.candidate is not None
    b = node.key[-1][0]
    pose = node.nominal[-1]
    before, after = plan.alive(parent, n), plan.alive(node, n)
    p_step = after / before if before else 0.0
    step_ci = list(stats.wilson_interval(after, before)) if before else [0.0, 1.0]
    support = (req.tower.blocks[parent.support].name if parent.depth == 0
               else req.blocks[parent.key[-1][0]].name)
    alternatives = []
    considered = sorted(plan.considered.get(parent.key, []),
                        key=lambda item: (-item[1], plan.rank_key(item[0], item[1])))
    for child, look in considered[:MAX_ALTERNATIVES]:
        c = child.candidate
        assert c is not None
        alternatives.append({
            "block": req.blocks[child.key[-1][0]].name, "u": c.u, "v": c.v, "yaw_rel": c.yaw_rel,
            "p_step": plan.p_step(child, look), "value": plan.value(child, look), "samples": look,
            "chosen": child is node,
        })
    return {
        "step": node.depth - 1,
        "block": req.blocks[b].name,
        "block_index": b,
        "support": support,
        "x": float(pose[0]), "y": float(pose[1]), "z": float(pose[2]), "yaw": _yaw(pose[3:7]),
        "orientation": [float(v) for v in pose[3:7]],
        "u": node.candidate.u, "v": node.candidate.v, "yaw_rel": node.candidate.yaw_rel,
        "p_step": p_step, "ci_step": step_ci,
        "p_so_far": after / n, "ci_so_far": list(stats.wilson_interval(after, n)),
        "samples": n,
        "clears_threshold": p_step >= req.step_threshold,
        "alternatives": alternatives,
        "candidates_considered": len(plan.considered.get(parent.key, [])),
        "ruled_out": sorted(req.blocks[k].name for k in plan.ruled_out.get(parent.key, ())),
    }


STOP_REASONS = {
    "cancelled": "the query was cancelled",
    "time_limit": "the query's time limit ran out",
    "stopped": "the search was stopped",
}


def _partial_marks(plan: "SequencePlan") -> dict[str, Any]:
    """What a search stopped early (cancel, time limit, in-process stop) says about itself: ``partial``, why, and
    how much of its budget it used."""
    req = plan.request
    reason = plan.stop_reason or "stopped"
    done = len(plan.passes_done)
    return {
        "partial": True,
        "stop_reason": reason,
        "budget_used": plan.simulated / req.budget,
        "partial_reason": (f"{STOP_REASONS.get(reason, reason)} after {plan.simulated} of {req.budget} rollouts "
                           f"({done} of {len(plan.passes)} search passes finished): this is the best plan found so "
                           "far" + ("" if done else ", from a search that had not finished its first pass")),
    }


def sequence_answer(plan: "SequencePlan", stopped: bool = False) -> dict[str, Any]:
    req = plan.request
    if plan.best is not None:
        node, n = plan.best, plan.passes_done[-1]["samples"]
        complete_search = True
    else:
        node, n = plan.best_partial, plan._partial_look
        complete_search = False
    chain = plan._chain(node)
    steps = [_step_dict(plan, s, n) for s in chain]
    out: dict[str, Any] = {
        "query": "sequence",
        "objective": req.objective,
        "order": req.order,
        "horizon": req.horizon,
        "steps_planned": len(steps),
        "target_height": req.target_height,
        "step_threshold": req.step_threshold,
        "plan": steps,
        "execute": steps[0] if steps else None,
        "receding_horizon": RECEDING_HORIZON,
        "seed": req.seed,
        "sensor_noise": req.sensor_noise.to_dict(),
        "actuation_noise": req.actuation_noise.to_dict(),
        "blocks": [{"name": b.name, "size": list(b.size_m), "mass": b.mass_kg, "friction": b.friction}
                   for b in req.blocks],
    }
    if node is not None and n:
        alive = plan.alive(node, n)
        out["p_complete"] = alive / n
        out["ci"] = list(stats.wilson_interval(alive, n))
        out["value"] = plan.value(node, n)
        assert node.top is not None or node.parent is None
        tops = node.top[:n] if node.top is not None else np.zeros(n)
        out["expected_height"] = float(np.where(node.stood[:n] == 1, np.nan_to_num(tops), 0.0).mean())
        if req.objective == "target":
            out["p_target"] = out["value"]
        out["samples"] = n
    whole = node is not None and node.depth >= req.steps or (node is not None and plan.terminal(node))
    out["complete"] = bool(complete_search and whole and not (node is not None and node.dead_end))
    if node is not None and node.dead_end:
        out["reason"] = (f"no order of the blocks fits: after {node.depth} steps no block left fits the top face; "
                         "the plan places what it can")
    elif not complete_search:
        out["reason"] = (f"the budget ({req.budget} rollouts) ended before a whole plan was searched; the plan covers "
                         f"the first {len(steps)} step(s), judged on {n} samples")
    low = [s["step"] for s in steps if not s["clears_threshold"]]
    if low:
        out["note"] = (f"step(s) {', '.join(str(k) for k in low)} are under the per-step threshold "
                       f"{req.step_threshold:g}: no candidate of theirs cleared it")
    out["partial"] = False
    if stopped:
        out.update(_partial_marks(plan))
    out["rollouts"] = plan.simulated
    out["rollouts_simulated"] = plan.simulated - plan.certified
    out["search"] = {
        "budget": req.budget,
        "rollouts_search": plan.simulated,
        "certified": plan.certified,
        "budget_exhausted": plan.exhausted,
        "stopped": stopped,
        "passes": plan.passes_done,
        "passes_planned": [{"beam": w, "samples": s} for w, s in plan.passes],
        "nodes": len(plan.nodes) - 1,
        "grid": req.grid,
        "yaws": list(req.yaws),
        "beam": req.beam,
        "samples": req.samples,
        "incumbent": _incumbent_dict(plan),
    }
    return out


def _incumbent_dict(plan: "SequencePlan") -> dict[str, Any] | None:
    """The last finished pass's comparison of the search's best plan with the incumbent (the greedy-like plan):
    whether the answer departed from the incumbent, on what paired evidence."""
    d = plan.departure
    if d is None:
        return None
    inc = plan.incumbent
    return {**d, "first_step": ({"block": plan.request.blocks[inc.key[0][0]].name, "u": plan._chain(inc)[0].candidate.u,
                                 "v": plan._chain(inc)[0].candidate.v} if inc is not None and inc.key else None),
            "rule": "the search's plan is answered only if it beats the incumbent (the greedy's centroid choice, "
                    "step by step) on the same samples: wins > losses, exact sign test p < 0.05"}


def format_sequence(answer: dict[str, Any]) -> str:
    """The answer as a few lines for a terminal."""
    head = answer.get("tower", "sequence")
    lines = []
    obj = answer["objective"]
    what = {"complete": "P(every step stands)", "height": "E[height] (m)", "target": "P(reach the target)"}[obj]
    lines.append(f"{head}: {answer['steps_planned']} step(s), order {answer['order']}, objective {obj}"
                 + (f" (target {answer['target_height']:.3f} m)" if obj == "target" else ""))
    if "p_complete" in answer:
        lo, hi = answer["ci"]
        lines.append(f"  P(whole sequence stands) = {answer['p_complete']:.3f}  95% CI [{lo:.3f}, {hi:.3f}]  "
                     f"({answer['samples']} samples); {what} = {answer['value']:.3f}; "
                     f"E[height] = {answer['expected_height'] * 100:.1f} cm")
    for s in answer["plan"]:
        lines.append(f"  {'EXECUTE ' if s['step'] == 0 else '        '}step {s['step'] + 1}: {s['block']!r} on "
                     f"{s['support']!r} at x = {s['x'] * 100:+.2f} cm, y = {s['y'] * 100:+.2f} cm, "
                     f"yaw = {s['yaw']:+.3f} rad, z = {s['z'] * 100:.2f} cm; P(step) = {s['p_step']:.3f}, "
                     f"P(so far) = {s['p_so_far']:.3f} ({s['candidates_considered']} alternatives considered"
                     + (f"; {', '.join(s['ruled_out'])} ruled out: the rest could not be stacked after it"
                        if s.get("ruled_out") else "") + ")")
    if answer.get("partial"):
        lines.append(f"  PARTIAL: {answer['partial_reason']}")
    if answer.get("reason"):
        lines.append(f"  {answer['reason']}")
    if answer.get("note"):
        lines.append(f"  note: {answer['note']}")
    srch = answer["search"]
    lines.append(f"  search: {len(srch['passes'])}/{len(srch['passes_planned'])} passes, "
                 f"{srch['rollouts_search']} of {srch['budget']} rollouts"
                 + (f" ({srch['certified']} certified)" if srch.get("certified") else "")
                 + (" (budget exhausted)" if srch["budget_exhausted"] else "")
                 + f", {answer.get('rollouts_simulated', 0)} simulated with the evidence, "
                 f"{answer.get('backend', '?')}, seed {answer['seed']}, {answer.get('elapsed_s', 0):.2f} s")
    inc = srch.get("incumbent")
    if inc and inc.get("incumbent"):
        lines.append(f"  {'departed from' if inc['departed'] else 'kept'} the incumbent (the greedy's centroid plan): "
                     f"{inc['wins']} samples better, {inc['losses']} worse, sign test p = {inc['p']:.3g}")
    lines.append(f"  receding horizon: {answer['receding_horizon']}")
    return "\n".join(lines)
