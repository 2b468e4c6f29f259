"""The engines' former per-check code paths, kept as references for tests and bench/bench_engines.py.

``ReferenceTermination`` is MuJoCo's termination rule as it was before issue 15 made the check lean
(plugins/mujoco_engine.py ``Termination``): the same rule, one numpy expression per quantity, every
per-rollout array gathered and scattered by ``ids`` at every check; ``reference_snap_to_contact`` is its
snapping with one numpy pass per pair of blocks. PyBullet's former path is one
``stepSimulation`` call per step (plugins/pybullet_engine.py now steps the steps between two checks in
one call where that is exact). ``reference_path()`` runs both backends on their former paths.
tests/test_engine_fast_paths.py holds the new code to these bit for bit.
"""

from __future__ import annotations

import contextlib
import math
from typing import Iterator

import numpy as np

from stackcause.plugins import mujoco_engine, pybullet_engine
from stackcause.plugins.mujoco_engine import RolloutOutcomes, SimSettings, qpos_to_poses


def tilt_rad(quat0: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Rotation angle between MuJoCo quaternions [w x y z] (..., 4), in radians.

    Taken from the relative rotation conj(q0) * q with atan2, which stays
    accurate for tiny angles where acos(|q0 . q|) loses half the digits.
    """
    w0, v0 = quat0[..., 0], quat0[..., 1:4]
    w1, v1 = quat[..., 0], quat[..., 1:4]
    w = w0 * w1 + np.sum(v0 * v1, axis=-1)
    v = w0[..., None] * v1 - w1[..., None] * v0 - np.cross(v0, v1)
    return 2.0 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w))


def _steps(seconds: float, timestep_s: float) -> int:
    # the first whole step at or after `seconds`, forgiving float noise in seconds / dt
    return int(math.ceil(seconds / timestep_s - 1e-9))


class ReferenceTermination:
    """The termination rule of :class:`SimSettings` over a batch of rollouts.

    A vectorised state machine. Check j (j = 1, 2, ...) comes after
    :meth:`steps_at` (j) steps, ``ceil(j * check_interval_s / timestep_s)`` (one
    step per check if the interval is shorter than a step), so checks stay on the
    nominal grid; time is kept in whole steps, so every driver checks at exactly
    the same instants. :meth:`check` takes the state of rollouts ``ids`` at check
    j and says which of them are now finished. After a fall a rollout runs on to
    the first check at least ``fall_grace_s`` later, even past ``horizon_s``.
    """

    def __init__(self, qpos0: np.ndarray, n_blocks: int, settings: SimSettings, timestep_s: float):
        rollouts = qpos0.shape[0]
        self.n = n_blocks
        self.settings = settings
        self.dt = timestep_s
        self.settle_steps = _steps(settings.settle_time_s, timestep_s)
        self.horizon_steps = _steps(settings.horizon_s, timestep_s)
        self.grace_steps = _steps(settings.fall_grace_s, timestep_s)
        self.max_tilt_rad = math.radians(settings.fall_tilt_deg)
        q0 = qpos0.reshape(rollouts, n_blocks, 7)
        self.pos0 = q0[..., 0:3].copy()
        self.quat0 = q0[..., 3:7].copy()
        self.fell = np.zeros(rollouts, dtype=bool)
        self.fall_step = np.full(rollouts, -1, dtype=np.int64)
        self.slow_checks = np.zeros(rollouts, dtype=np.int64)
        self.run_tilt = np.zeros((rollouts, n_blocks))  # each block's tilt at the first check of its quiet run
        self.growth_rad = math.radians(settings.rest_tilt_growth_deg)
        self.end_step = np.zeros(rollouts, dtype=np.int64)
        self.block_fell = np.zeros((rollouts, n_blocks), dtype=bool)
        self.max_disp = np.zeros(rollouts)
        self.max_tilt = np.zeros(rollouts)
        self.final_qpos = qpos0.copy()

    def steps_at(self, check: int) -> int:
        """Steps from the start to check number ``check`` (1-based)."""
        ratio = self.settings.check_interval_s / self.dt
        return check if ratio <= 1 else int(math.ceil(check * ratio - 1e-9))

    def steps_before(self, check: int) -> int:
        """Steps between check ``check - 1`` and check ``check``."""
        return self.steps_at(check) - self.steps_at(check - 1)

    def check(self, ids: np.ndarray, check: int, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Rollouts ``ids`` at check number ``check``: return the mask of those now finished."""
        s = self.settings
        step = self.steps_at(check)
        q = qpos.reshape(len(ids), self.n, 7)
        v = qvel.reshape(len(ids), self.n, 6)
        disp = np.linalg.norm(q[..., 0:3] - self.pos0[ids], axis=-1)
        tilt = tilt_rad(self.quat0[ids], q[..., 3:7])
        over = (disp > s.fall_displacement_m) | (tilt > self.max_tilt_rad)
        self.max_disp[ids] = np.maximum(self.max_disp[ids], disp.max(axis=1))
        self.max_tilt[ids] = np.maximum(self.max_tilt[ids], tilt.max(axis=1))

        falling = self.fell[ids]
        newly = ~falling & over.any(axis=1)
        self.fell[ids[newly]] = True
        self.fall_step[ids[newly]] = step
        self.block_fell[ids[newly]] = over[newly]  # the blocks that made it fall
        falling |= newly

        slow = (np.linalg.norm(v[..., 0:3], axis=-1) < s.rest_linear_speed_m_s) & (
            np.linalg.norm(v[..., 3:6], axis=-1) < s.rest_angular_speed_rad_s
        )
        quiet = slow.all(axis=1)
        run_tilt = self.run_tilt[ids]
        starting = quiet & (self.slow_checks[ids] == 0)
        run_tilt[starting] = tilt[starting]
        turning = quiet & ~starting & ((tilt - run_tilt) > self.growth_rad).any(axis=1)
        run_tilt[turning] = tilt[turning]  # still turning: the quiet run starts again here
        self.run_tilt[ids] = run_tilt
        slow_checks = np.where(quiet, np.where(turning, 1, self.slow_checks[ids] + 1), 0)
        self.slow_checks[ids] = slow_checks

        stood = ~falling & (
            ((step >= self.settle_steps) & (slow_checks >= s.rest_checks)) | (step >= self.horizon_steps)
        )
        grace_over = falling & (step >= self.fall_step[ids] + self.grace_steps)
        done = stood | grace_over
        self.end_step[ids[stood]] = step
        self.end_step[ids[grace_over]] = self.fall_step[ids[grace_over]]
        self.block_fell[ids[grace_over]] |= over[grace_over]  # ... and those the collapse carried
        self.final_qpos[ids[done]] = qpos[done]
        return done

    def outcomes(self, record_final_poses: bool) -> RolloutOutcomes:
        return RolloutOutcomes(
            fell=self.fell.copy(),
            block_fell=self.block_fell.copy(),
            max_displacement_m=self.max_disp.copy(),
            max_tilt_deg=np.degrees(self.max_tilt),
            sim_time_s=self.end_step * self.dt,
            final_poses=qpos_to_poses(self.final_qpos, self.n) if record_final_poses else None,
        )


def reference_snap_to_contact(scene, poses: np.ndarray, tilt_deg: float, gap_m: float) -> np.ndarray:
    """MuJoCo's snapping before issue 15: each block below checked in its own numpy pass."""
    from stackcause.conditioning import lay_flat
    from stackcause.geometry import OVERLAP_EPS_M, footprint_axes, half_height, pairwise_overlap_depth

    sizes = np.array([b.size_m for b in scene.bodies], dtype=float)
    out = poses.copy()
    if tilt_deg > 0:
        flat, angle = lay_flat(poses[..., 3:7])
        small = (angle > 0) & (angle < math.radians(tilt_deg))
        if small.any():
            out[..., 3:7] = np.where(small[..., None], flat, poses[..., 3:7])
    if gap_m <= 0:
        return out
    hz = half_height(sizes[None], out[..., 3:7])  # (R, n)
    hz_seen = half_height(sizes[None], poses[..., 3:7])
    axes = footprint_axes(sizes[None], out[..., 3:7])
    top = np.zeros(hz.shape)  # after snapping
    overlap = pairwise_overlap_depth(out[..., :2], axes) > OVERLAP_EPS_M  # every pair in one call
    for i in range(scene.n_blocks):
        bottom = poses[:, i, 2] - hz_seen[:, i]
        base = np.where(np.abs(bottom) <= gap_m, 0.0, -np.inf)
        for j in range(i):
            touching = (np.abs(poses[:, j, 2] + hz_seen[:, j] - bottom) <= gap_m) & overlap[:, i, j]
            base = np.where(touching, np.maximum(base, top[:, j]), base)
        near = np.isfinite(base)
        out[:, i, 2] = np.where(near, base + hz[:, i], out[:, i, 2])
        top[:, i] = out[:, i, 2] + hz[:, i]
    return out


@contextlib.contextmanager
def reference_path() -> Iterator[None]:
    """Inside the block MuJoCo backends check with :class:`ReferenceTermination` and snap with
    :func:`reference_snap_to_contact`, and PyBullet backends make
    one stepSimulation call per step (process-wide, not thread-safe)."""
    saved = mujoco_engine.Termination, mujoco_engine.snap_to_contact, pybullet_engine.STEP_BETWEEN_CHECKS_IN_ONE_CALL
    mujoco_engine.Termination = ReferenceTermination
    mujoco_engine.snap_to_contact = reference_snap_to_contact
    pybullet_engine.STEP_BETWEEN_CHECKS_IN_ONE_CALL = False
    try:
        yield
    finally:
        (mujoco_engine.Termination, mujoco_engine.snap_to_contact,
         pybullet_engine.STEP_BETWEEN_CHECKS_IN_ONE_CALL) = saved
