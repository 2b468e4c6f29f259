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




PHYSICAL_PREFIXES = ("mass:", "friction:", "com:")


def is_physical(var: str) -> bool:
    return var.startswith(PHYSICAL_PREFIXES) or var == "table-friction"


def deviation_summary(dev: np.ndarray, var: str = "") -> dict[str, Any]:
    if is_physical(var) and not var.startswith("com:"):
        ratio = np.exp(dev[:, 0])  # a mass or friction: its ratio to the nominal
        return {"mean": [float(v) for v in dev.mean(axis=0)],
                "ci": [[float(v) for v in np.quantile(dev, 0.025, axis=0)], [float(v) for v in np.quantile(dev, 0.975, axis=0)]],
                "ratio": {"median": float(np.median(ratio)), "ci": [float(np.quantile(ratio, 0.025)),
                                                                     float(np.quantile(ratio, 0.975))]},
                "magnitude_m": {"mean": 0.0, "ci": [0.0, 0.0]},
                "units": ["log ratio to the nominal", "-", "-"]}
    mag = np.linalg.norm(dev[:, :2], axis=1)
    return {
        "mean": [float(v) for v in dev.mean(axis=0)],
        "ci": [[float(v) for v in np.quantile(dev, 0.025, axis=0)], [float(v) for v in np.quantile(dev, 0.975, axis=0)]],
        "magnitude_m": {"mean": float(mag.mean()), "ci": [float(np.quantile(mag, 0.025)), float(np.quantile(mag, 0.975))]},
        "units": ["m", "m", "rad"],
    }


NECESSARY_PN = 0.5
"""The headline cause must have been necessary in this episode: PN at least this."""

PARTICIPLE = {"fell": "fallen", "stood": "stood"}
OPPOSITE = {"fell": "stood", "stood": "fell"}


def block_name(var: str) -> str:
    return var.split(":", 1)[1]


def label(var: str) -> str:
    fixed = {"actuation": "actuation noise (release error)", "sensor": "sensor noise (misperception, total effect)",
             "action": "the commanded placement", "sensor_redecided": "sensor noise, robot decides again"}
    if var in fixed:
        return fixed[var]
    if var.startswith("perception:"):
        return f"block {block_name(var)!r} misperceived"
    if var == "table-friction":
        return "the table's friction"
    if var.startswith(("mass:", "friction:")):
        return f"the {var.split(':')[0]} of block {block_name(var)!r}"
    if var.startswith("com:"):
        return f"the centre of mass of block {block_name(var)!r}"
    return f"the pose of block {block_name(var)!r} (with its load)"


def nominal(var: str) -> str:
    fixed = {"actuation": "zero actuation noise", "sensor": "belief equals truth, action re-planned",
             "action": "centred on the perceived top face",
             "sensor_redecided": "belief equals truth, the robot's own policy chooses the command"}
    if var in fixed:
        return fixed[var]
    if var.startswith("perception:"):
        return "where it was seen, the rest as it truly was"
    if var.startswith("com:"):
        return "the geometric centre"
    if is_physical(var):
        return "the nominal value (the tower file's)"
    return "centred over its supports, its load moved with it"


def _offset_text(d: np.ndarray) -> str:
    parts = []
    if abs(d[0]) >= 5e-4:
        parts.append(f"{abs(d[0]) * 100:.1f} cm {'right' if d[0] > 0 else 'left'}")
    if abs(d[1]) >= 5e-4:
        parts.append(f"{abs(d[1]) * 100:.1f} cm {'forward (+y)' if d[1] > 0 else 'back (-y)'}")
    return " and ".join(parts)


def distance_text(d: np.ndarray) -> str:
    return (_offset_text(np.asarray(d)) or "0.0 cm") + " of the command"


