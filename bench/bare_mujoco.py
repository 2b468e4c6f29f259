"""The same MuJoCo rollouts as the plugin, in the plainest possible loop.

``bare_rollouts`` compiles each scene with the plugin's own model builder
(``stackcause.plugins.mujoco_engine.compile_scene``: same MJCF, same solver and contact
settings) and applies the same "fell" / "stood" / horizon rule on the same check
schedule, one rollout at a time with ``mj_step`` and plain Python arithmetic. It
skips everything the plugin adds on top: input validation, batched stepping,
the outcome record, max displacement and tilt, the post-fall grace period and
final poses. Its ``fell`` column must equal the plugin's, so a benchmark can time
both and report the plugin's overhead (or gain) as a ratio::

    python bench/bare_mujoco.py          # prints rollouts/s for both and the ratio
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mujoco  # noqa: E402

from stackcause.plugins.mujoco_engine import compile_scene, parse_options, poses_to_qpos, up_axes_of  # noqa: E402
from stackcause.physics import Scene, SimSettings  # noqa: E402


def bare_rollouts(
    scene: Scene, poses: np.ndarray, settings: SimSettings, options: dict[str, Any] | None = None
) -> np.ndarray:
    """``fell`` (R,) bool for each initial pose, with the plugin's physics and rule.

    ``options`` are MuJoCo backend options (the plugin's defaults if None).
    """
    engine = parse_options(**(options or {}))
    dt = engine.timestep_s
    poses = np.asarray(poses, dtype=np.float64)
    qpos0 = poses_to_qpos(poses)
    axes = up_axes_of(poses)
    n = scene.n_blocks
    ratio = settings.check_interval_s / dt

    def steps_at(j: int) -> int:
        return j if ratio <= 1 else math.ceil(j * ratio - 1e-9)

    settle = math.ceil(settings.settle_time_s / dt - 1e-9)
    horizon = math.ceil(settings.horizon_s / dt - 1e-9)
    cos_half = math.cos(math.radians(settings.fall_tilt_deg) / 2)
    d2_max = settings.fall_displacement_m**2
    v2_max = settings.rest_linear_speed_m_s**2
    w2_max = settings.rest_angular_speed_rad_s**2

    models: dict[tuple[int, ...], mujoco.MjModel] = {}
    fell = np.zeros(poses.shape[0], dtype=bool)
    for r in range(poses.shape[0]):
        key = tuple(int(a) for a in axes[r])
        if key not in models:
            models[key] = compile_scene(scene, engine, key)
        model = models[key]
        data = mujoco.MjData(model)
        data.qpos[:] = qpos0[r]
        init = qpos0[r].reshape(n, 7)
        quiet = 0
        j = 0
        while True:
            j += 1
            for _ in range(steps_at(j) - steps_at(j - 1)):
                mujoco.mj_step(model, data)
            q = data.qpos.reshape(n, 7)
            crossed = False
            for b in range(n):
                d = q[b, 0:3] - init[b, 0:3]
                dot = abs(float(np.dot(q[b, 3:7], init[b, 3:7])))
                if float(d @ d) > d2_max or dot < cos_half:
                    crossed = True
            if crossed:
                fell[r] = True
                break
            v = data.qvel.reshape(n, 6)
            still = all(
                float(v[b, 0:3] @ v[b, 0:3]) < v2_max and float(v[b, 3:6] @ v[b, 3:6]) < w2_max for b in range(n)
            )
            quiet = quiet + 1 if still else 0
            step = steps_at(j)
            if (step >= settle and quiet >= settings.rest_checks) or step >= horizon:
                break
    return fell


def _demo() -> None:
    from stackcause.plugins.mujoco_engine import MujocoBackend
    from stackcause.physics import BlockBody

    rng = np.random.default_rng(0)
    settings = SimSettings()
    rollouts = 64
    print(f"{'blocks':>6} {'plugin/s':>9} {'bare/s':>8} {'plugin/bare time':>16}")
    with MujocoBackend() as backend:
        for n in (2, 3, 5, 10):
            scene = Scene(tuple(BlockBody(f"b{i}", (0.05, 0.05, 0.05), 0.1, 0.5) for i in range(n)))
            poses = np.zeros((rollouts, n, 7))
            poses[:, :, :2] = rng.normal(0.0, 0.002, size=(rollouts, n, 2))
            poses[:, :, 2] = 0.025 + 0.05 * np.arange(n)
            yaw = rng.normal(0.0, np.radians(2.0), size=(rollouts, n))
            poses[:, :, 5], poses[:, :, 6] = np.sin(yaw / 2), np.cos(yaw / 2)
            backend.simulate(scene, poses[:2], settings)  # compile outside the timing
            t0 = time.process_time()
            plugin_fell = backend.simulate(scene, poses, settings).fell
            t1 = time.process_time()
            bare_fell = bare_rollouts(scene, poses, settings)
            t2 = time.process_time()
            assert np.array_equal(plugin_fell, bare_fell), "plugin and bare loop disagree"
            print(f"{n:>6} {rollouts / (t1 - t0):>9.0f} {rollouts / (t2 - t1):>8.0f} {(t1 - t0) / (t2 - t1):>16.3f}")


if __name__ == "__main__":
    _demo()
