"""Observation conditioning: a tower as perception reports it, made into a tower that can exist.

Perception reports every block with small errors: tilts of a fraction of a degree, positions off by a
few millimetres, so that blocks seem to float above their supports, sink into them, or overlap a
neighbour on the same level. The model treats those errors as what they are, sensor noise, and the
hidden true tower as a tower of rigid blocks that rest on faces. :func:`condition_observation` maps an
observed tower onto the nearest such tower, block by block, bottom to top:

1. **Laid flat.** Each block is turned by the smallest rotation that makes its most vertical local
   axis exactly vertical, so it lies on the face it was seen resting on, its yaw about that axis kept.
2. **Same-level overlaps pushed apart.** Two blocks whose heights overlap by more than half the lower
   of the two (neighbours on one level, not one on the other) but whose footprints overlap are moved
   apart horizontally: the later-listed block along the shallowest separating axis, until the two just
   touch.
3. **Re-seated.** Each block's height is recomputed so that it rests on the highest top face under
   its footprint among the blocks listed before it, or on the table (z = 0): gaps and
   interpenetrations between a block and its supports disappear.

x, y and yaw are kept except for step 2. Every change is reported per block
(:class:`BlockCorrection`: degrees laid flat, millimetres re-seated and pushed apart). A change beyond
the tolerances (:class:`Tolerances`) is not noise but a wrong observation (a missing block, a wrong
size in the catalogue, a block leaning on something): it raises :class:`~stackcause.errors.InvalidTower`
naming the block, the amount and the limit. In strict mode nothing is corrected: any change above
:data:`NUMERICAL_EPS_M` / :data:`NUMERICAL_EPS_DEG` raises.

The same step turns the final poses a simulated world leaves (micro-tilts, micron interpenetrations)
into the tower a robot would observe next.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import geometry, plausibility
from .errors import InvalidInput, InvalidTower
from .tower import Tower

NUMERICAL_EPS_M = 1e-6
"""Changes at or below this are rounding, not corrections (never reported, never refused)."""
NUMERICAL_EPS_DEG = 1e-3

DEFAULT_TILT_TOLERANCE_DEG = 5.0
DEFAULT_POSITION_TOLERANCE_M = 0.010
MAX_TILT_TOLERANCE_DEG = 20.0
MAX_POSITION_TOLERANCE_M = 0.05


@dataclass(frozen=True)
class Tolerances:
    """How much observation error :func:`condition_observation` corrects before it refuses.

    ``tilt_deg``: the largest tilt laid flat. ``position_m``: the largest gap or interpenetration
    re-seated and the largest same-level overlap pushed apart. The defaults accept ordinary perception
    (errors of a few millimetres per block, so that two neighbours differ by up to ~3.5 sigma at 2 mm
    per coordinate; tilts of a few degrees). ``strict``: refuse any change instead of making it.
    """

    tilt_deg: float = DEFAULT_TILT_TOLERANCE_DEG
    position_m: float = DEFAULT_POSITION_TOLERANCE_M
    strict: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {"tilt_deg": self.tilt_deg, "position_m": self.position_m, "strict": self.strict}

    @classmethod
    def from_dict(cls, data: Any, field: str = "conditioning") -> "Tolerances":
        if data is None:
            return cls()
        if not isinstance(data, dict):
            raise InvalidInput("must be an object with tilt_deg, position_m, strict", field=field)
        unknown = sorted(set(data) - {"tilt_deg", "position_m", "strict"})
        if unknown:
            raise InvalidInput(
                f"unknown field {unknown[0]!r} (allowed: position_m, strict, tilt_deg)", field=f"{field}.{unknown[0]}"
            )
        values: dict[str, Any] = {}
        for name, hi in (("tilt_deg", MAX_TILT_TOLERANCE_DEG), ("position_m", MAX_POSITION_TOLERANCE_M)):
            if name in data:
                v = data[name]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise InvalidInput("must be a finite number", field=f"{field}.{name}")
                if not (0 <= v <= hi):
                    raise InvalidInput(f"must be within [0, {hi}], got {v}", field=f"{field}.{name}", limit=[0, hi])
                values[name] = float(v)
        if "strict" in data:
            if not isinstance(data["strict"], bool):
                raise InvalidInput("must be a boolean", field=f"{field}.strict")
            values["strict"] = data["strict"]
        return cls(**values)


@dataclass(frozen=True)
class BlockCorrection:
    """What conditioning changed about one block (only blocks with a change are reported)."""

    block: str
    tilt_deg: float = 0.0  # laid flat by this rotation
    seat_m: float = 0.0  # moved up (+) or down (-) to rest on its support
    push_m: float = 0.0  # moved sideways, away from a same-level neighbour
    push_from: str | None = None  # that neighbour
    rests_on: tuple[str, ...] = ()  # its supports after conditioning ("table" for the table)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "block": self.block,
            "tilt_deg": round(self.tilt_deg, 4),
            "seat_mm": round(self.seat_m * 1000, 3),
            "push_mm": round(self.push_m * 1000, 3),
            "rests_on": list(self.rests_on),
        }
        if self.push_from is not None:
            out["push_from"] = self.push_from
        return out

    def text(self) -> str:
        parts = []
        if self.tilt_deg > NUMERICAL_EPS_DEG:
            parts.append(f"laid flat ({self.tilt_deg:.2f} deg)")
        if abs(self.seat_m) > NUMERICAL_EPS_M:
            parts.append(f"{'raised' if self.seat_m > 0 else 'lowered'} {abs(self.seat_m) * 1000:.2f} mm onto "
                         + " and ".join(repr(s) if s != "table" else "the table" for s in self.rests_on))
        if self.push_m > NUMERICAL_EPS_M:
            parts.append(f"moved {self.push_m * 1000:.1f} mm away from {self.push_from!r}")
        return f"{self.block!r}: " + ", ".join(parts)


@dataclass(frozen=True)
class ConditionedTower:
    """The tower the model reasons about, and what was changed to get it from the observation."""

    tower: Tower
    corrections: tuple[BlockCorrection, ...] = field(default=())
    tolerances: Tolerances = field(default_factory=Tolerances)

    @property
    def changed(self) -> bool:
        return bool(self.corrections)

    def summary(self) -> dict[str, Any]:
        """For answers: the largest changes and the per-block list."""
        return {
            "tolerances": self.tolerances.to_dict(),
            "max_tilt_deg": round(max((c.tilt_deg for c in self.corrections), default=0.0), 4),
            "max_seat_mm": round(max((abs(c.seat_m) for c in self.corrections), default=0.0) * 1000, 3),
            "max_push_mm": round(max((c.push_m for c in self.corrections), default=0.0) * 1000, 3),
            "blocks": [c.to_dict() for c in self.corrections],
        }


def lay_flat(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orientations ``(..., 4)`` turned onto the face they nearly lie on, and the angle turned (radians).

    The rotation is the smallest one taking the block's most vertical local axis to world up (or down),
    so the block keeps the face it rests on and its heading about that axis.
    """
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    r = geometry.quat_to_matrix(q)
    zrow = r[..., 2, :]
    k = np.argmax(np.abs(zrow), axis=-1)
    axis_world = np.take_along_axis(r, k[..., None, None].repeat(3, axis=-2), axis=-1)[..., 0]  # (..., 3)
    sign = np.sign(np.take_along_axis(zrow, k[..., None], axis=-1))[..., 0]
    target = np.zeros_like(axis_world)
    target[..., 2] = np.where(sign == 0, 1.0, sign)
    cross = np.cross(axis_world, target)
    sin = np.linalg.norm(cross, axis=-1)
    cos = np.clip(np.sum(axis_world * target, axis=-1), -1.0, 1.0)
    angle = np.arctan2(sin, cos)
    unit = cross / np.where(sin > 0, sin, 1.0)[..., None]
    half = 0.5 * angle
    fix = np.concatenate([unit * np.sin(half)[..., None], np.cos(half)[..., None]], axis=-1)
    flat = geometry.quat_multiply(fix, q)
    flat = flat / np.linalg.norm(flat, axis=-1, keepdims=True)
    flat = np.where(flat[..., 3:4] < 0, -flat, flat)  # one sign convention: w >= 0
    return flat, angle