def cause_text(cause: dict[str, Any], model: Model) -> str:
    """What the cause was, in this episode (its abducted value), in cm."""
    var = cause["variable"]
    v = cause["value"]
    if is_physical(var) and "ratio" in v:
        r = v["ratio"]["median"]
        what = "the table's friction" if var == "table-friction" else f"block {block_name(var)!r}'s {var.split(':')[0]}"
        if var.startswith("mass:"):
            adjective = "lighter" if r < 1 else "heavier"
            return (f"block {block_name(var)!r} was {adjective} than assumed ({r:.2f} x its nominal mass, "
                    f"95% of samples {v['ratio']['ci'][0]:.2f}-{v['ratio']['ci'][1]:.2f})")
        adjective = "more slippery" if r < 1 else "grippier"
        return (f"{what} was {adjective} than assumed ({r:.2f} x nominal, 95% of samples "
                f"{v['ratio']['ci'][0]:.2f}-{v['ratio']['ci'][1]:.2f})")
    if var.startswith("com:"):
        d = np.array(v["mean"])
        return (f"block {block_name(var)!r}'s centre of mass sat {np.hypot(*d[:2]) * 1000:.1f} mm off its geometric "
                f"centre (mean offset {d[0] * 1000:+.1f}, {d[1] * 1000:+.1f} mm in its own frame)")
    # A direction only when the deviations agree on one: a mean offset well below the mean
    # magnitude means the samples scatter around the nominal (e.g. a shaky gripper).
    consistent = np.hypot(*v["mean"][:2]) >= 0.5 * v["magnitude_m"]["mean"]
    where = _offset_text(np.array(v["mean"][:2])) if consistent else ""
    size = f"{v['magnitude_m']['mean'] * 100:.1f} cm"
    if var == "actuation":
        return (f"the block was released {where} of the commanded pose" if where else
                f"the block was released {size} off the commanded pose (in no consistent direction)")
    if var in ("sensor", "sensor_redecided") or var.startswith("perception:"):
        name = model.ep.tower.blocks[model.support].name if not var.startswith("perception:") else block_name(var)
        return (f"block {name!r} was not where the robot saw it: it really sat {where} of where it was seen"
                if where else f"block {name!r} was misperceived by {size} (in no consistent direction)")
    if var == "action":
        return (f"the placement was commanded {where} of the top face's centre" if where else
                f"the placement was commanded {size} off the top face's centre")
    return f"block {block_name(var)!r} sat {where or size + ' off'} of centre on its support"


def contrast_text(var: str) -> str:
    """The contrast world, in words."""
    if var == "actuation":
        return "an accurate release"
    if var == "sensor":
        return "accurate perception (and the placement kept relative to the block it was placed on)"
    if var == "sensor_redecided":
        return "accurate perception and the robot choosing its placement again"
    if var == "action":
        return "a centred placement"
    if var.startswith("perception:"):
        return f"block {block_name(var)!r} where the robot saw it (the rest as it truly was)"
    if is_physical(var):
        return f"{label(var)} at its nominal value"
    return f"block {block_name(var)!r} centred on its support (the blocks it carries moved with it)"


def _short(var: str) -> str:
    if var == "actuation":
        return "the release error"
    if var in ("sensor", "sensor_redecided"):
        return "the misperception"
    if var == "action":
        return "the commanded offset"
    if var.startswith("perception:"):
        return f"the misperception of block {block_name(var)!r}"
    if is_physical(var):
        return f"{label(var)} as it was"
    return f"the offset of block {block_name(var)!r}"


