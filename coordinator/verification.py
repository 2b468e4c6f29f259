"""Result checks: is a worker's result well formed, and do two results agree? (pure)

A job's rollouts are deterministic for one engine and its settings
(:class:`stackcause.physics.PhysicsBackend` contract: a fresh state per
rollout), so two honest workers running the same job on the same engine build
return the same bytes. The dispatcher re-runs a secret, seeded fraction of jobs
on a second worker and compares (``exact``: every array bit for bit; ``labels``:
only the per-rollout outcome labels ``fell`` and ``block_fell``, for farms that
mix engine builds or CPU families, where floating-point results may differ in
the last bits). On a mismatch a third worker decides by majority.
"""

from __future__ import annotations

import hashlib
from typing import Mapping

import numpy as np

from stackcause.physics import POSE_WIDTH, RolloutOutcomes

from .plans import RolloutJob

COMPARE_MODES = ("exact", "labels")


def selected(secret: int, job_id: str, fraction: float) -> bool:
    """Whether job ``job_id`` is re-run for verification: a keyed hash, so a worker cannot tell which are."""
    if fraction <= 0.0:
        return False
    if fraction >= 1.0:
        return True
    digest = hashlib.blake2b(job_id.encode(), key=secret.to_bytes(16, "little", signed=False), digest_size=8).digest()
    return int.from_bytes(digest, "little") < fraction * 2.0**64


def malformed(outcomes: RolloutOutcomes, job: RolloutJob) -> str | None:
    """What is wrong with a result's shape for this job, or None if it fits."""
    r, n = job.rollouts, job.scene.n_blocks
    expect = {"fell": (r,), "block_fell": (r, n), "max_displacement_m": (r,), "max_tilt_deg": (r,), "sim_time_s": (r,)}
    for name, shape in expect.items():
        got = getattr(outcomes, name, None)
        if not isinstance(got, np.ndarray) or got.shape != shape:
            return f"{name} has shape {getattr(got, 'shape', None)}, expected {shape}"
    if job.settings.record_final_poses:
        if outcomes.final_poses is None or outcomes.final_poses.shape != (r, n, POSE_WIDTH):
            got = None if outcomes.final_poses is None else outcomes.final_poses.shape
            return f"final_poses has shape {got}, expected {(r, n, POSE_WIDTH)}"
    return None


def _bits(a: np.ndarray | None) -> bytes | None:
    return None if a is None else np.ascontiguousarray(a).tobytes()


def same(a: RolloutOutcomes, b: RolloutOutcomes, compare: str = "exact") -> bool:
    """Do two results of one job agree (``compare``: exact or labels)?"""
    if not (np.array_equal(a.fell, b.fell) and np.array_equal(a.block_fell, b.block_fell)):
        return False
    if compare == "labels":
        return True
    return all(_bits(getattr(a, f)) == _bits(getattr(b, f))
               for f in ("max_displacement_m", "max_tilt_deg", "sim_time_s", "final_poses"))


def groups(results: Mapping[str, RolloutOutcomes], compare: str = "exact") -> list[list[str]]:
    """Workers grouped by identical results, largest group first (ties: in the order the results came)."""
    out: list[list[str]] = []
    for worker, outcomes in results.items():
        for group in out:
            if same(results[group[0]], outcomes, compare):
                group.append(worker)
                break
        else:
            out.append([worker])
    return sorted(out, key=len, reverse=True)


def content_key(job: RolloutJob) -> tuple:
    """Identifies a job by what it simulates (scene, settings, poses, physical parameters), so a rebuilt plan's
    identical job is found."""
    poses = np.ascontiguousarray(job.poses, dtype="<f8")
    digest = hashlib.blake2b(poses.tobytes(), digest_size=16)
    if job.parameters is not None:
        for name in job.parameters.FIELDS:
            value = getattr(job.parameters, name)
            digest.update(name.encode() + (b"-" if value is None else np.ascontiguousarray(value, dtype="<f8").tobytes()))
    return job.scene, job.settings, poses.shape, digest.digest()