def condition_observation(tower: Tower, tolerances: Tolerances | None = None, *, field: str = "tower.blocks") -> ConditionedTower:
    """The nearest tower of rigid blocks resting on faces (module docstring); raises beyond the tolerances."""
    tol = tolerances or Tolerances()
    names = [b.name for b in tower.blocks]
    sizes = tower.sizes
    poses = tower.poses.copy()
    n = tower.n_blocks

    # Gaps and interpenetrations are judged in the observation's own geometry (tilted extents), so
    # laying a tilted column flat does not add up into a gap at its top.
    hz_seen = geometry.half_height(sizes, poses[:, 3:7])
    seen_bottom, seen_top = poses[:, 2] - hz_seen, poses[:, 2] + hz_seen
    flat, tilt = lay_flat(poses[:, 3:7])
    tilt_deg = np.degrees(tilt)
    for i in range(n):
        if tilt_deg[i] > NUMERICAL_EPS_DEG and (tol.strict or tilt_deg[i] > tol.tilt_deg):
            limit = NUMERICAL_EPS_DEG if tol.strict else tol.tilt_deg
            raise InvalidTower(
                f"block {names[i]!r} is tilted {tilt_deg[i]:.2f} degrees from lying on one of its faces"
                + (" (strict: nothing is corrected)" if tol.strict else f"; more than the {tol.tilt_deg:g} degrees "
                   "that are laid flat as perception noise")
                + plausibility.quaternion_order_hint(poses[i, 3:7], plausibility.ORDER_HINT_FLAT_DEG),
                field=f"{field}[{i}].orientation", limit=limit, block=names[i], amount_deg=float(tilt_deg[i]),
            )
    poses[:, 3:7] = np.where(tilt_deg[:, None] > NUMERICAL_EPS_DEG, flat, poses[:, 3:7])

    hz = geometry.half_height(sizes, poses[:, 3:7])
    axes = geometry.footprint_axes(sizes, poses[:, 3:7])
    beside = geometry.same_level(sizes, poses)
    seated_top = np.zeros(n)
    push = np.zeros(n)
    push_from: list[str | None] = [None] * n
    seat = np.zeros(n)
    rests_on: list[tuple[str, ...]] = [()] * n
    position_limit = NUMERICAL_EPS_M if tol.strict else tol.position_m

    for i in range(n):
        # Same-level neighbours listed before i: push i out of them (a few passes for chains).
        for _ in range(4):
            moved = False
            for j in np.flatnonzero(beside[i, :i]):
                d, u = geometry.separation(poses[i, :2], axes[i], poses[j, :2], axes[j])
                depth, normal = float(d), u
                if depth <= NUMERICAL_EPS_M:
                    continue
                total = push[i] + depth
                if total > position_limit:
                    raise InvalidTower(
                        f"block {names[i]!r} overlaps block {names[j]!r} beside it by {depth * 1000:.1f} mm"
                        + (" (strict: nothing is corrected)" if tol.strict else
                           f"; more than the {tol.position_m * 1000:g} mm pushed apart as perception noise"),
                        field=f"{field}[{i}].position", limit=position_limit, block=names[i], other=names[j],
                        amount_m=float(depth),
                    )
                poses[i, :2] += normal * depth
                push[i] = total
                push_from[i] = names[j]
                moved = True
            if not moved:
                break
        # Re-seat on the highest top face under the footprint among the blocks below.
        carriers: list[tuple[int, float]] = []
        # i against every block listed before it in one call (the same values as pair by pair)
        depths = geometry.footprint_overlap_depth(poses[i, :2], axes[i], poses[:i, :2], axes[:i]) if i else ()
        for j in range(i):
            if beside[i, j]:
                continue  # a neighbour on the same level cannot carry i
            if float(depths[j]) > geometry.OVERLAP_EPS_M:
                carriers.append((j, float(seated_top[j])))
        base = max((top for _, top in carriers), default=0.0)
        resting = [j for j, top in carriers if top >= base - NUMERICAL_EPS_M]
        under = [names[j] for j in resting] or ["table"]
        change = max((float(seen_top[j]) for j in resting), default=0.0) - float(seen_bottom[i])
        if abs(change) > position_limit:
            what = "the table" if under == ["table"] else " and ".join(repr(u) for u in under)
            if change < 0:
                message = f"block {names[i]!r} floats {-change * 1000:.1f} mm above {what}"
                if under == ["table"]:
                    message = (f"block {names[i]!r} rests on nothing: no block listed before it is under its "
                               f"footprint and it is {-change * 1000:.1f} mm above the table")
            else:
                message = f"block {names[i]!r} sinks {change * 1000:.1f} mm into {what}"
            later = _listed_after_under(i, poses, axes, hz, beside, names)
            if change < 0 and later is not None:
                message = (f"block {names[i]!r} rests on {later!r}, which is listed after it; list blocks bottom to top")
            message += (" (strict: nothing is corrected)" if tol.strict else
                        f"; more than the {tol.position_m * 1000:g} mm re-seated as perception noise")
            raise InvalidTower(message, field=f"{field}[{i}].position", limit=position_limit, block=names[i],
                               amount_m=float(abs(change)))
        seat[i] = base + hz[i] - poses[i, 2]
        poses[i, 2] = base + hz[i]
        seated_top[i] = base + 2 * hz[i]
        rests_on[i] = tuple(under)

    corrections = []
    for i in range(n):
        t = float(tilt_deg[i]) if tilt_deg[i] > NUMERICAL_EPS_DEG else 0.0
        s = float(seat[i]) if abs(seat[i]) > NUMERICAL_EPS_M else 0.0
        p = float(push[i]) if push[i] > NUMERICAL_EPS_M else 0.0
        if t or s or p:
            corrections.append(BlockCorrection(names[i], t, s, p, push_from[i] if p else None, rests_on[i]))
    return ConditionedTower(tower.with_poses(poses), tuple(corrections), tol)


