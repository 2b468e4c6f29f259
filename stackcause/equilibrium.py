"""The static-equilibrium oracle: does a tower of rigid blocks admit forces that hold every block still?

This is the reference the engines are calibrated against (``bench/fidelity.py``) and the one place a
tower's static margin is computed. It judges towers of blocks that lie flat on faces (conditioned
towers, :mod:`stackcause.conditioning`): columns, trees, bridges, several blocks per level, blocks on
their sides, side-by-side contacts.

Model. Every pair of touching faces is a *contact patch*: a convex polygon in the plane of the faces
(the overlap of a block's bottom with the top face under it or with the table; for two blocks side by
side, the overlap of their facing side faces). At each patch vertex the lower body may push on the
upper one with any force inside a friction pyramid (four rays ``n +- mu t1``, ``n +- mu t2``, inscribed
in the Coulomb cone); ``mu`` is the smaller of the two blocks' coefficients (a block on the table: its
own). The tower *balances* when there exist such forces for which every block's forces and moments
about its centre of mass cancel its weight: a linear feasibility problem (HiGHS through
``scipy.optimize.linprog``). Rigid contacts admit every pressure distribution over a patch, so a
patch is as good as its vertices.

Margin. The *static margin* is how far every patch can shrink (each edge moved inwards by the same
distance, in metres) before no balance exists; negative when the patches must grow to balance (the
tower falls). For a tower in which every block rests on one face of one support and nothing touches
sideways (a column or a tree) this is the classical centre-of-mass rule, computed in closed form: the
smallest signed distance, over the interfaces, from the centre of mass of everything a block carries to
the edge of its contact region (:func:`tree_margins`); the linear program gives the same figure there
(tested). The *critical block* is the upper block of the interface that bounds the margin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from . import geometry
from .tower import Tower

CONTACT_GAP_M = 1e-6
"""Faces closer than this touch (conditioned towers rest exactly; sampled ones to rounding)."""
MIN_PATCH_AREA_M2 = 1e-10
MARGIN_PRECISION_M = 1e-5
GRAVITY = np.array([0.0, 0.0, -9.81])
FLAT_LIMIT_DEG = 0.05


@dataclass(frozen=True)
class ContactPatch:
    """Touching faces of ``lower`` (None: the table) and ``upper``; ``normal`` points into ``upper``.

    ``polygon`` is the patch, counter-clockwise in the plane frame (``origin``, ``u``, ``v``), with
    ``u x v = normal``; ``kind`` is "face" (a block on a top face or the table) or "side".
    """

    lower: int | None
    upper: int
    kind: str
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    polygon: np.ndarray
    friction: float

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.u, self.v)

    def vertices(self, shrink_m: float = 0.0) -> np.ndarray:
        """World coordinates ``(k, 3)`` of the patch with every edge moved ``shrink_m`` inwards."""
        poly = offset_polygon(self.polygon, -shrink_m)
        return self.origin[None, :] + poly[:, :1] * self.u[None, :] + poly[:, 1:2] * self.v[None, :]


@dataclass(frozen=True)
class Equilibrium:
    """The oracle's verdict on one tower."""

    stands: bool
    margin_m: float
    critical_block: int | None  # upper block of the interface that bounds the margin
    method: str  # "tree" (closed form) or "lp"
    patches: tuple[ContactPatch, ...]

    def relative_margin(self, tower: Tower) -> float:
        """The margin as a fraction of the critical block's smaller footprint width."""
        b = self.critical_block if self.critical_block is not None else 0
        width = float(min(footprint_widths(tower)[b]))
        return self.margin_m / width


def footprint_widths(tower: Tower) -> np.ndarray:
    """``(n, 2)`` full widths of every block's footprint (its two horizontal extents)."""
    axes = geometry.footprint_axes(tower.sizes, tower.poses[:, 3:7])
    return 2.0 * np.linalg.norm(axes, axis=-1)