def headline(causes: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The first ranked cause if it was necessary in this episode (PN >= 0.5), else None."""
    if causes and (causes[0]["pn"]["value"] or 0.0) >= NECESSARY_PN:
        return causes[0]
    return None


def rank_key(cause: dict[str, Any]) -> tuple:
    """Necessary causes (PN >= 0.5) first: the exogenous ones (release, perception, the command) before a block's
    pose offset, which is a function of what was seen and of the misperceptions (when a misperception was itself
    necessary, it is the upstream cause); then by PNS, then by PN."""
    pn = cause["pn"]["value"] or 0.0
    necessary = pn >= NECESSARY_PN
    derived = cause["variable"].startswith("block:")
    return (not necessary, necessary and derived, -(cause["pns"]["value"] or 0.0), -pn, cause["variable"])


def sentence(causes: list[dict[str, Any]], contrastive: dict[str, Any] | None, model: Model) -> str:
    """The summary: the headline cause, its necessity and sufficiency in plain words, the action search."""
    ep = model.ep
    verb = ep.outcome
    other = PARTICIPLE[OPPOSITE[verb]]
    top = headline(causes)
    if top is None:
        best = max(causes, key=lambda c: c["pn"]["value"] or 0.0) if causes else None
        text = f"No single variable was necessary for the tower to {'fall' if ep.fell else 'stand'}: "
        if best is None or not best["pn"]["value"]:
            text += "setting any one of them to its contrast value would not have changed the outcome."
        else:
            text += (f"setting any one of them to its contrast value would have changed the outcome in less than half "
                     f"of the cases consistent with what was seen (at most {best['pn']['value']:.0%}, with "
                     f"{contrast_text(best['variable'])}: PN {best['pn']['value']:.2f}).")
    else:
        var = top["variable"]
        pn, ps, pns = top["pn"], top["ps"], top["pns"]
        text = (f"The tower {verb} because {cause_text(top, model)}. "
                f"It was necessary: with {contrast_text(var)} the tower would have {other} in {pn['value']:.0%} "
                f"of the cases consistent with what was seen (PN {pn['value']:.2f}, 95% interval "
                f"{pn['ci'][0]:.2f}-{pn['ci'][1]:.2f}).")
        if ps["value"] is None:
            text += " Whether it was sufficient was not estimated."
        else:
            text += (f" It was {'' if ps['value'] >= 0.5 else 'not '}sufficient on its own: where the tower "
                     f"{OPPOSITE[verb]} without it, {_short(var)} alone "
                     f"would have made it {'fall' if ep.fell else 'stand'} in {ps['value']:.0%} of cases (PS "
                     f"{ps['value']:.2f}; PNS {pns['value']:.2f}).")
        action = next((c for c in causes if c["variable"] == "action"), None)
        if action is not None and var != "action" and ep.fell:
            apn = action["pn"]["value"] or 0.0
            if action.get("trivial"):
                text += " The placement was already centred."
            elif apn < NECESSARY_PN:
                text += f" Centring the placement would not have helped (PN {apn:.2f})."
            else:
                text += f" Centring the placement would also have helped (PN {apn:.2f})."
    if contrastive is not None and ep.fell:
        near = contrastive["nearest_success"]
        cmd = contrastive["command"]
        if near is not None:
            d = np.array([near["x"], near["y"]]) - model.command[:2]
            text += (f" The smallest change of command that would have succeeded: {distance_text(d)} "
                     f"({np.hypot(*d) * 100:.1f} cm away; P(stands) {near['p_stands']:.2f} against "
                     f"{cmd['p_stands']:.2f} as commanded).")
        elif cmd["p_stands"] >= contrastive["threshold"]:
            text += f" A search over actions finds the command itself was fine (P(stands) {cmd['p_stands']:.2f})."
        else:
            text += (f" No command on the top face reaches P(stands) {contrastive['threshold']:.2f} "
                     f"(best {contrastive['best']['p_stands']:.2f}).")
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
        ratio = c["value"].get("ratio")
        value = (f"x{ratio['median']:.2f} [{ratio['ci'][0]:.2f}, {ratio['ci'][1]:.2f}] vs x1" if ratio else
                 f"{mag['mean'] * 100:.2f} cm [{mag['ci'][0] * 100:.2f}, {mag['ci'][1] * 100:.2f}] vs 0")
        lines.append(f"  {k:<4d} {c['label'][:44]:44s} {_ci_text(c['pn']):18s} {_ci_text(c['ps']):18s} "
                     f"{_ci_text(c['pns']):18s} {value} ({c['nominal']})")
        if c.get("flip") and "flips_at_ratio" in c["flip"]:
            f = c["flip"]
            lines.append(f"       flips at x{f['flips_at_ratio']['median']:.2f} of the nominal (10-90%: "
                         f"{f['flips_at_ratio']['p10']:.2f}-{f['flips_at_ratio']['p90']:.2f}, {f['samples']} samples)")
        elif c.get("flip"):
            f = c["flip"]
            lines.append(f"       flips once below {f['flips_below_m']['median'] * 100:.2f} cm: a change of "
                         f"{f['change_m']['median'] * 100:.2f} cm (10-90%: {f['change_m']['p10'] * 100:.2f}-"
                         f"{f['change_m']['p90'] * 100:.2f} cm, {f['samples']} samples)")
    red = answer.get("redecide")
    if red:
        pol = red["policy"]
        lines.append(f"  the robot decided again on {red['samples']} corrected beliefs (threshold-centroid, grid {pol['grid']}, "
                     f"threshold {pol['threshold']:g}, {pol['samples_per_candidate']} samples per candidate): "
                     f"{red['rollouts']} rollouts; its command moved by {red['command_change_m']['median'] * 100:.1f} cm "
                     "(median)")
    sep = answer.get("top_separated")
    if sep is not None:
        lines.append("  the top cause is " + ("separated from the next with 95% confidence" if sep
                                             else "NOT separated from the next with 95% confidence (intervals overlap)"))
    con = answer.get("contrastive")
    if con:
        cmd, near, best = con["command"], con["nearest_success"], con["best"]
        lines.append(f"  action search ({len(con['candidates'])} commands over the top face x {con['samples']} samples): "
                     f"as commanded P(stands) {cmd['p_stands']:.2f}; best ({best['x'] * 100:.1f}, {best['y'] * 100:.1f}) cm "
                     f"P {best['p_stands']:.2f}"
                     + (f"; smallest change with P >= {con['threshold']:.2f}: to ({near['x'] * 100:.1f}, "
                        f"{near['y'] * 100:.1f}) cm, {near['distance_m'] * 100:.1f} cm away, P {near['p_stands']:.2f}"
                        if near else ""))
    return "\n".join(lines)
