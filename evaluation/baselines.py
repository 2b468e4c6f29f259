"""The baselines' placement choices (pure): the top face's centre, the static centre-of-mass correction, random.

``com``: the position on the top face that maximises the smallest static margin
(:mod:`stackcause.equilibrium`) of the believed tower with the block added, i.e. the
combined COM above every interface as central as possible.
"""

from __future__ import annotations

import math

import numpy as np

from stackcause import equilibrium, geometry
from stackcause.coordinator.placement import CandidateGrid, PlacementRequest
from stackcause.tower import Block, Tower

from .model import RANDOM_STREAM, STEP_STRIDE, EvalConfig, _u

def support_grid(observed: Tower, block: Block) -> CandidateGrid:
    """The placement query's frame over the top face (support, centre, yaw, half extents)."""
    return CandidateGrid.build(PlacementRequest(tower=observed, block=block, grid=1))


def _frame_xy(g: CandidateGrid, uv: np.ndarray) -> np.ndarray:
    c, s = math.cos(g.frame_yaw), math.sin(g.frame_yaw)
    uv = np.atleast_2d(uv)
    return g.centre[None, :] + uv[:, :1] * np.array([[c, s]]) + uv[:, 1:] * np.array([[-s, c]])


def com_margins(observed: Tower, block: Block, uv: np.ndarray) -> np.ndarray:
    """The static margin (smallest over interfaces) of the believed tower with the block at each (u, v).

    Equal to :func:`stackcause.equilibrium.static_margin` of the tower with the block added, aligned with the
    support and resting on its top face, but vectorised: the interfaces below the support keep their contact
    regions and only their load's COM moves (the new block's mass at p); the new block's own margin is the
    distance of p inside its footprint's overlap with the top face. Towers with bridges: -inf.
    """
    g = support_grid(observed, block)
    uv = np.atleast_2d(np.asarray(uv, dtype=float))
    p = _frame_xy(g, uv)
    sup = equilibrium.supports(observed)
    if any(len(s) != 1 for s in sup):
        return np.full(len(uv), -np.inf)
    poses, sizes, masses = observed.poses, observed.sizes, observed.masses
    corners = geometry.footprint_corners(poses[:, :2], geometry.footprint_axes(sizes, poses[:, 3:7]))
    above: list[set[int]] = [{i} for i in range(observed.n_blocks)]
    for i in reversed(range(observed.n_blocks)):
        if sup[i][0] is not None:
            above[sup[i][0]] |= above[i]  # type: ignore[index]
    chain, j = set(), g.support
    while j is not None:
        chain.add(j)
        j = sup[j][0]
    m = block.mass_kg
    margin = np.full(len(uv), np.inf)
    for i in range(observed.n_blocks):
        load = sorted(above[i])
        mass = masses[load].sum()
        com = np.average(poses[load, :2], axis=0, weights=masses[load])
        s = sup[i][0]
        region = corners[i] if s is None else geometry.polygon_clip(corners[i], corners[s])
        pts = (mass * com[None, :] + m * p) / (mass + m) if i in chain else np.broadcast_to(com, (len(uv), 2))
        margin = np.minimum(margin, geometry.signed_distance_inside(np.ascontiguousarray(pts), region))
    q = geometry.apply_yaw(np.array(block.orientation_xyzw), np.array(g.frame_yaw))
    axes = geometry.footprint_axes(np.array(block.size_m), q)
    c, s_ = math.cos(g.frame_yaw), math.sin(g.frame_yaw)
    u_hat, v_hat = np.array([c, s_]), np.array([-s_, c])
    bu = float(np.abs(axes @ u_hat).sum())
    bv = float(np.abs(axes @ v_hat).sum())
    hu, hv = g.half_extents
    own = np.minimum.reduce([np.full(len(uv), bu), hu - np.abs(uv[:, 0]), np.full(len(uv), bv), hv - np.abs(uv[:, 1])])
    return np.minimum(margin, own)


def com_choice(observed: Tower, block: Block, resolution: int = 41, refine: int = 2) -> tuple[float, float]:
    """The static centre-of-mass correction: (u, v) on the top face maximising the smallest static margin.

    The margin is the static rule's (:func:`com_margins`): the combined COM of the blocks above each interface
    inside its contact region. Grid search over the face, then ``refine`` finer searches around the best;
    ties: nearest the face centre.
    """
    g = support_grid(observed, block)
    hu, hv = g.half_extents
    centre_uv, span = np.zeros(2), np.array([hu, hv])
    best_uv = np.zeros(2)
    for _ in range(1 + refine):
        us = np.clip(centre_uv[0] + np.linspace(-span[0], span[0], resolution), -hu, hu)
        vs = np.clip(centre_uv[1] + np.linspace(-span[1], span[1], resolution), -hv, hv)
        uv = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 2)
        margins = com_margins(observed, block, uv)
        top = np.flatnonzero(margins >= margins.max() - 1e-12)
        best_uv = uv[top[np.argmin(np.linalg.norm(uv[top], axis=1))]]
        centre_uv, span = best_uv, span * 2.0 / (resolution - 1)
    return float(best_uv[0]), float(best_uv[1])


def placed_at(observed: Tower, block: Block, uv: tuple[float, float]) -> Tower:
    """The believed tower with the block at (u, v) on the top face, aligned with the support, resting on it."""
    g = support_grid(observed, block)
    q = geometry.apply_yaw(np.array(block.orientation_xyzw), np.array(g.frame_yaw))
    xy = _frame_xy(g, np.array(uv))[0]
    top = observed.poses[g.support, 2] + float(geometry.half_height(observed.sizes[g.support], observed.poses[g.support, 3:7]))
    z = top + float(geometry.half_height(np.array(block.size_m), q))
    return observed.with_block(block.with_pose(np.array([xy[0], xy[1], z, *q])))


def random_choice(cfg: EvalConfig, observed: Tower, block: Block, e: int, t: int) -> tuple[float, float]:
    """A uniformly random position of the block's centre on the top face (stream keyed by episode and step)."""
    g = support_grid(observed, block)
    a = _u(cfg, RANDOM_STREAM, e * STEP_STRIDE + t, 2)
    hu, hv = g.half_extents
    return float((2 * a[0] - 1) * hu), float((2 * a[1] - 1) * hv)