def offset_polygon(poly: np.ndarray, grow_m: float) -> np.ndarray:
    """A convex CCW polygon ``(k, 2)`` with every edge moved ``grow_m`` outwards (inwards if negative).

    Degenerate patches follow the same rule: a segment lengthens or shortens at both ends, a point
    vanishes when shrunk. Returns ``(0, 2)`` when nothing is left."""
    poly = np.asarray(poly, dtype=float).reshape(-1, 2)
    if grow_m == 0.0 or len(poly) == 0:
        return poly
    if len(poly) == 1:
        return poly if grow_m > 0 else np.zeros((0, 2))
    if len(poly) == 2:
        a, b = poly
        length = float(np.linalg.norm(b - a))
        if length + 2 * grow_m <= 0:
            return np.zeros((0, 2))
        d = (b - a) / length if length > 0 else np.array([1.0, 0.0])
        return np.array([a - d * grow_m, b + d * grow_m])
    # Intersection of the shifted half-planes, clipped out of a box around the polygon.
    span = float(np.max(np.ptp(poly, axis=0))) + 4 * abs(grow_m) + 1.0
    lo, hi = poly.min(axis=0) - span, poly.max(axis=0) + span
    box = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    out = box
    k = len(poly)
    for i in range(k):
        a, b = poly[i], poly[(i + 1) % k]
        edge = b - a
        length = float(np.hypot(edge[0], edge[1]))
        if length == 0:
            continue
        outward = np.array([edge[1], -edge[0]]) / length
        a2 = a + outward * grow_m
        out = _clip_half_plane(out, a2, edge)
        if len(out) == 0:
            break
    return out


def _clip_half_plane(poly: np.ndarray, a: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """Keep the part of ``poly`` left of the directed line through ``a`` along ``edge``."""
    if len(poly) == 0:
        return poly
    side = edge[0] * (poly[:, 1] - a[1]) - edge[1] * (poly[:, 0] - a[0])
    out = []
    for i in range(len(poly)):
        j = (i + 1) % len(poly)
        pi, pj, si, sj = poly[i], poly[j], side[i], side[j]
        if si >= 0:
            out.append(pi)
        if (si >= 0) != (sj >= 0):
            t = si / (si - sj)
            out.append(pi + t * (pj - pi))
    return np.array(out, dtype=float).reshape(-1, 2)


# -- contacts ------------------------------------------------------------------------------------


def find_patches(tower: Tower, gap_m: float = CONTACT_GAP_M) -> list[ContactPatch]:
    """Every contact patch of a tower of flat-lying blocks (see the module docstring)."""
    sizes, poses = tower.sizes, tower.poses
    tilt = np.degrees(geometry.tilt_from_vertical_rad(poses[:, 3:7]))
    if np.any(tilt > FLAT_LIMIT_DEG):
        i = int(np.argmax(tilt))
        raise ValueError(f"block {tower.blocks[i].name!r} is tilted {tilt[i]:.3f} degrees; the oracle judges "
                         "towers of flat-lying blocks (condition the tower first)")
    hz = geometry.half_height(sizes, poses[:, 3:7])
    axes = geometry.footprint_axes(sizes, poses[:, 3:7])
    corners = geometry.footprint_corners(poses[:, :2], axes)
    bottom, top = poses[:, 2] - hz, poses[:, 2] + hz
    friction = np.array([b.friction for b in tower.blocks])
    patches: list[ContactPatch] = []
    n = tower.n_blocks
    for i in range(n):
        if abs(bottom[i]) <= gap_m:
            patches.append(_face_patch(None, i, corners[i], 0.0, float(friction[i])))
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            # j on top of i
            if abs(bottom[j] - top[i]) <= gap_m:
                region = geometry.polygon_clip(corners[j], corners[i])
                if len(region) >= 3 and geometry.polygon_area(region) > MIN_PATCH_AREA_M2:
                    patches.append(_face_patch(i, j, region, float(top[i]), float(min(friction[i], friction[j]))))
            # j beside i (each pair once: i < j)
            if i < j:
                shared_z = min(top[i], top[j]) - max(bottom[i], bottom[j])
                if shared_z <= gap_m:
                    continue
                depth, direction = geometry.separation(poses[j, :2], axes[j], poses[i, :2], axes[i])
                if not (-gap_m <= float(depth) <= gap_m):
                    continue
                side = _side_patch(i, j, corners[i], corners[j], np.asarray(direction, dtype=float),
                                   float(max(bottom[i], bottom[j])), float(min(top[i], top[j])), gap_m,
                                   float(min(friction[i], friction[j])))
                if side is not None:
                    patches.append(side)
    return patches


def _face_patch(lower: int | None, upper: int, region: np.ndarray, z: float, mu: float) -> ContactPatch:
    origin = np.array([0.0, 0.0, z])
    return ContactPatch(lower, upper, "face", origin, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]),
                        _ccw(np.asarray(region, dtype=float)), mu)


