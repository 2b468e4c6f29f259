"""The static centre-of-mass rule: the analytic check physics engines are held to.

A rigid tower whose blocks each rest on one support (a column, or a tree) stands
iff, for every block, the centre of mass of that block and everything resting on
it lies inside its contact region with its support. The signed distance to the
boundary of that region is the interface's *static margin*; the tower's margin
is the smallest. Blocks resting on several supports (bridges) are statically
indeterminate and not covered: :func:`static_margin` returns ``None`` for them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import geometry
from .tower import CONTACT_TOLERANCE_M, Tower


@dataclass(frozen=True)
class InterfaceMargin:
    block: int  # index of the upper block of the interface
    support: int | None  # index of the block below, None for the table
    margin_m: float  # signed distance of the load's COM inside the contact region


def supports(tower: Tower, tolerance_m: float = CONTACT_TOLERANCE_M) -> list[list[int | None]]:
    """For each block, the blocks it rests on (``None`` for the table)."""
    sizes, poses = tower.sizes, tower.poses
    hz = geometry.half_height(sizes, poses[:, 3:7])
    axes = geometry.footprint_axes(sizes, poses[:, 3:7])
    bottom, top = poses[:, 2] - hz, poses[:, 2] + hz
    result: list[list[int | None]] = []
    for i in range(tower.n_blocks):
        below: list[int | None] = []
        if bottom[i] <= tolerance_m:
            below.append(None)
        for j in range(i):
            if abs(top[j] - bottom[i]) <= tolerance_m:
                depth = geometry.footprint_overlap_depth(poses[i, :2], axes[i], poses[j, :2], axes[j])
                if depth > geometry.OVERLAP_EPS_M:
                    below.append(j)
        result.append(below)
    return result


def interface_margins(tower: Tower) -> list[InterfaceMargin] | None:
    sup = supports(tower)
    if any(len(s) != 1 for s in sup):
        return None
    poses, sizes, masses = tower.poses, tower.sizes, tower.masses
    axes = geometry.footprint_axes(sizes, poses[:, 3:7])
    corners = geometry.footprint_corners(poses[:, :2], axes)
    above: list[set[int]] = [{i} for i in range(tower.n_blocks)]
    for i in reversed(range(tower.n_blocks)):
        s = sup[i][0]
        if s is not None:
            above[s] |= above[i]
    margins = []
    for i in range(tower.n_blocks):
        load = sorted(above[i])
        com = np.average(poses[load, :2], axis=0, weights=masses[load])
        s = sup[i][0]
        region = corners[i] if s is None else geometry.polygon_clip(corners[i], corners[s])
        margins.append(InterfaceMargin(i, s, geometry.signed_distance_inside(com, region)))
    return margins


def static_margin(tower: Tower) -> float | None:
    """The smallest interface margin in metres (negative: the rule says it falls)."""
    margins = interface_margins(tower)
    if margins is None:
        return None
    return min(m.margin_m for m in margins)


def stands_statically(tower: Tower) -> bool | None:
    margin = static_margin(tower)
    return None if margin is None else margin > 0
