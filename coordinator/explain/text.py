"""Presentation of an explanation: labels, the summary sentence, the terminal table."""

from __future__ import annotations

from typing import Any

import numpy as np

from stackcause import stats

from .model import Model


def estimate(count: int | None, n: int) -> dict[str, Any]:
    if count is None or n == 0:
        return {"value": None, "ci": [0.0, 1.0], "samples": n}
    lo, hi = stats.wilson_interval(count, n)
    return {"value": count / n, "ci": [lo, hi], "samples": n}


def quantiles(x: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(x)), "p10": float(np.quantile(x, 0.1)), "p90": float(np.quantile(x, 0.9))}




def deviation_summary(dev: np.ndarray) -> dict[str, Any]:
    mag = np.linalg.norm(dev[:, :2], axis=1)
    return {
        "mean": [float(v) for v in dev.mean(axis=0)],
        "ci": [[float(v) for v in np.quantile(dev, 0.025, axis=0)], [float(v) for v in np.quantile(dev, 0.975, axis=0)]],
        "magnitude_m": {"mean": float(mag.mean()), "ci": [float(np.quantile(mag, 0.025)), float(np.quantile(mag, 0.975))]},
        "units": ["m", "m", "rad"],
    }


def label(var: str) -> str:
    return {"actuation": "actuation noise (release error)", "sensor": "sensor noise (misperception, total effect)",
            "action": "the commanded placement"}.get(var, f"the initial pose of block {var.split(':', 1)[-1]!r}")


def nominal(var: str) -> str:
    return {"actuation": "zero actuation noise", "sensor": "belief equals truth, action re-planned",
            "action": "centred on the perceived top face"}.get(var, "centred over its supports")


def distance_text(d: np.ndarray) -> str:
    parts = []
    if abs(d[0]) >= 5e-4:
        parts.append(f"{abs(d[0]) * 100:.1f} cm {'right' if d[0] > 0 else 'left'}")
    if abs(d[1]) >= 5e-4:
        parts.append(f"{abs(d[1]) * 100:.1f} cm {'forward (+y)' if d[1] > 0 else 'back (-y)'}")
    return (" and ".join(parts) or "0.0 cm") + " of the command"


def _direction(mean_dev: list[float]) -> str:
    d = np.array(mean_dev[:2])
    parts = []
    if abs(d[0]) >= 5e-4:
        parts.append(f"{abs(d[0]) * 100:.1f} cm {'right' if d[0] > 0 else 'left'}")
    if abs(d[1]) >= 5e-4:
        parts.append(f"{abs(d[1]) * 100:.1f} cm {'forward (+y)' if d[1] > 0 else 'back (-y)'}")
    return " and ".join(parts)


def cause_text(cause: dict[str, Any], model: Model) -> str:
    var = cause["variable"]
    v = cause["value"]
    # A direction only when the deviations agree on one: a mean offset well below the mean
    # magnitude means the samples scatter around the nominal (e.g. a shaky gripper).
    consistent = np.hypot(*v["mean"][:2]) >= 0.5 * v["magnitude_m"]["mean"]
    where = _direction(v["mean"]) if consistent else None
    size = f"{v['magnitude_m']['mean'] * 100:.1f} cm off"
    if var == "actuation":
        return f"the block was released {where or size} of the commanded pose" if where else \
            f"the block was released {size} the commanded pose (in no consistent direction)"
    if var == "sensor":
        name = model.ep.tower.blocks[model.support].name
        return (f"block {name!r} was misperceived: it really sat {where} of where it was seen" if where else
                f"block {name!r} was misperceived by {v['magnitude_m']['mean'] * 100:.1f} cm (in no consistent direction)")
    if var == "action":
        return f"the placement was commanded {where or size} of the top face's centre"
    name = var.split(":", 1)[1]
    return f"block {name!r} sat {where or size} of centre on its support"


def contrast_text(var: str) -> str:
    if var == "actuation":
        return "an accurate release"
    if var == "sensor":
        return "accurate perception (and the placement re-planned on it)"
    if var == "action":
        return "a centred placement"
    return f"block {var.split(':', 1)[1]!r} centred on its support"