def _side_patch(i: int, j: int, ci: np.ndarray, cj: np.ndarray, direction: np.ndarray, z0: float, z1: float,
                gap_m: float, mu: float) -> ContactPatch | None:
    """The patch where block j's side touches block i's; ``direction`` moves j away from i (xy)."""
    t = np.array([-direction[1], direction[0]])
    touching = [p for p in ci if _distance_to_polygon(p, cj) <= gap_m] + \
               [p for p in cj if _distance_to_polygon(p, ci) <= gap_m]
    if not touching:
        return None
    along = [float(np.dot(p, t)) for p in touching]
    lo, hi = min(along), max(along)
    base = touching[int(np.argmin(along))]
    normal = np.array([direction[0], direction[1], 0.0])
    u = np.array([t[0], t[1], 0.0])
    v = np.cross(normal, u)  # u x v = normal requires v = normal x u
    origin = np.array([base[0], base[1], 0.5 * (z0 + z1)])
    half = 0.5 * (z1 - z0)
    # v is +z or -z; express the z-range in the v coordinate
    vz = float(v[2])
    if hi - lo > gap_m:
        poly = np.array([[0.0, -half], [hi - lo, -half], [hi - lo, half], [0.0, half]])
    else:
        poly = np.array([[0.0, -half], [0.0, half]])
    if vz < 0:
        poly = poly * np.array([1.0, -1.0])
    return ContactPatch(i, j, "side", origin, u, v, _ccw(poly), mu)


def _distance_to_polygon(p: np.ndarray, poly: np.ndarray) -> float:
    d = geometry.signed_distance_inside(np.asarray(p, dtype=float), poly)
    return max(0.0, -float(d))


def _ccw(poly: np.ndarray) -> np.ndarray:
    if len(poly) >= 3 and geometry.polygon_area(poly) < 0:
        return poly[::-1].copy()
    return poly


# -- balance ---------------------------------------------------------------------------------------


def balances(tower: Tower, patches: Sequence[ContactPatch], shrink_m: float = 0.0,
             shrink_only: set[int] | None = None, others_shrink_m: float = 0.0) -> bool:
    """Whether contact forces exist that hold every block still with every patch shrunk by ``shrink_m``
    (only the patches under the blocks in ``shrink_only``, if given; the others by ``others_shrink_m``)."""
    from scipy.optimize import linprog

    n = tower.n_blocks
    masses = tower.masses
    com = tower.poses[:, :3]
    length = float(np.max(tower.sizes))
    weight = float(masses.sum() * 9.81)
    blocks: list[np.ndarray] = []
    for patch in patches:
        s = shrink_m if shrink_only is None or patch.upper in shrink_only else others_shrink_m
        verts = patch.vertices(s)
        if len(verts) == 0:
            continue
        normal = patch.normal
        if patch.friction <= 0:
            rays = normal[None, :]
        else:
            mu_u, mu_v = patch.friction * patch.u, patch.friction * patch.v
            rays = np.stack([normal + mu_u, normal - mu_u, normal + mu_v, normal - mu_v])
        # one column per (vertex, ray): the unit force of that ray applied at that vertex
        points = np.repeat(verts, len(rays), axis=0)
        forces = np.tile(rays, (len(verts), 1))
        cols = np.zeros((len(forces), 6 * n))
        for body, sign in ((patch.upper, 1.0), (patch.lower, -1.0)):
            if body is None:
                continue
            f = sign * forces
            cols[:, 6 * body: 6 * body + 3] = f / weight
            cols[:, 6 * body + 3: 6 * body + 6] = np.cross(points - com[body], f) / (weight * length)
        blocks.append(cols)
    columns = np.concatenate(blocks) if blocks else np.zeros((0, 6 * n))
    b = np.zeros(6 * n)
    for k in range(n):
        b[6 * k: 6 * k + 3] = -masses[k] * GRAVITY / weight
    if not len(columns):
        return False
    a = columns.T
    res = linprog(np.zeros(a.shape[1]), A_eq=a, b_eq=b, bounds=(0, None), method="highs")
    return bool(res.status == 0)