def _listed_after_under(i: int, poses: np.ndarray, axes: np.ndarray, hz: np.ndarray, beside: np.ndarray,
                        names: list[str]) -> str | None:
    """A block listed after ``i`` whose top is where ``i``'s bottom is, under its footprint, if any."""
    bottom = poses[i, 2] - hz[i]
    for j in range(i + 1, len(names)):
        if beside[i, j]:
            continue
        depth = float(geometry.footprint_overlap_depth(poses[i, :2], axes[i], poses[j, :2], axes[j]))
        if depth > geometry.OVERLAP_EPS_M and abs(poses[j, 2] + hz[j] - bottom) < 0.5 * hz[i]:
            return names[j]
    return None


def format_conditioning(summary: dict[str, Any]) -> str:
    """The ``conditioning`` part of an answer as lines for a terminal."""
    blocks = summary.get("blocks", [])
    head = (f"  observation conditioned ({len(blocks)} block{'s' if len(blocks) != 1 else ''} corrected; at most "
            f"{summary.get('max_tilt_deg', 0):.2f} deg laid flat, {summary.get('max_seat_mm', 0):.1f} mm re-seated, "
            f"{summary.get('max_push_mm', 0):.1f} mm pushed apart)")
    lines = [head]
    for b in blocks[:6]:
        c = BlockCorrection(b["block"], b.get("tilt_deg", 0.0), b.get("seat_mm", 0.0) / 1000, b.get("push_mm", 0.0) / 1000,
                            b.get("push_from"), tuple(b.get("rests_on", ())))
        lines.append("    " + c.text())
    if len(blocks) > 6:
        lines.append(f"    ... and {len(blocks) - 6} more")
    return "\n".join(lines)
