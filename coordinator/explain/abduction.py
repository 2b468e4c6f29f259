"""Abduction: the exogenous draws of an episode by sample index, and what is consistent with the evidence.

Sample k draws the sensor offsets Ws (true tower minus observation, one row per
block) from the sensor stream and the actuation noise Wa from the actuation
stream at index k (stackcause/noise.py), so sample k is the same whoever
simulates it. A logged release pose is used exactly: Wa is drawn from its
Gaussian posterior given the log (pinned when the log is exact), which costs no
rejected samples. The rest of the evidence (the outcome, observed final poses,
the tower standing before the placement) is applied by rejection:
:func:`consistent` says which factual worlds reproduce it.
"""

from __future__ import annotations

import math

import numpy as np

from stackcause.errors import ContradictoryEvidence
from stackcause.noise import ACTUATION_STREAM, SENSOR_STREAM, normals

from ..episodes import Episode, FinalPoseEvidence

RELEASE_MAX_SD = 8.0
"""A logged release further than this many standard deviations from the command is contradictory."""


class ExogenousDraws:
    """Ws and Wa of an episode's samples (posterior given a logged release) and of prior worlds."""

    def __init__(self, ep: Episode, seed: int):
        self.ep = ep
        self.seed = seed
        self.n = ep.tower.n_blocks
        self.command = np.array(ep.action, dtype=float)
        self.release = release_posterior(ep, self.command)

    def sensor_offsets(self, g: np.ndarray) -> np.ndarray:
        """(N, n, 3): true state minus observation, S0 = z0 + Ws offsets."""
        return self.ep.sensor_noise.draw(self.seed, SENSOR_STREAM, np.asarray(g), self.n)

    def actuation(self, g: np.ndarray, posterior: bool) -> np.ndarray:
        """(N, 3) actuation noise; from its posterior given the logged release for the episode's samples."""
        eps = normals(self.seed, ACTUATION_STREAM, np.asarray(g), 3)
        if posterior and self.release is not None:
            mean, sd = self.release
            return mean[None] + eps * sd[None]
        return eps * self.ep.actuation_noise.sigmas[None]

    @property
    def actuation_pinned_at_zero(self) -> bool:
        """No actuation noise, or a log that pins it at zero: Wa = 0 in every sample."""
        ep = self.ep
        if self.release is None:
            return ep.actuation_noise.is_zero
        mean, sd = self.release
        return not np.any(mean) and not np.any(sd)


def release_posterior(ep: Episode, command: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Mean and sd of Wa given the logged release (Gaussian prior, Gaussian log error), or None without a log.

    A log the model cannot produce (off the command on an axis where noise and log
    are exact, or beyond :data:`RELEASE_MAX_SD` standard deviations) is
    :class:`ContradictoryEvidence` before any rollout."""
    rel = ep.release
    if rel is None:
        return None
    r = np.array([rel.x_m, rel.y_m, rel.yaw_rad]) - command
    r[2] = (r[2] + math.pi) % (2 * math.pi) - math.pi
    prior = ep.actuation_noise.sigmas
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


def consistent(fell: np.ndarray, observed_fell: bool, stood_before: np.ndarray,
               final_poses: np.ndarray | None, evidence: FinalPoseEvidence | None) -> np.ndarray:
    """Indices of the factual worlds that reproduce the evidence: the outcome, the tower standing before the
    placement, and (if observed) every listed block's final position within the tolerance."""
    ok = (np.asarray(fell) == observed_fell) & np.asarray(stood_before, dtype=bool)
    if evidence is not None:
        assert final_poses is not None
        for i, xyz in evidence.positions:
            ok &= np.linalg.norm(final_poses[:, i, :3] - np.array(xyz)[None], axis=1) <= evidence.tolerance_m
    return np.flatnonzero(ok)