def _bisect(feasible, lo: float, hi: float, precision: float) -> float:
    """sup{d in [lo, hi]: feasible(d)}, feasible(lo) true and feasible(hi) false."""
    while hi - lo > precision:
        mid = 0.5 * (lo + hi)
        if feasible(mid):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def lp_margin(tower: Tower, patches: Sequence[ContactPatch], shrink_only: set[int] | None = None,
              precision_m: float = MARGIN_PRECISION_M, others_shrink_m: float = 0.0) -> float:
    """The static margin by bisection on the shrink of the patches (see the module docstring); with
    ``shrink_only``, of the patches under those blocks, the others shrunk by ``others_shrink_m``."""
    reach = float(np.max(tower.sizes))
    feasible = lambda d: balances(tower, patches, d, shrink_only, others_shrink_m)  # noqa: E731
    if feasible(0.0):
        if feasible(reach):
            return reach
        return _bisect(feasible, 0.0, reach, precision_m)
    if not feasible(-reach):
        return -reach
    return _bisect(feasible, -reach, 0.0, precision_m)


def tree_margins(tower: Tower, patches: Sequence[ContactPatch]) -> list[tuple[int, float]] | None:
    """Closed-form interface margins ``(block, margin_m)`` when every block rests on one face and
    nothing touches sideways; None otherwise."""
    n = tower.n_blocks
    under: list[list[ContactPatch]] = [[] for _ in range(n)]
    for p in patches:
        if p.kind != "face":
            return None
        under[p.upper].append(p)
    if any(len(u) != 1 for u in under):
        return None
    support = [u[0].lower for u in under]
    carried: list[set[int]] = [{i} for i in range(n)]
    order = _bottom_up(support)
    for i in reversed(order):
        s = support[i]
        if s is not None:
            carried[s] |= carried[i]
    poses, masses = tower.poses, tower.masses
    out = []
    for i in range(n):
        load = sorted(carried[i])
        com = np.average(poses[load, :2], axis=0, weights=masses[load])
        out.append((i, float(geometry.signed_distance_inside(com, under[i][0].polygon))))
    return out


def _bottom_up(support: list[int | None]) -> list[int]:
    depth: dict[int, int] = {}

    def level(i: int) -> int:
        if i not in depth:
            s = support[i]
            depth[i] = 0 if s is None else level(s) + 1
        return depth[i]

    return sorted(range(len(support)), key=level)


