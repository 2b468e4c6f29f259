"""The structural causal model of one episode: exogenous draws -> world poses under interventions.

Pure functions over arrays: no jobs, no outcomes. :class:`Model` turns sample
indices into the initial poses of a world (factual, or with one explanation
variable at a given deviation from its contrast value).
"""

from __future__ import annotations

import math

import numpy as np

from stackcause import geometry
from stackcause.errors import ContradictoryEvidence
from stackcause.noise import ACTUATION_STREAM, SENSOR_STREAM, normals, perturb_poses
from stackcause.physics import BlockBody, Scene
from stackcause.tower import Tower

from ..episodes import Episode

RELEASE_MAX_SD = 8.0
"""A logged release further than this many standard deviations from the command is contradictory."""


def supports_of(tower: Tower) -> list[list[int]]:
    """For each block, the blocks it rests on (empty: the table)."""
    sizes, poses = tower.sizes, tower.poses
    hz = geometry.half_height(sizes, poses[:, 3:7])
    axes = geometry.footprint_axes(sizes, poses[:, 3:7])
    bottom, top = poses[:, 2] - hz, poses[:, 2] + hz
    out: list[list[int]] = []
    for i in range(tower.n_blocks):
        under = []
        for j in range(i):
            depth = float(geometry.footprint_overlap_depth(poses[i, :2], axes[i], poses[j, :2], axes[j]))
            if depth > geometry.OVERLAP_EPS_M and abs(top[j] - bottom[i]) < 3e-3:
                under.append(j)
        out.append(under)
    return out


def support_block(tower: Tower, xy: tuple[float, float]) -> int:
    """The block the command is placed on: the highest one whose footprint contains it (else the topmost)."""
    axes = geometry.footprint_axes(tower.sizes, tower.poses[:, 3:7])
    corners = geometry.footprint_corners(tower.poses[:, :2], axes)
    hz = geometry.half_height(tower.sizes, tower.poses[:, 3:7])
    tops = tower.poses[:, 2] + hz
    best, best_top = int(np.argmax(tops)), -np.inf
    for i in range(tower.n_blocks):
        if geometry.signed_distance_inside(np.array(xy), corners[i]) >= 0 and tops[i] > best_top:
            best, best_top = i, tops[i]
    return best


def variable_names(ep: Episode) -> list[str]:
    names = ["actuation", "sensor", "action"]
    for i, under in enumerate(supports_of(ep.tower)):
        if under:
            names.append(f"block:{ep.tower.blocks[i].name}")
    return names


