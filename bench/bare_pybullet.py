"""The same PyBullet rollouts as the plugin, in the plainest possible loop.

``bare_rollouts`` builds each world with the plugin's own helpers
(``stackcause.plugins.pybullet_engine.build_world``, same solver settings) and applies the
same "fell" / "stood" / horizon rule on the same check schedule, but skips
everything the plugin adds on top: input validation, the outcome record,
max displacement and tilt, the post-fall grace period, final poses. Its
``fell`` column must equal the plugin's, so a benchmark can time both and report
the plugin's overhead as a ratio::

    python bench/bare_pybullet.py          # prints rollouts/s for both and the ratio
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stackcause.plugins.pybullet_engine import CheckSchedule, EngineSettings, RolloutPlan, build_world, pb  # noqa: E402
from stackcause.physics import Scene, SimSettings  # noqa: E402

_CLIENT: int | None = None


def _client() -> int:
    global _CLIENT
    if _CLIENT is None:
        _CLIENT = pb.connect(pb.DIRECT)
    return _CLIENT


def bare_rollouts(
    scene: Scene, poses: np.ndarray, settings: SimSettings, engine: EngineSettings | None = None
) -> np.ndarray:
    """``fell`` (R,) bool for each initial pose, with the plugin's physics and rule."""
    engine = engine or EngineSettings()
    client = _client()
    plan = RolloutPlan.for_scene(scene)
    sched = CheckSchedule.make(engine.timestep_s, settings)
    poses = np.asarray(poses, dtype=np.float64)
    fell = np.zeros(poses.shape[0], dtype=bool)
    cos_half = math.cos(math.radians(settings.fall_tilt_deg) / 2.0)
    d2_max = settings.fall_displacement_m**2
    v2_max = settings.rest_linear_speed_m_s**2
    w2_max = settings.rest_angular_speed_rad_s**2
    for r in range(poses.shape[0]):
        ids = build_world(client, plan, poses[r], engine)
        init = poses[r].tolist()
        rest_run = 0
        j = 0
        while True:
            for _ in range(sched.step_counts[j]):
                pb.stepSimulation(physicsClientId=client)
            crossed = False
            for b, q0 in zip(ids, init):
                pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=client)
                d2 = (pos[0] - q0[0]) ** 2 + (pos[1] - q0[1]) ** 2 + (pos[2] - q0[2]) ** 2
                dot = abs(orn[0] * q0[3] + orn[1] * q0[4] + orn[2] * q0[5] + orn[3] * q0[6])
                if d2 > d2_max or dot < cos_half:
                    crossed = True
            if crossed:
                fell[r] = True
                break
            if j >= sched.velocity_from:
                still = True
                for b in ids:
                    v, w = pb.getBaseVelocity(b, physicsClientId=client)
                    if v[0] ** 2 + v[1] ** 2 + v[2] ** 2 >= v2_max or w[0] ** 2 + w[1] ** 2 + w[2] ** 2 >= w2_max:
                        still = False
                rest_run = rest_run + 1 if still else 0
                if j >= sched.settle_index and rest_run >= sched.rest_checks:
                    break
            if j >= sched.horizon_index:
                break
            j += 1
    return fell


def _demo() -> None:
    from stackcause.plugins.pybullet_engine import PybulletBackend
    from stackcause.physics import BlockBody

    rng = np.random.default_rng(0)
    settings = SimSettings()
    print(f"{'blocks':>6} {'plugin/s':>9} {'bare/s':>8} {'overhead':>8}")
    with PybulletBackend() as backend:
        for n in (2, 3, 5, 10):
            scene = Scene(tuple(BlockBody(f"b{i}", (0.05, 0.05, 0.05), 0.1, 0.5) for i in range(n)))
            poses = np.zeros((30, n, 7))
            poses[:, :, :2] = rng.normal(0.0, 0.002, size=(30, n, 2))
            poses[:, :, 2] = 0.025 + 0.05 * np.arange(n)
            poses[:, :, 6] = 1.0
            t0 = time.process_time()
            plugin_fell = backend.simulate(scene, poses, settings).fell
            t1 = time.process_time()
            bare_fell = bare_rollouts(scene, poses, settings)
            t2 = time.process_time()
            assert np.array_equal(plugin_fell, bare_fell), "plugin and bare loop disagree"
            print(f"{n:>6} {30 / (t1 - t0):>9.1f} {30 / (t2 - t1):>8.1f} {(t1 - t0) / (t2 - t1):>8.3f}")


if __name__ == "__main__":
    _demo()