def equilibrium(tower: Tower, *, critical: bool = True, precision_m: float = MARGIN_PRECISION_M) -> Equilibrium:
    """The oracle's verdict, margin and critical block for a tower of flat-lying blocks.

    ``critical=False`` skips the per-interface search for the critical block of a multi-support tower
    (one bisection per block), which is most of the cost there."""
    patches = find_patches(tower)
    tree = tree_margins(tower, patches)
    if tree is not None:
        block, margin = min(tree, key=lambda bm: bm[1])
        return Equilibrium(margin > 0, margin, block, "tree", tuple(patches))
    margin = lp_margin(tower, patches, precision_m=precision_m)
    block = None
    if critical:
        # The block whose own support bounds the margin: shrink its patches alone (the others as they
        # are); for a tower that falls, the block whose own patches fail although every other patch is
        # made generous.
        others = 0.0 if margin >= 0 else -float(np.max(tower.sizes))
        per_block = [(i, lp_margin(tower, patches, {i}, precision_m, others)) for i in range(tower.n_blocks)]
        block = min(per_block, key=lambda bm: bm[1])[0]
    return Equilibrium(margin > 0, margin, block, "lp", tuple(patches))


def margin_exceeds(tower: Tower, margin_m: float) -> bool:
    """Whether the static margin exceeds ``margin_m``: one balance with every patch shrunk by that much
    (grown, if negative), without searching for the margin itself."""
    patches = find_patches(tower)
    tree = tree_margins(tower, patches)
    if tree is not None:
        return min(m for _, m in tree) > margin_m
    return balances(tower, patches, margin_m)


def static_margin(tower: Tower) -> float:
    """The tower's static margin in metres (negative: no balance exists, it must fall)."""
    return equilibrium(tower, critical=False).margin_m


def stands_statically(tower: Tower) -> bool:
    return static_margin(tower) > 0


def supports(tower: Tower) -> list[list[int | None]]:
    """For each block, what its bottom face rests on (block indices; None for the table)."""
    out: list[list[int | None]] = [[] for _ in range(tower.n_blocks)]
    for p in find_patches(tower):
        if p.kind == "face":
            out[p.upper].append(p.lower)
    return out


def is_tree(tower: Tower) -> bool:
    """Every block on one face of one support, nothing side by side: the closed form applies."""
    return tree_margins(tower, find_patches(tower)) is not None


__all__ = [
    "ContactPatch", "Equilibrium", "balances", "equilibrium", "find_patches", "footprint_widths", "is_tree",
    "lp_margin", "margin_exceeds", "offset_polygon", "static_margin", "stands_statically", "supports", "tree_margins",
]


# -- many towers at once: the closed form over a batch of sampled states ---------------------------


@dataclass(frozen=True)
class BatchMargins:
    """The closed-form verdict on a batch of states of one scene (:func:`tree_margins_batch`).

    ``tree[r]``: state r is a column or a tree (every block on one face of one support, nothing
    touching sideways), so the closed form applies; ``relative[r]``: its smallest interface margin as a
    fraction of that interface's narrower footprint width (NaN where not a tree); ``margin_m[r]``: that
    interface's margin in metres; ``failing[r, i]``: block i is carried by the highest interface whose
    margin is negative (what the centre-of-mass rule says falls first)."""

    tree: np.ndarray
    relative: np.ndarray
    margin_m: np.ndarray
    failing: np.ndarray