def sentence(causes: list[dict[str, Any]], contrastive: dict[str, Any] | None, model: Model) -> str:
    """The one-paragraph summary of an answer."""
    ep = model.ep
    verb, other = ("fell", "stood") if ep.fell else ("stood", "fallen")
    if not causes or not causes[0]["pns"]["value"]:
        top_pn = max(causes, key=lambda c: c["pn"]["value"] or 0) if causes else None
        if top_pn is None or not top_pn["pn"]["value"]:
            text = f"No single explanation variable accounts for why the tower {verb}: setting any of them to its " \
                   f"nominal value would not have changed the outcome."
        else:
            text = (f"The tower {verb}; {cause_text(top_pn, model)} was necessary for it in "
                    f"{top_pn['pn']['value']:.0%} of consistent cases (PN {top_pn['pn']['value']:.2f}), "
                    "but no cause is sufficient on its own (PNS 0).")
    else:
        top = causes[0]
        pn = top["pn"]["value"]
        text = (f"The tower most likely {verb} because {cause_text(top, model)} "
                f"(PNS {top['pns']['value']:.2f}); ")
        if pn >= 0.5:
            text += f"with {contrast_text(top['variable'])} it would have {other}"
        else:
            text += f"even with {contrast_text(top['variable'])} it would have {verb} in {1 - pn:.0%} of cases"
        action = next((c for c in causes if c["variable"] == "action"), None)
        if action is not None and top["variable"] != "action":
            apn = action["pn"]["value"] or 0.0
            if action.get("trivial"):
                text += "; the placement was already centred"
            elif apn < 0.5:
                text += "; centring the placement would not have helped"
            else:
                text += f"; centring the placement would also have helped (PN {apn:.2f})"
        text += "."
    if contrastive is not None and ep.fell:
        near = contrastive["nearest_success"]
        cmd = contrastive["command"]
        if near is not None:
            d = np.array([near["x"], near["y"]]) - model.command[:2]
            text += (f" A search over actions would blame the action instead: commanding "
                     f"{distance_text(d)} succeeds with P {near['p_stands']:.2f} "
                     f"(P {cmd['p_stands']:.2f} as commanded).")
        elif cmd["p_stands"] >= contrastive["threshold"]:
            text += (f" A search over actions finds the command itself was fine (P(stands) {cmd['p_stands']:.2f}).")
    return text


# --- files and text ----------------------------------------------------------------------


def _ci_text(est: dict[str, Any]) -> str:
    if est["value"] is None:
        return "  n/a           "
    lo, hi = est["ci"]
    return f"{est['value']:.2f} [{lo:.2f}, {hi:.2f}]"


def format_explanation(answer: dict[str, Any]) -> str:
    """The answer as a few lines of text for the terminal."""
    lines = [
        answer["summary"],
        f"  outcome {answer['outcome']}; {answer['accepted']} of {answer['samples']} samples consistent with the "
        f"evidence (effective sample size {answer['effective_sample_size']:.0f}"
        + (f", {answer['abduction_rounds']} rounds" if answer.get("abduction_rounds", 1) > 1 else "")
        + f"); {answer['contrast_samples']} prior "
        f"worlds for sufficiency; {answer['rollouts']} rollouts, {answer.get('backend', '?')}, seed {answer['seed']}"
        + (f", {answer['elapsed_s']:.1f} s" if "elapsed_s" in answer else ""),
        *([f"  given the tower stood before the placement: {g['samples_stood']} of {g['samples']} samples and "
           f"{g['prior_stood']} of {g['prior_worlds']} prior worlds stood (P = {g['p_tower_stands']:.3f})"]
          if (g := answer.get("given_standing")) else []),
        f"  {'rank':4s} {'cause':44s} {'PN':18s} {'PS':18s} {'PNS':18s} abducted vs nominal",
    ]
    for k, c in enumerate(answer["causes"], 1):
        mag = c["value"]["magnitude_m"]
        lines.append(f"  {k:<4d} {c['label'][:44]:44s} {_ci_text(c['pn']):18s} {_ci_text(c['ps']):18s} "
                     f"{_ci_text(c['pns']):18s} {mag['mean'] * 100:.2f} cm [{mag['ci'][0] * 100:.2f}, "
                     f"{mag['ci'][1] * 100:.2f}] vs 0 ({c['nominal']})")
        if c.get("flip"):
            f = c["flip"]
            lines.append(f"       flips once below {f['flips_below_m']['median'] * 100:.2f} cm: a change of "
                         f"{f['change_m']['median'] * 100:.2f} cm (10-90%: {f['change_m']['p10'] * 100:.2f}-"
                         f"{f['change_m']['p90'] * 100:.2f} cm, {f['samples']} samples)")
    sep = answer.get("top_separated")
    if sep is not None:
        lines.append("  the top cause is " + ("separated from the next with 95% confidence" if sep
                                             else "NOT separated from the next with 95% confidence (intervals overlap)"))
    con = answer.get("contrastive")
    if con:
        cmd, near, best = con["command"], con["nearest_success"], con["best"]
        lines.append(f"  action search ({len(con['candidates'])} commands x {con['samples']} samples): as commanded "
                     f"P(stands) {cmd['p_stands']:.2f}; best ({best['x']:.4f}, {best['y']:.4f}) P {best['p_stands']:.2f}"
                     + (f"; nearest with P >= {con['threshold']:.2f}: ({near['x']:.4f}, {near['y']:.4f}), "
                        f"{near['distance_m'] * 100:.1f} cm away, P {near['p_stands']:.2f}" if near else ""))
    return "\n".join(lines)