class Model:
    """The SCM of one episode: exogenous draws by sample index, and world poses under interventions.

    A variable's *deviation* is its value relative to its contrast value, an
    ``(N, 3)`` array of (dx, dy, dyaw): the actuation noise; the misperception
    of the supporting block (truth minus belief); the command minus the centred
    command; a block's offset from centred over its supports.
    """

    def __init__(self, ep: Episode, seed: int):
        self.ep = ep
        self.seed = seed
        tower = ep.tower
        self.n = tower.n_blocks
        self.z0 = tower.poses
        self.sizes = np.vstack([tower.sizes, np.array(ep.block.size_m)[None]])
        self.scene = Scene(tower.scene.bodies + (BlockBody(ep.block.name, ep.block.size_m, ep.block.mass_kg, ep.block.friction),))
        self.command = np.array(ep.action, dtype=float)
        self.support = support_block(tower, ep.action[:2])
        self.centred = np.array([self.z0[self.support, 0], self.z0[self.support, 1], ep.action[2]])
        self.supports = supports_of(tower)
        self.block_vars = {f"block:{tower.blocks[i].name}": i for i, u in enumerate(self.supports) if u}
        self._release = self._release_posterior()

    # exogenous draws

    def sensor_offsets(self, g: np.ndarray) -> np.ndarray:
        """(N, n, 3): true state minus observation, S0 = z0 + Ws offsets."""
        return self.ep.sensor_noise.draw(self.seed, SENSOR_STREAM, g, self.n)

    def actuation(self, g: np.ndarray, posterior: bool) -> np.ndarray:
        """(N, 3) actuation noise; from its posterior given the logged release for the episode's samples."""
        eps = normals(self.seed, ACTUATION_STREAM, g, 3)
        if posterior and self._release is not None:
            mean, sd = self._release
            return mean[None] + eps * sd[None]
        return eps * self.ep.actuation_noise.sigmas[None]

    def _release_posterior(self) -> tuple[np.ndarray, np.ndarray] | None:
        rel = self.ep.release
        if rel is None:
            return None
        r = np.array([rel.x_m, rel.y_m, rel.yaw_rad]) - self.command
        r[2] = (r[2] + math.pi) % (2 * math.pi) - math.pi
        prior = self.ep.actuation_noise.sigmas
        log = np.array([rel.sigma_m, rel.sigma_m, rel.sigma_yaw_rad])
        total = np.sqrt(prior**2 + log**2)
        for k, axis in enumerate(("x", "y", "yaw")):
            if total[k] == 0:
                if abs(r[k]) > 1e-9:
                    raise ContradictoryEvidence(
                        f"the logged release differs from the command by {r[k]:.4g} in {axis}, but the actuation "
                        "noise and the log are both exact on that axis: zero probability",
                        field="episode.evidence.release_pose")
            elif abs(r[k]) > RELEASE_MAX_SD * total[k]:
                raise ContradictoryEvidence(
                    f"the logged release is {abs(r[k]) / total[k]:.1f} standard deviations from the command in {axis} "
                    f"(more than {RELEASE_MAX_SD:g}): the evidence has (practically) zero probability under the model",
                    field="episode.evidence.release_pose")
        with np.errstate(invalid="ignore", divide="ignore"):
            gain = np.where(total > 0, prior**2 / np.where(total > 0, total**2, 1.0), 0.0)
            sd = np.where(total > 0, prior * log / np.where(total > 0, total, 1.0), 0.0)
        return gain * r, sd

    # deviations (abducted values relative to nominal)

    def deviation(self, var: str, ws: np.ndarray, wa: np.ndarray) -> np.ndarray:
        N = ws.shape[0]
        if var == "actuation":
            return wa.copy()
        if var == "sensor":
            return ws[:, self.support, :].copy()
        if var == "action":
            return np.broadcast_to(self.command - self.centred, (N, 3)).copy()
        i = self.block_vars[var]
        truth = self.z0[None, :, :2] + ws[..., :2]
        dev = np.zeros((N, 3))
        dev[:, :2] = truth[:, i] - truth[:, self.supports[i]].mean(axis=1)
        return dev

    def trivial(self, var: str) -> bool:
        """True when the variable sits at its contrast value in every sample: Y_x' = Y_x exactly."""
        ep = self.ep
        if var == "actuation":
            return ep.actuation_noise.is_zero and (self._release is None or not np.any(self._release[0]))
        if var == "sensor":
            return ep.sensor_noise.is_zero
        if var == "action":
            return not np.any(self.command - self.centred)
        return False

    # worlds

    def poses(self, g: np.ndarray, *, posterior: bool, var: str | None = None, value: np.ndarray | None = None,
              action: np.ndarray | None = None) -> np.ndarray:
        """Initial poses ``(N, n + 1, 7)`` of the worlds of samples ``g``, with ``var`` set to deviation ``value``."""
        g = np.asarray(g)
        ws = self.sensor_offsets(g)
        wa = self.actuation(g, posterior)
        N = len(g)
        truth = perturb_poses(np.broadcast_to(self.z0, (N,) + self.z0.shape), ws)
        command = np.broadcast_to(self.command if action is None else action, (N, 3)).copy()
        misperception = ws[:, self.support, :]
        if var == "actuation":
            wa = value
        elif var == "action":
            command = self.centred[None] + value
        elif var == "sensor":
            misperception = value
        elif var is not None:
            i = self.block_vars[var]
            truth[:, i, :2] = truth[:, self.supports[i], :2].mean(axis=1) + value[:, :2]
        # Re-plan: the command is kept relative to the perceived support; the belief
        # of the support is truth minus misperception (= z0 in the factual world).
        belief_shift = ws[:, self.support, :] - misperception
        rel = command[:, :2] - self.z0[self.support, :2][None]
        c, s = np.cos(belief_shift[:, 2]), np.sin(belief_shift[:, 2])
        command[:, 0] = self.z0[self.support, 0] + belief_shift[:, 0] + c * rel[:, 0] - s * rel[:, 1]
        command[:, 1] = self.z0[self.support, 1] + belief_shift[:, 1] + s * rel[:, 0] + c * rel[:, 1]
        command[:, 2] += belief_shift[:, 2]
        placed = np.zeros((N, 1, 7))
        placed[:, 0, 0] = command[:, 0] + wa[:, 0]
        placed[:, 0, 1] = command[:, 1] + wa[:, 1]
        placed[:, 0, 3:7] = geometry.yaw_quat(command[:, 2] + wa[:, 2])
        world = geometry.settle_heights(self.sizes, np.concatenate([truth, placed], axis=1))
        # A release that misses the tower drops from the height of its support's top, as it would.
        hz = geometry.half_height(self.sizes, world[..., 3:7])
        support_top = world[:, self.support, 2] + hz[:, self.support]
        world[:, -1, 2] = np.maximum(world[:, -1, 2], support_top + hz[:, -1])
        return world

    def tower_poses(self, g: np.ndarray) -> np.ndarray:
        """``(N, n, 7)``: the true tower S0 of samples ``g`` alone, before the placement (settled)."""
        g = np.asarray(g)
        truth = perturb_poses(np.broadcast_to(self.z0, (len(g),) + self.z0.shape), self.sensor_offsets(g))
        return geometry.settle_heights(self.sizes[: self.n], truth)

    def deviations(self, var: str, g: np.ndarray, posterior: bool) -> np.ndarray:
        g = np.asarray(g)
        return self.deviation(var, self.sensor_offsets(g), self.actuation(g, posterior))

    def grid(self, points: int) -> list[np.ndarray]:
        """Commands on a points x points grid around the command, on the perceived support's top face."""
        if points <= 0:
            return []
        tower = self.ep.tower
        axes = geometry.footprint_axes(tower.sizes[self.support], tower.poses[self.support, 3:7])
        corners = geometry.footprint_corners(tower.poses[self.support, :2], axes)
        half = float(np.min(np.linalg.norm(axes, axis=-1)))
        step = half / 5.0
        offsets = (np.arange(points) - (points - 1) / 2) * step
        out = [self.command.copy()]
        for dy in offsets:
            for dx in offsets:
                if dx == 0 and dy == 0:
                    continue
                cand = self.command + np.array([dx, dy, 0.0])
                if geometry.signed_distance_inside(cand[:2], corners) >= 0:
                    out.append(cand)
        return out