def _rect_distance(p: np.ndarray, centre: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Signed distance (mitre: to the nearest edge line, positive inside) of points p (..., 2) to the
    rectangles with centres (..., 2) and half-axes (..., 2, 2)."""
    d = p - centre
    out = None
    for k in range(2):
        a = axes[..., k, :]
        half = np.linalg.norm(a, axis=-1)
        u = a / np.where(half > 0, half, 1.0)[..., None]
        s = half - np.abs(np.sum(d * u, axis=-1))
        out = s if out is None else np.minimum(out, s)
    return out


def tree_margins_batch(sizes: np.ndarray, masses: np.ndarray, poses: np.ndarray,
                       gap_m: float = CONTACT_GAP_M) -> BatchMargins:
    """The centre-of-mass rule on R states ``poses`` (R, n, 7) of one scene at once (numpy only).

    Supports are found per state, from the poses (faces within ``gap_m``, footprints overlapping), so a
    state in which sensor noise moved a block off its support, or onto two, is judged by its own
    structure or not at all. The contact region of an interface is the intersection of two rectangles
    and the signed (mitre) distance to an intersection of convex polygons is the smaller of the two
    distances, so no polygon is clipped: the result equals :func:`equilibrium` on every tree that stands.
    On one that falls the figure is how far outside its support region the load's centre of mass lies
    (over every edge line of the two rectangles: between the mitre and the Euclidean distance, at least
    as far out as :func:`equilibrium` says)."""
    poses = np.asarray(poses, dtype=float)
    sizes = np.asarray(sizes, dtype=float)
    masses = np.asarray(masses, dtype=float)
    r, n = poses.shape[:2]
    q = poses[..., 3:7]
    flat = geometry.tilt_from_vertical_rad(q) <= np.radians(FLAT_LIMIT_DEG)  # (R, n)
    hz = geometry.half_height(sizes[None], q)
    axes = geometry.footprint_axes(sizes[None], q)  # (R, n, 2, 2)
    xy = poses[..., :2]
    bottom, top = poses[..., 2] - hz, poses[..., 2] + hz
    # on[r, i, j]: block i rests on block j; table[r, i]: on the table
    # every pair at once (R, n, n): row i against column j
    depth = geometry.pairwise_overlap_depth(xy, axes)
    on = (np.abs(bottom[:, :, None] - top[:, None, :]) <= gap_m) & (depth > geometry.OVERLAP_EPS_M)
    on &= ~np.eye(n, dtype=bool)[None]
    shared = np.minimum(top[:, :, None], top[:, None, :]) - np.maximum(bottom[:, :, None], bottom[:, None, :])
    upper = np.triu(np.ones((n, n), dtype=bool), 1)[None]  # pairs j > i
    side = ((shared > gap_m) & (depth > -gap_m) & upper).any(axis=(1, 2))  # touching or overlapping side by side
    table = np.abs(bottom) <= gap_m
    supports = on.sum(axis=2) + table
    tree = flat.all(axis=1) & (supports == 1).all(axis=1) & ~side
    # carried[r, i, k]: block k is carried by block i (k == i included), through the support chain
    carried = np.broadcast_to(np.eye(n, dtype=bool), (r, n, n)).copy()
    above = np.swapaxes(on, 1, 2)  # above[r, j, i]: i rests on j
    for _ in range(n):
        grown = carried | (np.matmul(carried.astype(np.int8), above.astype(np.int8)) > 0)
        if np.array_equal(grown, carried):
            break
        carried = grown
    weight = carried * masses[None, None, :]
    com = np.einsum("rik,rkd->rid", weight, xy) / weight.sum(axis=2)[..., None]  # (R, n, 2)
    own = _rect_distance(com, xy, axes)  # within the block's own footprint
    support_of = np.argmax(on, axis=2)  # (R, n), meaningful where the block rests on a block
    idx = np.arange(r)[:, None]
    s_xy = xy[idx, support_of]
    s_axes = axes[idx, support_of]
    under = _rect_distance(com, s_xy, s_axes)
    on_block = on.any(axis=2)
    margin = np.where(on_block, np.minimum(own, under), own)
    widths = 2.0 * np.linalg.norm(axes, axis=-1).min(axis=-1)  # (R, n): each block's narrower width
    width = np.where(on_block, np.minimum(widths, widths[idx, support_of]), widths)
    relative = margin / width
    crit = np.argmin(relative, axis=1)
    rel = relative[np.arange(r), crit]
    # what falls first: the load of the highest interface that fails (the rule cannot say how far a
    # collapse carries; the blocks below a failing interface may or may not go with it)
    height = np.where(margin < 0, bottom, -np.inf)
    first = np.argmax(height, axis=1)
    failing = carried[np.arange(r), first] & np.isfinite(height[np.arange(r), first])[:, None]
    rel = np.where(tree, rel, np.nan)
    return BatchMargins(tree, rel, np.where(tree, margin[np.arange(r), crit], np.nan), failing & tree[:, None])
