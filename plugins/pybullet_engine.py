"""PyBullet implementation of :class:`stackcause.physics.PhysicsBackend`.

Every rollout runs in a fresh world (``resetSimulation`` and rebuild): a reused
PyBullet world depends on its history even after ``restoreState``, so only a
fresh world makes a rollout's outcome a function of its inputs alone. The
consequences are that collision shapes cannot be cached across rollouts (they
die with the world) and every engine parameter is set again after each reset
(``resetSimulation`` silently restores some of them, e.g. solver iterations).

World, in SI units with z up:

- table: a static box whose top face is the plane z = 0;
- blocks: free rigid bodies (maximal coordinates), boxes with the block's full
  extents ``size_m``, uniform density, sleeping disabled (PyBullet 3.2.7 did not
  put slow bodies to sleep in a test, but Bullet can deactivate a body after 2 s
  at low speed, which would freeze a slowly tipping tower into a false "stood");
- friction: Bullet multiplies the two bodies' coefficients at a contact, so each
  block gets ``sqrt(friction)`` and the table ``sqrt(friction of the bottom
  block)``. Block-on-block contacts then use the geometric mean of the two
  blocks' coefficients (exactly the coefficient when they are equal) and the
  bottom block meets the table with its own coefficient. Rolling and spinning
  friction and restitution are zero.

The default solver settings (2 kHz, 150 iterations, contact ERP 0.3) were
chosen against the static-equilibrium oracle on the calibration suites of
``bench/fidelity.py`` (columns near their limit, yawed, tilted observations
conditioned, bridges, several blocks per level, blocks on their sides, mixed
frictions): the previous 480 Hz / 100 iterations let towers 1-5% inside their
limit creep over it (the contacts sag a little every step and the tilt grows
until the tower falls). docs/engines-pybullet.md has the measurements.

``build_world`` and ``RolloutPlan`` are shared with bench/bare_pybullet.py so the
benchmark's bare loop runs exactly the same physics.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, ClassVar, Sequence

import numpy as np
import pybullet as pb

from stackcause.errors import InvalidInput, SimulationFailed
from stackcause.physics import POSE_WIDTH, PhysicsBackend, RolloutOutcomes, RolloutParameters, Scene, SimSettings

DEFAULT_TIMESTEP_S = 1.0 / 2000.0
DEFAULT_SOLVER_ITERATIONS = 150
DEFAULT_CONTACT_ERP = 0.3
DEFAULT_GRAVITY_M_S2 = 9.81
# Bullet's own defaults, set explicitly on every reset: gContactBreakingThreshold
# is a process-wide global that another client in the same process could change.
DEFAULT_CONTACT_BREAKING_THRESHOLD_M = 0.02
DEFAULT_SOLVER_RESIDUAL_THRESHOLD = 1e-7

TABLE_HALF_EXTENTS_M = (2.0, 2.0, 0.05)


@dataclass(frozen=True)
class EngineSettings:
    """Solver settings of one backend instance (the constructor's options)."""

    timestep_s: float = DEFAULT_TIMESTEP_S
    solver_iterations: int = DEFAULT_SOLVER_ITERATIONS
    contact_erp: float = DEFAULT_CONTACT_ERP
    solver_residual_threshold: float = DEFAULT_SOLVER_RESIDUAL_THRESHOLD
    contact_breaking_threshold_m: float = DEFAULT_CONTACT_BREAKING_THRESHOLD_M
    gravity_m_s2: float = DEFAULT_GRAVITY_M_S2

    # (low, high) inclusive; integers where the default is an int.
    LIMITS: ClassVar[dict[str, tuple[float, float]]] = {
        "timestep_s": (1e-5, 0.02),
        "solver_iterations": (1, 10000),
        "contact_erp": (1e-3, 1.0),
        "solver_residual_threshold": (0.0, 1.0),
        "contact_breaking_threshold_m": (1e-4, 0.5),
        "gravity_m_s2": (0.0, 100.0),
    }

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> "EngineSettings":
        """Validate constructor options; errors name the offending option."""
        names = tuple(cls.LIMITS)
        values: dict[str, Any] = {}
        for key, value in options.items():
            if key not in cls.LIMITS:
                raise InvalidInput(
                    f"unknown pybullet backend option {key!r}; known options: {', '.join(names)}",
                    field=f"backend.options.{key}",
                )
            lo, hi = cls.LIMITS[key]
            integer = isinstance(getattr(cls, key), int)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InvalidInput(
                    f"pybullet option {key!r} must be {'an integer' if integer else 'a number'}, got {value!r}",
                    field=f"backend.options.{key}",
                )
            if integer and value != int(value):
                raise InvalidInput(
                    f"pybullet option {key!r} must be an integer, got {value!r}", field=f"backend.options.{key}"
                )
            if not (lo <= value <= hi):  # also rejects NaN
                raise InvalidInput(
                    f"pybullet option {key!r} must be within [{lo}, {hi}], got {value!r}",
                    field=f"backend.options.{key}",
                    limit=[lo, hi],
                )
            values[key] = int(value) if integer else float(value)
        return cls(**values)


@dataclass(frozen=True)
class RolloutPlan:
    """Per-scene data prepared once per batch.

    Creating a body costs ~0.2 ms in PyBullet whether it makes one body or many
    (``batchPositions``), so blocks that share extents are created in one call
    and blocks whose mass differs from their batch's get it set afterwards.
    ``groups`` lists (half extents, batch mass, block indices) in order of first
    appearance, bottom to top; ``mass_fixes`` lists (block index, mass).
    """

    n_blocks: int
    groups: tuple[tuple[tuple[float, float, float], float, tuple[int, ...]], ...]
    mass_fixes: tuple[tuple[int, float], ...]
    sqrt_friction: tuple[float, ...]
    table_sqrt_friction: float

    @classmethod
    def for_scene(cls, scene: Scene) -> "RolloutPlan":
        validate_scene(scene)
        members: dict[tuple[float, float, float], list[int]] = {}
        for i, body in enumerate(scene.bodies):
            half = (0.5 * float(body.size_m[0]), 0.5 * float(body.size_m[1]), 0.5 * float(body.size_m[2]))
            members.setdefault(half, []).append(i)
        groups = []
        fixes = []
        for half, idx in members.items():
            mass = float(scene.bodies[idx[0]].mass_kg)
            groups.append((half, mass, tuple(idx)))
            fixes.extend((i, float(scene.bodies[i].mass_kg)) for i in idx if float(scene.bodies[i].mass_kg) != mass)
        sqrt_f = tuple(math.sqrt(float(b.friction)) for b in scene.bodies)
        return cls(
            n_blocks=scene.n_blocks,
            groups=tuple(groups),
            mass_fixes=tuple(fixes),
            sqrt_friction=sqrt_f,
            table_sqrt_friction=sqrt_f[0],
        )


def validate_scene(scene: Scene) -> None:
    if not isinstance(scene, Scene) or scene.n_blocks < 1:
        raise InvalidInput("scene must have at least one block", field="scene.bodies")
    for i, body in enumerate(scene.bodies):
        where = f"scene.bodies[{i}]"
        if not (len(body.size_m) == 3 and all(_positive(s) for s in body.size_m)):
            raise InvalidInput(
                f"size_m must be three positive finite lengths, got {body.size_m!r}", field=f"{where}.size_m"
            )
        if not _positive(body.mass_kg):
            raise InvalidInput(f"mass_kg must be positive and finite, got {body.mass_kg!r}", field=f"{where}.mass_kg")
        if not (_positive(body.friction) or body.friction == 0):
            raise InvalidInput(f"friction must be >= 0 and finite, got {body.friction!r}", field=f"{where}.friction")


def _positive(value: Any) -> bool:
    try:
        return not isinstance(value, bool) and math.isfinite(value) and value > 0
    except TypeError:
        return False


def validate_poses(scene: Scene, poses: Any) -> np.ndarray:
    """Poses as a float64 (R, n, 7) array with unit quaternions."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1] != scene.n_blocks or arr.shape[2] != POSE_WIDTH:
        raise InvalidInput(
            f"poses must have shape (rollouts, {scene.n_blocks}, {POSE_WIDTH}), got {arr.shape}", field="poses"
        )
    if not np.all(np.isfinite(arr)):
        raise InvalidInput("poses must be finite", field="poses")
    norms = np.linalg.norm(arr[:, :, 3:], axis=2)
    if np.any(norms < 1e-9):
        raise InvalidInput("pose quaternions must be non-zero", field="poses")
    out = arr.copy()
    out[:, :, 3:] /= norms[:, :, None]
    return out


def configure_world(client: int, settings: EngineSettings) -> None:
    """Reset to an empty world and set every engine parameter we rely on."""
    pb.resetSimulation(physicsClientId=client)
    pb.setGravity(0.0, 0.0, -settings.gravity_m_s2, physicsClientId=client)
    pb.setPhysicsEngineParameter(
        fixedTimeStep=settings.timestep_s,
        numSubSteps=0,
        numSolverIterations=settings.solver_iterations,
        contactERP=settings.contact_erp,
        solverResidualThreshold=settings.solver_residual_threshold,
        contactBreakingThreshold=settings.contact_breaking_threshold_m,
        deterministicOverlappingPairs=1,
        physicsClientId=client,
    )


def build_world(client: int, plan: RolloutPlan, pose: np.ndarray, settings: EngineSettings,
                params: dict[str, Any] | None = None) -> list[int]:
    """A fresh world holding the table and the blocks at ``pose`` (n, 7).

    Returns the body id of each block, in scene order. ``params``: one rollout's physical parameters
    (:meth:`RolloutParameters.row_dict`), see :func:`build_varied_world`.
    """
    if params is not None:
        return build_varied_world(client, plan, pose, settings, params)
    configure_world(client, settings)
    _add_table(client, plan)
    ids = [0] * plan.n_blocks
    rows = pose.tolist()
    for half, mass, members in plan.groups:
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client)
        if len(members) == 1:
            i = members[0]
            ids[i] = pb.createMultiBody(
                mass,
                shape,
                basePosition=rows[i][:3],
                baseOrientation=rows[i][3:],
                useMaximalCoordinates=True,
                physicsClientId=client,
            )
            continue
        made = pb.createMultiBody(
            mass,
            shape,
            batchPositions=[rows[i][:3] for i in members],
            useMaximalCoordinates=True,
            physicsClientId=client,
        )
        for i, body in zip(members, made):
            ids[i] = body
            pb.resetBasePositionAndOrientation(body, rows[i][:3], rows[i][3:], physicsClientId=client)
    for i, mass in plan.mass_fixes:
        pb.changeDynamics(ids[i], -1, mass=mass, physicsClientId=client)
    for i, body in enumerate(ids):
        pb.changeDynamics(
            body,
            -1,
            lateralFriction=plan.sqrt_friction[i],
            rollingFriction=0.0,
            spinningFriction=0.0,
            restitution=0.0,
            activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING,
            physicsClientId=client,
        )
    return ids


def build_varied_world(client: int, plan: RolloutPlan, com_pose: np.ndarray, settings: EngineSettings,
                       params: dict[str, Any]) -> list[int]:
    """A fresh world for one rollout with its own masses, frictions, centres of mass and table friction.

    Each block is its own body whose frame is its centre of mass: the box's collision shape sits at
    ``-com_offset`` in it, so ``com_pose`` (n, 7) are the centres of mass' poses (:func:`com_poses`).
    Inertia: a uniform box of the block's mass about the centre of mass. Friction: ``sqrt`` per body as in
    :func:`build_world`; a table friction t gives the table ``t / sqrt(friction of the bottom block)``, so
    the bottom block meets the table with exactly t (other blocks on the table with t times the square root
    of their own over the bottom block's).
    """
    configure_world(client, settings)
    halves = [h for h, _, members in plan.groups for _ in members]
    order = [i for _, _, members in plan.groups for i in members]
    half_of = {i: h for i, h in zip(order, halves)}
    mass_of = {i: m for _, m, members in plan.groups for i in members}
    mass_of.update(dict(plan.mass_fixes))
    masses = params.get("mass_kg")
    frictions = params.get("friction")
    offsets = params.get("com_offset_m")
    sqrt_f = list(plan.sqrt_friction) if frictions is None else [math.sqrt(float(f)) for f in frictions]
    table_f = params.get("table_friction")
    table_sqrt = sqrt_f[0] if table_f is None else float(table_f) / max(sqrt_f[0], 1e-12)
    _add_table(client, plan, table_sqrt)
    rows = com_pose.tolist()
    ids = []
    for i in range(plan.n_blocks):
        half = half_of[i]
        mass = float(mass_of[i] if masses is None else masses[i])
        offset = [0.0, 0.0, 0.0] if offsets is None else [-float(v) for v in offsets[i]]
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, collisionFramePosition=offset,
                                        physicsClientId=client)
        body = pb.createMultiBody(mass, shape, basePosition=rows[i][:3], baseOrientation=rows[i][3:],
                                  useMaximalCoordinates=True, physicsClientId=client)
        inertia = [mass / 3.0 * (half[(k + 1) % 3] ** 2 + half[(k + 2) % 3] ** 2) for k in range(3)]
        pb.changeDynamics(body, -1, mass=mass, localInertiaDiagonal=inertia, lateralFriction=sqrt_f[i],
                          rollingFriction=0.0, spinningFriction=0.0, restitution=0.0,
                          activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=client)
        ids.append(body)
    return ids


def com_poses(pose: np.ndarray, offsets: np.ndarray | None, sign: float = 1.0) -> np.ndarray:
    """(n, 7) poses moved by ``sign`` times each block's centre-of-mass offset (in its own frame): centre
    poses to centre-of-mass poses (sign 1) and back (sign -1)."""
    if offsets is None:
        return pose
    from stackcause.geometry import quat_to_matrix

    out = np.array(pose, dtype=float, copy=True)
    out[:, 0:3] += sign * np.einsum("nij,nj->ni", quat_to_matrix(out[:, 3:7]), np.asarray(offsets, dtype=float))
    return out


def _add_table(client: int, plan: RolloutPlan, sqrt_friction: float | None = None) -> None:
    table_shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=TABLE_HALF_EXTENTS_M, physicsClientId=client)
    table = pb.createMultiBody(
        0.0,
        table_shape,
        basePosition=(0.0, 0.0, -TABLE_HALF_EXTENTS_M[2]),
        useMaximalCoordinates=True,
        physicsClientId=client,
    )
    pb.changeDynamics(
        table,
        -1,
        lateralFriction=plan.table_sqrt_friction if sqrt_friction is None else sqrt_friction,
        rollingFriction=0.0,
        spinningFriction=0.0,
        restitution=0.0,
        physicsClientId=client,
    )


@dataclass(frozen=True)
class CheckSchedule:
    """When checks happen, in whole steps, for one (timestep, SimSettings) pair.

    Check j happens after ``ceil(j * check_interval_s / timestep_s)`` steps, so
    check times stay on the nominal grid even when the interval is not a whole
    number of steps. All thresholds are pre-squared or pre-cosined so the inner
    loop needs no transcendental functions.
    """

    dt: float
    step_counts: tuple[int, ...]  # steps to take before check j+1 (j = 0 ...)
    check_times: tuple[float, ...]
    settle_index: int  # first check index with t >= settle_time_s
    velocity_from: int  # first check index whose velocities can matter
    horizon_index: int  # last check index without a fall
    rest_checks: int
    fall_d2: float
    fall_cos_half: float
    rest_v2: float
    rest_w2: float
    rest_growth_rad: float
    grace_s: float
    record_final_poses: bool

    @classmethod
    def make(cls, timestep_s: float, s: SimSettings) -> "CheckSchedule":
        eps = 1e-9
        total = s.horizon_s + s.fall_grace_s + s.check_interval_s
        n_checks = int(math.ceil(total / s.check_interval_s)) + 2
        steps_done = [0]
        for j in range(1, n_checks + 1):
            steps_done.append(max(steps_done[-1] + 1, int(math.ceil(j * s.check_interval_s / timestep_s - eps))))
        times = tuple(k * timestep_s for k in steps_done[1:])
        counts = tuple(b - a for a, b in zip(steps_done[:-1], steps_done[1:]))
        settle = next(j for j, t in enumerate(times) if t >= s.settle_time_s - eps)
        horizon = next(j for j, t in enumerate(times) if t >= s.horizon_s - eps)
        settle = min(settle, horizon)
        return cls(
            dt=timestep_s,
            step_counts=counts,
            check_times=times,
            settle_index=settle,
            velocity_from=max(0, settle - s.rest_checks + 1),
            horizon_index=horizon,
            rest_checks=s.rest_checks,
            fall_d2=s.fall_displacement_m**2,
            fall_cos_half=math.cos(math.radians(s.fall_tilt_deg) / 2.0),
            rest_v2=s.rest_linear_speed_m_s**2,
            rest_w2=s.rest_angular_speed_rad_s**2,
            rest_growth_rad=math.radians(s.rest_tilt_growth_deg),
            grace_s=s.fall_grace_s,
            record_final_poses=s.record_final_poses,
        )


@dataclass
class RolloutResult:
    fell: bool
    block_fell: list[bool]
    max_displacement_m: float
    max_tilt_deg: float
    sim_time_s: float
    final_pose: list[list[float]] | None


def _tilt_deg(min_abs_dot: float) -> float:
    return math.degrees(2.0 * math.acos(min(1.0, min_abs_dot)))


# Step the steps between two checks in one stepSimulation call (``numSubSteps``) where that is exact
# (:func:`substeps_exact`); bench/engine_reference.py turns it off to time the former path.
STEP_BETWEEN_CHECKS_IN_ONE_CALL = True


def substeps_exact(count: int, timestep_s: float) -> bool:
    """Whether one stepSimulation of ``count`` substeps is ``count`` plain steps of ``timestep_s``.

    PyBullet steps ``fixedTimeStep`` with ``numSubSteps`` = k as Bullet's
    ``stepSimulation(k * dt, k, (k * dt) / k)``: it adds k * dt to the world's clock, takes
    ``int(clock / substep)`` substeps (at most k) and keeps the rest of the clock for the next call.
    That is k steps of exactly ``timestep_s`` with nothing left over when, in doubles, (k * dt) / k is dt,
    the clock divided by it is k, and k substeps use up the clock. Gravity is applied once per call and
    forces are cleared after its last substep, which for blocks under gravity alone is the same force at
    every substep (tests/test_engine_fast_paths.py compares every outcome with one call per step)."""
    total = count * timestep_s
    sub = total / count
    return count > 1 and sub == timestep_s and int(total / sub) == count and total - count * sub == 0.0


class _Stepper:
    """Advances one fresh world by a number of steps, in one call where :func:`substeps_exact` allows."""

    def __init__(self, client: int, timestep_s: float):
        self.client = client
        self.dt = timestep_s
        self.substeps = 0  # what the world is set to: configure_world leaves plain steps (numSubSteps 0)
        self._exact: dict[int, bool] = {}

    def advance(self, count: int) -> None:
        client = self.client
        exact = self._exact.get(count)
        if exact is None:
            exact = self._exact[count] = STEP_BETWEEN_CHECKS_IN_ONE_CALL and substeps_exact(count, self.dt)
        want = count if exact else 0
        if want != self.substeps:
            pb.setPhysicsEngineParameter(fixedTimeStep=self.dt * want if want else self.dt, numSubSteps=want,
                                         physicsClientId=client)
            self.substeps = want
        if exact:
            pb.stepSimulation(physicsClientId=client)
            return
        for _ in range(count):
            pb.stepSimulation(physicsClientId=client)


def run_rollout(client: int, ids: Sequence[int], pose: np.ndarray, sched: CheckSchedule) -> RolloutResult:
    """Step a built world under the termination rules of ``sched``."""
    advance = _Stepper(client, sched.dt).advance
    get_pose = pb.getBasePositionAndOrientation
    get_vel = pb.getBaseVelocity
    rows = pose.tolist()
    init = [(r[0], r[1], r[2], r[3], r[4], r[5], r[6]) for r in rows]
    n = len(ids)
    bodies = list(zip(ids, init))
    fall_d2 = sched.fall_d2
    fall_cos = sched.fall_cos_half
    rest_v2, rest_w2 = sched.rest_v2, sched.rest_w2
    counts, times = sched.step_counts, sched.check_times
    velocity_from, settle_index = sched.velocity_from, sched.settle_index
    horizon_index, rest_checks = sched.horizon_index, sched.rest_checks

    growth = sched.rest_growth_rad
    max_d2 = 0.0
    min_dot = 1.0
    rest_run = 0
    dots = [1.0] * n
    run_tilt = [0.0] * n
    j = 0
    fell_at = -1
    last: list[tuple[tuple[float, ...], tuple[float, ...]]] = []
    while True:
        advance(counts[j])
        last = [get_pose(b, physicsClientId=client) for b in ids]
        crossed = False
        for k, ((pos, orn), (_, q0)) in enumerate(zip(last, bodies)):
            x0, y0, z0, qx, qy, qz, qw = q0
            dx = pos[0] - x0
            dy = pos[1] - y0
            dz = pos[2] - z0
            d2 = dx * dx + dy * dy + dz * dz
            dot = abs(orn[0] * qx + orn[1] * qy + orn[2] * qz + orn[3] * qw)
            dots[k] = dot
            if d2 > max_d2:
                max_d2 = d2
            elif d2 != d2:
                raise SimulationFailed("pybullet produced a non-finite block position", field="poses")
            if dot < min_dot:
                min_dot = dot
            if d2 > fall_d2 or dot < fall_cos:
                crossed = True
        if crossed:
            fell_at = j
            break
        if j >= velocity_from:
            at_rest = True
            for b in ids:
                v, w = get_vel(b, physicsClientId=client)
                if (
                    v[0] * v[0] + v[1] * v[1] + v[2] * v[2] >= rest_v2
                    or w[0] * w[0] + w[1] * w[1] + w[2] * w[2] >= rest_w2
                ):
                    at_rest = False
                    break
            if at_rest:
                tilts = [2.0 * math.acos(min(1.0, d)) for d in dots]
                if rest_run == 0:
                    run_tilt = tilts
                    rest_run = 1
                elif any(t - t0 > growth for t, t0 in zip(tilts, run_tilt)):
                    run_tilt = tilts  # still turning: the quiet run starts again here
                    rest_run = 1
                else:
                    rest_run += 1
            else:
                rest_run = 0
            if j >= settle_index and rest_run >= rest_checks:
                break
        if j >= horizon_index:
            break
        j += 1

    if fell_at < 0:
        return RolloutResult(
            fell=False,
            block_fell=[False] * n,
            max_displacement_m=math.sqrt(max_d2),
            max_tilt_deg=_tilt_deg(min_dot),
            sim_time_s=times[j],
            final_pose=[list(p) + list(o) for p, o in last] if sched.record_final_poses else None,
        )

    # Fell: keep simulating for the grace period so block_fell names every block
    # the collapse carries; a block counts if it is over a threshold at the first
    # crossing or at the end of the grace period.
    fell_time = times[fell_at]
    first = _over(last, init, fall_d2, fall_cos)
    end_time = fell_time + sched.grace_s - 1e-9
    while times[j] < end_time and j + 1 < len(counts):
        j += 1
        advance(counts[j])
        last = [get_pose(b, physicsClientId=client) for b in ids]
        for (pos, orn), q0 in zip(last, init):
            dx = pos[0] - q0[0]
            dy = pos[1] - q0[1]
            dz = pos[2] - q0[2]
            d2 = dx * dx + dy * dy + dz * dz
            dot = abs(orn[0] * q0[3] + orn[1] * q0[4] + orn[2] * q0[5] + orn[3] * q0[6])
            if d2 > max_d2:
                max_d2 = d2
            elif d2 != d2:
                raise SimulationFailed("pybullet produced a non-finite block position", field="poses")
            if dot < min_dot:
                min_dot = dot
    end = _over(last, init, fall_d2, fall_cos)
    return RolloutResult(
        fell=True,
        block_fell=[a or b for a, b in zip(first, end)],
        max_displacement_m=math.sqrt(max_d2),
        max_tilt_deg=_tilt_deg(min_dot),
        sim_time_s=fell_time,
        final_pose=[list(p) + list(o) for p, o in last] if sched.record_final_poses else None,
    )


def _over(
    last: Sequence[tuple[Sequence[float], Sequence[float]]],
    init: Sequence[Sequence[float]],
    fall_d2: float,
    fall_cos: float,
) -> list[bool]:
    """Per block: over the displacement or tilt threshold in ``last``."""
    out = []
    for (pos, orn), q0 in zip(last, init):
        d2 = (pos[0] - q0[0]) ** 2 + (pos[1] - q0[1]) ** 2 + (pos[2] - q0[2]) ** 2
        dot = abs(orn[0] * q0[3] + orn[1] * q0[4] + orn[2] * q0[5] + orn[3] * q0[6])
        out.append(d2 > fall_d2 or dot < fall_cos)
    return out


class PybulletBackend(PhysicsBackend):
    """PyBullet rollouts, one fresh DIRECT-mode world per rollout.

    Options (all optional): ``timestep_s``, ``solver_iterations``,
    ``contact_erp``, ``solver_residual_threshold``,
    ``contact_breaking_threshold_m``, ``gravity_m_s2``. See
    :class:`EngineSettings` for defaults and limits.
    """

    name = "pybullet"
    supports_parameters = True

    def __init__(self, **options: Any) -> None:
        self.settings = EngineSettings.from_options(options)
        self._client: int | None = pb.connect(pb.DIRECT)
        if self._client < 0:  # pragma: no cover - DIRECT connections do not fail in practice
            raise SimulationFailed("could not open a pybullet DIRECT client", field="backend")
        self._schedules: dict[SimSettings, CheckSchedule] = {}

    def _schedule(self, settings: SimSettings) -> CheckSchedule:
        sched = self._schedules.get(settings)
        if sched is None:
            if len(self._schedules) > 64:
                self._schedules.clear()
            sched = self._schedules[settings] = CheckSchedule.make(self.settings.timestep_s, settings)
        return sched

    def simulate(self, scene: Scene, poses: np.ndarray, settings: SimSettings,
                 parameters: RolloutParameters | None = None) -> RolloutOutcomes:
        if self._client is None:
            raise SimulationFailed("the pybullet backend is closed", field="backend")
        plan = RolloutPlan.for_scene(scene)
        arr = validate_poses(scene, poses)
        params = None if parameters is None or parameters.is_empty else parameters.checked(*arr.shape[:2])
        sched = self._schedule(settings)
        r, n = arr.shape[0], scene.n_blocks
        out = RolloutOutcomes.empty(r, n, with_poses=settings.record_final_poses)
        client = self._client
        for i in range(r):
            row = None if params is None else params.row_dict(i)
            offsets = None if row is None else row["com_offset_m"]
            try:
                start = com_poses(arr[i], offsets)  # the bodies' frames are their centres of mass
                ids = build_world(client, plan, start, self.settings, row)
                res = run_rollout(client, ids, start, sched)
            except pb.error as exc:
                raise SimulationFailed(f"pybullet failed on rollout {i}: {exc}", field="poses") from exc
            out.fell[i] = res.fell
            out.block_fell[i] = res.block_fell
            out.max_displacement_m[i] = res.max_displacement_m
            out.max_tilt_deg[i] = res.max_tilt_deg
            out.sim_time_s[i] = res.sim_time_s
            if out.final_poses is not None:
                out.final_poses[i] = com_poses(np.array(res.final_pose), offsets, -1.0)
        return out

    def describe(self) -> dict[str, Any]:
        try:
            from importlib.metadata import version

            pkg_version = version("pybullet")
        except Exception:  # pragma: no cover - installed without metadata
            pkg_version = "unknown"
        return {
            "name": self.name,
            "engine": "pybullet",
            "engine_version": pkg_version,
            "api_version": pb.getAPIVersion(),
            "world": "fresh world per rollout (resetSimulation), maximal-coordinate rigid bodies, static box table",
            "friction": "sqrt per body; contacts use the geometric mean, the table matches the bottom block",
            **asdict(self.settings),
        }

    def close(self) -> None:
        if self._client is not None:
            try:
                pb.disconnect(physicsClientId=self._client)
            except pb.error:  # pragma: no cover - already gone
                pass
            self._client = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
