"""The MuJoCo engine behind the stackcause batch interface.

Imported only when a ``mujoco`` backend is created (see ``plugins.mujoco_backend``).

One scene compiles to one MJCF model: a ground plane at z = 0 and one free-jointed
box per block, with stiff contacts (pyramidal cone, Newton solver, condim 3).
Rollouts of a batch are stepped together on :class:`mujoco.batch.Batch`, one
check interval per call, and a rollout leaves the batch as soon as the
termination rule of :class:`~stackcause.physics.SimSettings` calls it. Every
rollout starts from a full reset of its state row (time, velocities and the
solver warmstart included), so its outcome depends on its own initial pose only:
not on the batch it shares, its position in it, or the thread count.

Friction: MuJoCo combines the friction of two touching geoms by taking the larger.
Block-on-block contacts therefore use the larger of the two blocks' frictions.
The table has friction 0 and loses that comparison, so a block on the table uses
its own friction, unless the ``table_friction`` option gives the table a
friction of its own (the table then has contact priority and its value is used
as is).

Defaults (``timestep_s`` 2 ms, ``solref`` (0.005, 1), ``solimp`` (0.99, 0.999,
0.001)) were chosen against the static centre-of-mass rule on uniform and
mixed-size towers; docs/engines-mujoco.md has the measurements.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable

import mujoco
import numpy as np

from stackcause.errors import InvalidInput, SimulationFailed
from stackcause.physics import POSE_WIDTH, PhysicsBackend, RolloutOutcomes, Scene, SimSettings

try:  # MuJoCo >= 4.0; older releases fall back to the per-rollout loop driver
    from mujoco import batch as _mjbatch
except ImportError:  # pragma: no cover - depends on the installed MuJoCo
    _mjbatch = None


class InvalidOption(InvalidInput, ValueError):
    """A backend option is missing a rule it must follow; ``field`` names it."""


@dataclass(frozen=True)
class EngineOptions:
    """Validated options of one MuJoCo backend (see :func:`parse_options`)."""

    timestep_s: float = 0.002
    solref: tuple[float, float] = (0.005, 1.0)
    solimp: tuple[float, float, float] = (0.99, 0.999, 0.001)
    threads: int = 1
    iterations: int = 100
    tolerance: float = 1e-8
    table_friction: float | None = None
    contact_margin_m: float = 1e-4
    contact_preload_m: float = 1e-6
    shrink_xy: bool = True
    driver: str = "batch"
    max_batch: int = 1024
    model_cache_size: int = 32


DRIVERS = ("batch", "loop")

# MuJoCo warnings after which a rollout's state is no longer a simulation of the
# scene: a bad acceleration makes mj_step reset the data, a full arena drops contacts.
_FATAL_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_CONTACTFULL,
    mujoco.mjtWarning.mjWARN_CNSTRFULL,
)


def _number(name: str, value: Any, lo: float, hi: float, *, integer: bool = False, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidOption(f"must be a number, got {value!r}", field=name)
    if integer and float(value) != int(value):
        raise InvalidOption(f"must be an integer, got {value!r}", field=name)
    value = float(value)
    if not math.isfinite(value) or value < lo or value > hi or (lo_open and value == lo):
        bracket = "(" if lo_open else "["
        raise InvalidOption(f"must be within {bracket}{lo}, {hi}], got {value}", field=name, limit=[lo, hi])
    return value


def _vector(name: str, value: Any, length: int) -> tuple[float, ...]:
    if isinstance(value, str) or not hasattr(value, "__len__") or len(value) != length:
        raise InvalidOption(f"must be a sequence of {length} numbers, got {value!r}", field=name)
    return tuple(_number(f"{name}[{i}]", v, -math.inf, math.inf) for i, v in enumerate(value))


def parse_options(**options: Any) -> EngineOptions:
    """Validate backend options; errors are :class:`InvalidOption` naming the option.

    - ``timestep_s``: integration step in seconds, (0, 0.02].
    - ``solref``: (time constant s, damping ratio) of every contact. The time
      constant must be at least 2 * ``timestep_s``: MuJoCo silently raises a
      smaller one to that, so the option would not mean what it says.
    - ``solimp``: (dmin, dmax, width m) of every contact, 0 < dmin <= dmax < 1.
    - ``threads``: threads of the native batch stepping (0 = all CPUs).
    - ``iterations`` / ``tolerance``: Newton solver limits.
    - ``table_friction``: friction of the table, or None for each block's own.
    - ``driver``: "batch" (mujoco.batch) or "loop" (one mj_step loop per
      rollout, the reference the batch driver is bit-identical to).
    - ``max_batch``: rollouts stepped together at most.
    - ``model_cache_size``: compiled scenes kept.
    """
    known = {f for f in EngineOptions.__dataclass_fields__}
    unknown = sorted(set(options) - known)
    if unknown:
        raise InvalidOption(
            f"unknown MuJoCo backend option {unknown[0]!r}; known options: {', '.join(sorted(known))}",
            field=unknown[0],
        )
    out: dict[str, Any] = {}
    if "timestep_s" in options:
        out["timestep_s"] = _number("timestep_s", options["timestep_s"], 0.0, 0.02, lo_open=True)
    timestep = out.get("timestep_s", EngineOptions.timestep_s)
    if "solref" in options:
        timeconst, dampratio = _vector("solref", options["solref"], 2)
        if not (timeconst > 0 and dampratio > 0):
            raise InvalidOption(f"needs a positive time constant and damping ratio, got {options['solref']!r}", field="solref")
        out["solref"] = (timeconst, dampratio)
    timeconst = out.get("solref", EngineOptions.solref)[0]
    if timeconst < 2 * timestep - 1e-15:
        raise InvalidOption(
            f"time constant {timeconst} is below 2 * timestep_s = {2 * timestep}; MuJoCo would silently use "
            f"{2 * timestep}: raise solref[0] or lower timestep_s",
            field="solref",
        )
    if "solimp" in options:
        dmin, dmax, width = _vector("solimp", options["solimp"], 3)
        if not (0 < dmin <= dmax < 1 and width > 0):
            raise InvalidOption(f"needs 0 < dmin <= dmax < 1 and width > 0, got {options['solimp']!r}", field="solimp")
        out["solimp"] = (dmin, dmax, width)
    if "threads" in options:
        out["threads"] = int(_number("threads", options["threads"], 0, 1024, integer=True))
    if "iterations" in options:
        out["iterations"] = int(_number("iterations", options["iterations"], 1, 10000, integer=True))
    if "tolerance" in options:
        out["tolerance"] = _number("tolerance", options["tolerance"], 0.0, 1e-2)
    if options.get("table_friction") is not None:
        out["table_friction"] = _number("table_friction", options["table_friction"], 0.0, 10.0)
    if "contact_margin_m" in options:
        out["contact_margin_m"] = _number("contact_margin_m", options["contact_margin_m"], 0.0, 1e-3)
    if "contact_preload_m" in options:
        out["contact_preload_m"] = _number("contact_preload_m", options["contact_preload_m"], 0.0, 1e-3)
    if "shrink_xy" in options:
        out["shrink_xy"] = bool(options["shrink_xy"])
    margin = out.get("contact_margin_m", EngineOptions.contact_margin_m)
    if out.get("contact_preload_m", EngineOptions.contact_preload_m) > margin:
        raise InvalidOption(f"must not exceed contact_margin_m = {margin}", field="contact_preload_m")
    if "driver" in options:
        if options["driver"] not in DRIVERS:
            raise InvalidOption(f"must be one of {', '.join(DRIVERS)}, got {options['driver']!r}", field="driver")
        if options["driver"] == "batch" and _mjbatch is None:
            raise InvalidOption(f"MuJoCo {mujoco.__version__} has no mujoco.batch; use driver 'loop'", field="driver")
        out["driver"] = options["driver"]
    elif _mjbatch is None:  # pragma: no cover
        out["driver"] = "loop"
    if "max_batch" in options:
        out["max_batch"] = int(_number("max_batch", options["max_batch"], 1, 1 << 20, integer=True))
    if "model_cache_size" in options:
        out["model_cache_size"] = int(_number("model_cache_size", options["model_cache_size"], 1, 1 << 16, integer=True))
    return EngineOptions(**out)


def _fmt(values: tuple[float, ...] | float) -> str:
    if isinstance(values, tuple):
        return " ".join(repr(float(v)) for v in values)
    return repr(float(values))


def validate_scene(scene: Scene) -> None:
    if not isinstance(scene, Scene):
        raise InvalidInput(f"must be a Scene, got {type(scene).__name__}", field="scene")
    if scene.n_blocks == 0:
        raise InvalidInput("has no blocks", field="scene.bodies")
    for i, body in enumerate(scene.bodies):
        where = f"scene.bodies[{i}]"
        if len(body.size_m) != 3 or not all(math.isfinite(s) and s > 0 for s in body.size_m):
            raise InvalidInput(f"size_m must be 3 positive extents, got {body.size_m!r}", field=f"{where}.size_m")
        if not (math.isfinite(body.mass_kg) and body.mass_kg > 0):
            raise InvalidInput(f"mass_kg must be positive, got {body.mass_kg!r}", field=f"{where}.mass_kg")
        if not (math.isfinite(body.friction) and body.friction >= 0):
            raise InvalidInput(f"friction must be >= 0, got {body.friction!r}", field=f"{where}.friction")


def scene_mjcf(scene: Scene, options: EngineOptions) -> str:
    """The MJCF of one scene: the table plane and one free box per block.

    Bodies are named ``b0``, ``b1``, ... in scene order, so body i + 1 of the model
    and joint i are block i. Blocks start at rest in their default pose; every
    rollout overwrites the pose.
    """
    validate_scene(scene)
    if options.table_friction is None:
        table = 'friction="0 0 0" margin="0"'
    else:
        table = f'friction="{_fmt(options.table_friction)} 0 0" priority="1" margin="0"'
    lines = [
        '<mujoco model="stackcause">',
        f'  <option timestep="{_fmt(options.timestep_s)}" gravity="0 0 -9.81" cone="pyramidal" solver="Newton"'
        f' iterations="{options.iterations}" tolerance="{_fmt(options.tolerance)}"/>',
        "  <default>",
        f'    <geom condim="3" solref="{_fmt(options.solref)}" solimp="{_fmt(options.solimp)}"'
        f' margin="{_fmt(options.contact_margin_m)}"/>',
        "  </default>",
        "  <worldbody>",
        f'    <geom name="table" type="plane" size="0 0 1" {table}/>',
    ]
    z = 0.0
    skin = options.contact_margin_m - options.contact_preload_m
    for i, body in enumerate(scene.bodies):
        half = tuple(0.5 * float(s) for s in body.size_m)
        mass = float(body.mass_kg)
        inertia = tuple(mass / 3.0 * (half[(k + 1) % 3] ** 2 + half[(k + 2) % 3] ** 2) for k in range(3))
        z += half[2]
        lines += [
            f'    <body name="b{i}" pos="0 0 {_fmt(z)}">',
            f'      <freejoint name="j{i}"/>',
            f'      <inertial pos="0 0 0" mass="{_fmt(mass)}" diaginertia="{_fmt(inertia)}"/>',
            f'      <geom name="g{i}" type="box" size="{_fmt(tuple(h - skin if (k == 2 or options.shrink_xy) else h for k, h in enumerate(half)))}"'
            f' friction="{_fmt(float(body.friction))} 0 0"/>',
            "    </body>",
        ]
        z += half[2]
    lines += ["  </worldbody>", "</mujoco>"]
    return "\n".join(lines) + "\n"


def compile_scene(scene: Scene, options: EngineOptions) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_string(scene_mjcf(scene, options))
    except ValueError as exc:  # the MJCF compiler's errors
        raise SimulationFailed(f"MuJoCo could not compile the scene: {exc}", field="scene") from exc


def poses_to_qpos(poses: np.ndarray) -> np.ndarray:
    """(R, n, 7) poses [x y z qx qy qz qw] -> (R, 7n) free-joint qpos [x y z qw qx qy qz]."""
    quat = poses[..., 3:7]
    quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    qpos = np.concatenate([poses[..., 0:3], quat[..., 3:4], quat[..., 0:3]], axis=-1)
    return np.ascontiguousarray(qpos.reshape(poses.shape[0], -1))


def qpos_to_poses(qpos: np.ndarray, n_blocks: int) -> np.ndarray:
    """(R, 7n) free-joint qpos -> (R, n, 7) poses [x y z qx qy qz qw]."""
    q = qpos.reshape(qpos.shape[0], n_blocks, 7)
    return np.concatenate([q[..., 0:3], q[..., 4:7], q[..., 3:4]], axis=-1)


def validate_poses(scene: Scene, poses: Any) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (scene.n_blocks, POSE_WIDTH):
        raise InvalidInput(
            f"must have shape (rollouts, {scene.n_blocks}, {POSE_WIDTH}), got {poses.shape}", field="poses"
        )
    if not np.isfinite(poses).all():
        raise InvalidInput("must be finite", field="poses")
    norms = np.linalg.norm(poses[..., 3:7], axis=-1)
    if (norms < 1e-6).any():
        raise InvalidInput("has a zero orientation quaternion", field="poses")
    return poses


def tilt_rad(quat0: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Rotation angle between MuJoCo quaternions [w x y z] (..., 4), in radians.

    Computed from the relative rotation conj(q0) * q with atan2, which stays
    accurate for tiny angles where acos(|q0 . q|) loses half the digits.
    """
    w0, v0 = quat0[..., 0], quat0[..., 1:4]
    w1, v1 = quat[..., 0], quat[..., 1:4]
    w = w0 * w1 + np.sum(v0 * v1, axis=-1)
    v = w0[..., None] * v1 - w1[..., None] * v0 - np.cross(v0, v1)
    return 2.0 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w))


class Termination:
    """The termination rule of :class:`SimSettings` over a batch of rollouts.

    A vectorised state machine: :meth:`check` takes the state of the rollouts
    still running after ``steps_per_check`` more steps and says which of them
    are finished. Time is kept in whole steps so that every backend instance
    and driver checks at exactly the same instants.
    """

    def __init__(self, qpos0: np.ndarray, n_blocks: int, settings: SimSettings, timestep_s: float):
        rollouts = qpos0.shape[0]
        self.n = n_blocks
        self.settings = settings
        self.dt = timestep_s
        self.steps_per_check = max(1, int(round(settings.check_interval_s / timestep_s)))
        self.settle_steps = _steps(settings.settle_time_s, timestep_s)
        self.horizon_steps = _steps(settings.horizon_s, timestep_s)
        self.grace_steps = _steps(settings.fall_grace_s, timestep_s)
        self.max_tilt_rad = math.radians(settings.fall_tilt_deg)
        q0 = qpos0.reshape(rollouts, n_blocks, 7)
        self.pos0 = q0[..., 0:3].copy()
        self.quat0 = q0[..., 3:7].copy()
        self.step = np.zeros(rollouts, dtype=np.int64)
        self.active = np.ones(rollouts, dtype=bool)
        self.fell = np.zeros(rollouts, dtype=bool)
        self.fall_step = np.full(rollouts, -1, dtype=np.int64)
        self.slow_checks = np.zeros(rollouts, dtype=np.int64)
        self.end_step = np.zeros(rollouts, dtype=np.int64)
        self.block_fell = np.zeros((rollouts, n_blocks), dtype=bool)
        self.max_disp = np.zeros(rollouts)
        self.max_tilt = np.zeros(rollouts)
        self.final_qpos = qpos0.copy()

    def check(self, ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Advance rollouts ``ids`` by one check; return the mask of those now finished."""
        s = self.settings
        self.step[ids] += self.steps_per_check
        step = self.step[ids]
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
        self.fall_step[ids[newly]] = step[newly]
        falling |= newly

        slow = (np.linalg.norm(v[..., 0:3], axis=-1) < s.rest_linear_speed_m_s) & (
            np.linalg.norm(v[..., 3:6], axis=-1) < s.rest_angular_speed_rad_s
        )
        slow_checks = np.where(slow.all(axis=1), self.slow_checks[ids] + 1, 0)
        self.slow_checks[ids] = slow_checks

        stood = ~falling & (
            ((step >= self.settle_steps) & (slow_checks >= s.rest_checks)) | (step >= self.horizon_steps)
        )
        grace_over = falling & (step >= self.fall_step[ids] + self.grace_steps)
        done = stood | grace_over
        done_ids = ids[done]
        self.active[done_ids] = False
        self.end_step[ids[stood]] = step[stood]
        self.end_step[ids[grace_over]] = self.fall_step[ids[grace_over]]
        self.block_fell[ids[grace_over]] = over[grace_over]
        self.final_qpos[done_ids] = qpos[done]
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


def _steps(seconds: float, timestep_s: float) -> int:
    # the first whole step at or after `seconds`, forgiving float noise in seconds / dt
    return int(math.ceil(seconds / timestep_s - 1e-9))


class _SceneSim:
    """One compiled scene and the engine state it reuses across calls."""

    def __init__(self, model: mujoco.MjModel, options: EngineOptions):
        self.model = model
        self.options = options
        self._batch = None
        self._data: mujoco.MjData | None = None

    def batch(self, nsim: int):
        if self._batch is None or self._batch.nsim < nsim:
            self._batch = _mjbatch.Batch(self.model, nsim=nsim, nthread=self.options.threads)
        return self._batch

    def data(self) -> mujoco.MjData:
        if self._data is None:
            self._data = mujoco.MjData(self.model)
        return self._data


class MujocoBackend(PhysicsBackend):
    """MuJoCo rollouts of stacked boxes; options as :func:`parse_options`."""

    name = "mujoco"

    def __init__(self, **options: Any):
        self.options = parse_options(**options)
        self._scenes: OrderedDict[Scene, _SceneSim] = OrderedDict()
        self._lock = threading.Lock()
        self._closed = False

    def describe(self) -> dict[str, Any]:
        o = self.options
        return {
            "name": self.name,
            "engine": "mujoco",
            "engine_version": mujoco.__version__,
            "driver": o.driver,
            "threads": o.threads,
            "timestep_s": o.timestep_s,
            "integrator": "euler",
            "solver": "newton",
            "cone": "pyramidal",
            "condim": 3,
            "iterations": o.iterations,
            "tolerance": o.tolerance,
            "solref": list(o.solref),
            "solimp": list(o.solimp),
            "friction": "max of the two geoms; table "
            + ("uses each block's friction" if o.table_friction is None else f"{o.table_friction} (priority)"),
        }

    def close(self) -> None:
        with self._lock:
            self._scenes.clear()
            self._closed = True

    def model(self, scene: Scene) -> mujoco.MjModel:
        """The compiled model of ``scene`` (cached)."""
        return self._scene(scene).model

    def _scene(self, scene: Scene) -> _SceneSim:
        sim = self._scenes.get(scene)
        if sim is None:
            sim = _SceneSim(compile_scene(scene, self.options), self.options)
            self._scenes[scene] = sim
            while len(self._scenes) > self.options.model_cache_size:
                self._scenes.popitem(last=False)
        else:
            self._scenes.move_to_end(scene)
        return sim

    def simulate(self, scene: Scene, poses: np.ndarray, settings: SimSettings) -> RolloutOutcomes:
        if not isinstance(settings, SimSettings):
            raise InvalidInput(f"must be SimSettings, got {type(settings).__name__}", field="settings")
        validate_scene(scene)
        poses = validate_poses(scene, poses)
        with self._lock:
            if self._closed:
                raise SimulationFailed("the MuJoCo backend is closed", field="backend")
            sim = self._scene(scene)
            run: Callable[..., RolloutOutcomes] = _run_batch if self.options.driver == "batch" else _run_loop
            parts = []
            for start in range(0, poses.shape[0], self.options.max_batch):
                chunk = poses[start : start + self.options.max_batch]
                parts.append(run(sim, scene.n_blocks, poses_to_qpos(chunk), settings))
        if not parts:
            return RolloutOutcomes.empty(0, scene.n_blocks, settings.record_final_poses)
        return parts[0] if len(parts) == 1 else RolloutOutcomes.concatenate(parts)


def _run_batch(sim: _SceneSim, n_blocks: int, qpos0: np.ndarray, settings: SimSettings) -> RolloutOutcomes:
    rollouts = qpos0.shape[0]
    term = Termination(qpos0, n_blocks, settings, sim.options.timestep_s)
    batch = sim.batch(rollouts)
    ids = np.arange(rollouts, dtype=np.int32)
    qpos, qvel, warning = batch.bind("qpos"), batch.bind("qvel"), batch.warning
    fatal = np.array([int(w) for w in _FATAL_WARNINGS])
    try:
        batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        qpos[:rollouts] = qpos0
        while ids.size:
            batch.step(ids, nstep=term.steps_per_check)
            bad = (warning[ids][:, fatal, 1] > 0).any(axis=1)
            if bad.any():
                _fail(ids[bad][0], warning[ids[bad][0]], term.step[ids[bad][0]] + term.steps_per_check)
            done = term.check(ids, qpos[ids], qvel[ids])
            ids = ids[~done]
    except _mjbatch.SimulationError as exc:
        raise SimulationFailed(f"MuJoCo failed in rollouts {list(exc.ids[:5])}: {exc}") from exc
    return term.outcomes(settings.record_final_poses)


def _run_loop(sim: _SceneSim, n_blocks: int, qpos0: np.ndarray, settings: SimSettings) -> RolloutOutcomes:
    model, data = sim.model, sim.data()
    term = Termination(qpos0, n_blocks, settings, sim.options.timestep_s)
    for i in range(qpos0.shape[0]):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = qpos0[i]
        ids = np.array([i])
        while True:
            for _ in range(term.steps_per_check):
                mujoco.mj_step(model, data)
            counts = np.array([data.warning[int(w)].number for w in _FATAL_WARNINGS])
            if counts.any():
                warn = np.array([[data.warning[k].lastinfo, data.warning[k].number] for k in range(len(data.warning))])
                _fail(i, warn, term.step[i] + term.steps_per_check)
            if term.check(ids, data.qpos[None, :], data.qvel[None, :])[0]:
                break
    return term.outcomes(settings.record_final_poses)


def _fail(rollout: int, warning: np.ndarray, step: int) -> None:
    names = [w.name for w in _FATAL_WARNINGS if warning[int(w), 1] > 0]
    raise SimulationFailed(
        f"MuJoCo diverged in rollout {int(rollout)} by step {int(step)} ({', '.join(names)}); "
        "the initial poses may interpenetrate, or the timestep is too large for this tower",
        rollout=int(rollout),
    )
