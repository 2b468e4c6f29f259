"""The MuJoCo engine behind the stackcause batch interface.

Imported only when a ``mujoco`` backend is created (see ``stackcause.plugins.mujoco_backend``).

Model. A scene compiles to one MJCF model: a table plane at z = 0 and one
free-jointed box per block, with the block's mass and the inertia of a uniform
box, condim 3, a pyramidal friction cone and the Newton solver.

Contacts. MuJoCo 4's box-box collider misses or mis-measures contacts between
faces that touch exactly (distance 0 is the boundary of "in contact"), and a
resting tower is nothing but such faces: whole interfaces of a tower start
without contact, the blocks above fall into each other for a step and the tower
rocks. So every geom is inflated by ``contact_margin_m`` (MuJoCo adds the two
geoms' margins), and each box is shrunk along the local axis that points up in
its initial pose by ``contact_margin_m - contact_preload_m``: its top and bottom
contact surfaces then sit ``contact_preload_m`` outside its true faces, so
touching faces start slightly inside the contact band and settle with the
blocks ~1 um apart. The side faces keep the full inflation; the tipping
threshold therefore follows the true footprint. Stiff impedance
(``solimp`` 0.999..0.9999) keeps an off-centre load from sagging the contacts
into a tilt.

Snapping. The contacts need faces that touch exactly. Faces a few microns
apart start outside the contact band: for the first step the blocks fall
freely, and a 10 ms step of free fall is ~1 mm, which drives them into the
stiff contacts and kicks the tower (a 6-cube staircase 5 mm inside its limit
toppled with 3 um gaps at its interfaces; with every block tilted 0.003
degrees, one corner touching and the others microns up, likewise). So before a
rollout near-contacts are made exact: blocks within ``snap_tilt_deg`` (0.05) of
lying on a face are laid flat on it, and a block whose bottom is within
``snap_gap_m`` (50 um) of a top face under it, or of the table, is set down on
it. Such offsets are rounding of resting poses (float round trips, a solver's
residue), and physically nothing: 0.05 degrees lifts the edge of an 8 cm block
by 70 um. A perception system's larger errors are corrected by observation
conditioning before they reach an engine. Larger gaps and tilts are simulated
as given, and at these defaults they are not converged (bench/fidelity.py
measures it: drops and blocks rocking down from 0.1-2 degrees want 2 ms steps
with ``solref`` (0.004, 1)).

Friction. MuJoCo combines the friction of two touching geoms by taking the
larger, so block-on-block contacts use the larger of the two blocks' frictions.
The table has friction 0 and loses that comparison: a block on the table uses
its own friction, unless the ``table_friction`` option gives the table a value
of its own (the table then has contact priority and its value is used as is).

Stepping. Rollouts of a batch are stepped together on :class:`mujoco.batch.Batch`
one check interval per call, and a rollout leaves the batch as soon as the
termination rule of :class:`~stackcause.physics.SimSettings` calls it. Every
rollout starts from a full reset of its state row (time, velocities and the
solver warmstart included), so its outcome depends on its own initial pose only,
not on the batch it shares, its position in it, or the thread count; the
``loop`` driver (one plain ``mj_step`` loop per rollout) gives bit-identical
results.

Defaults were chosen against the static centre-of-mass rule on uniform and
mixed-size towers; docs/engines-mujoco.md has the measurements.
"""

from __future__ import annotations

import copy
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Any

import mujoco
import numpy as np

from stackcause.conditioning import lay_flat
from stackcause.errors import InvalidInput, SimulationFailed
from stackcause.geometry import OVERLAP_EPS_M, footprint_axes, half_height, pairwise_overlap_depth
from stackcause.physics import POSE_WIDTH, PhysicsBackend, RolloutOutcomes, RolloutParameters, Scene, SimSettings

try:  # MuJoCo >= 4.0; older releases can only use the loop driver
    from mujoco import batch as _mjbatch
except ImportError:  # pragma: no cover - depends on the installed MuJoCo
    _mjbatch = None


class InvalidOption(InvalidInput, ValueError):
    """A backend option breaks its rule; ``field`` is ``backend.options.<name>``."""

    def __init__(self, message: str, *, option: str, **details: Any):
        super().__init__(message, field=f"backend.options.{option}", **details)


@dataclass(frozen=True)
class EngineOptions:
    """Validated options of one MuJoCo backend (see :func:`parse_options`)."""

    timestep_s: float = 0.01
    solref: tuple[float, float] = (0.02, 1.0)
    solimp: tuple[float, float, float] = (0.999, 0.9999, 0.001)
    contact_margin_m: float = 2e-4
    contact_preload_m: float = 1e-6
    table_friction: float | None = None
    iterations: int = 100
    tolerance: float = 1e-8
    threads: int = 1
    driver: str = "batch"
    max_batch: int = 1024
    model_cache_size: int = 32
    snap_tilt_deg: float = 0.05
    snap_gap_m: float = 5e-5


DRIVERS = ("batch", "loop")

# After these warnings a rollout's state no longer simulates the scene: a bad
# acceleration makes mj_step reset the data, a full arena drops contacts.
_FATAL_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_CONTACTFULL,
    mujoco.mjtWarning.mjWARN_CNSTRFULL,
)
_FATAL_IDS = np.array([int(w) for w in _FATAL_WARNINGS])
# the same warnings as one slice of the counters where their ids are consecutive (MuJoCo 4: 1..5)
_FATAL_SLICE = (slice(int(_FATAL_IDS.min()), int(_FATAL_IDS.max()) + 1)
                if np.ptp(_FATAL_IDS) + 1 == len(_FATAL_IDS) else None)


def _number(name: str, value: Any, lo: float, hi: float, *, integer: bool = False, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidOption(f"must be a number, got {value!r}", option=name)
    value = float(value)
    if integer and (not math.isfinite(value) or value != int(value)):
        raise InvalidOption(f"must be an integer, got {value!r}", option=name)
    if not math.isfinite(value) or value < lo or value > hi or (lo_open and value == lo):
        bracket = "(" if lo_open else "["
        raise InvalidOption(f"must be within {bracket}{lo}, {hi}], got {value}", option=name, limit=[lo, hi])
    return value


def _vector(name: str, value: Any, length: int) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != length:
        raise InvalidOption(f"must be a sequence of {length} numbers, got {value!r}", option=name)
    return tuple(_number(name, v, -math.inf, math.inf) for v in value)


def parse_options(**options: Any) -> EngineOptions:
    """Validate backend options; a bad one raises :class:`InvalidOption` naming it.

    - ``timestep_s``: integration step, (0, 0.02] s.
    - ``solref``: (time constant s, damping ratio) of every contact. The time
      constant must be at least 2 * ``timestep_s``: MuJoCo silently raises a
      smaller one to that, so the option would not mean what it says.
    - ``solimp``: (dmin, dmax, width m) of every contact, 0 < dmin <= dmax < 1.
    - ``contact_margin_m`` / ``contact_preload_m``: contact inflation and how far
      outside the true top and bottom faces the contact surfaces sit (see the
      module docstring); 0 <= preload <= margin <= 1 mm.
    - ``table_friction``: friction of the table, or None for each block's own.
    - ``iterations`` / ``tolerance``: Newton solver limits.
    - ``threads``: threads of the batch driver (0 = all CPUs).
    - ``driver``: "batch" (mujoco.batch, the default where it exists) or "loop"
      (one mj_step loop per rollout).
    - ``max_batch``: most rollouts stepped together.
    - ``model_cache_size``: compiled scenes kept.
    - ``snap_tilt_deg`` / ``snap_gap_m``: near-contacts made exact before the
      rollout: tilts below the first laid flat, gaps and interpenetrations below
      the second closed (module docstring, "Snapping"); 0 turns each off.
    """
    known = [f.name for f in fields(EngineOptions)]
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise InvalidOption(f"is not a MuJoCo backend option; known options: {', '.join(known)}", option=unknown[0])
    out: dict[str, Any] = {}
    if "timestep_s" in options:
        out["timestep_s"] = _number("timestep_s", options["timestep_s"], 0.0, 0.02, lo_open=True)
    if "solref" in options:
        timeconst, dampratio = _vector("solref", options["solref"], 2)
        if not (timeconst > 0 and dampratio > 0):
            raise InvalidOption(
                f"needs a positive time constant and damping ratio, got {options['solref']!r}", option="solref"
            )
        out["solref"] = (timeconst, dampratio)
    if "solimp" in options:
        dmin, dmax, width = _vector("solimp", options["solimp"], 3)
        if not (0 < dmin <= dmax < 1 and width > 0):
            raise InvalidOption(f"needs 0 < dmin <= dmax < 1 and width > 0, got {options['solimp']!r}", option="solimp")
        out["solimp"] = (dmin, dmax, width)
    for name in ("contact_margin_m", "contact_preload_m"):
        if name in options:
            out[name] = _number(name, options[name], 0.0, 1e-3)
    if options.get("table_friction") is not None:
        out["table_friction"] = _number("table_friction", options["table_friction"], 0.0, 10.0)
    if "iterations" in options:
        out["iterations"] = int(_number("iterations", options["iterations"], 1, 10000, integer=True))
    if "tolerance" in options:
        out["tolerance"] = _number("tolerance", options["tolerance"], 0.0, 1e-2)
    if "threads" in options:
        out["threads"] = int(_number("threads", options["threads"], 0, 1024, integer=True))
    if "driver" in options:
        if options["driver"] not in DRIVERS:
            raise InvalidOption(f"must be one of {', '.join(DRIVERS)}, got {options['driver']!r}", option="driver")
        out["driver"] = options["driver"]
    elif _mjbatch is None:  # pragma: no cover - MuJoCo < 4
        out["driver"] = "loop"
    if "max_batch" in options:
        out["max_batch"] = int(_number("max_batch", options["max_batch"], 1, 1 << 20, integer=True))
    if "model_cache_size" in options:
        out["model_cache_size"] = int(
            _number("model_cache_size", options["model_cache_size"], 1, 1 << 16, integer=True)
        )

    if "snap_tilt_deg" in options:
        out["snap_tilt_deg"] = _number("snap_tilt_deg", options["snap_tilt_deg"], 0.0, 1.0)
    if "snap_gap_m" in options:
        out["snap_gap_m"] = _number("snap_gap_m", options["snap_gap_m"], 0.0, 1e-3)

    result = EngineOptions(**out)
    if result.solref[0] < 2 * result.timestep_s * (1 - 1e-12):
        raise InvalidOption(
            f"time constant {result.solref[0]} is below 2 * timestep_s = {2 * result.timestep_s}, which MuJoCo "
            "would silently use instead: raise solref[0] or lower timestep_s",
            option="solref",
        )
    if result.contact_preload_m > result.contact_margin_m:
        raise InvalidOption(
            f"must not exceed contact_margin_m = {result.contact_margin_m}, got {result.contact_preload_m}",
            option="contact_preload_m",
        )
    if result.driver == "batch" and _mjbatch is None:
        raise InvalidOption(f"MuJoCo {mujoco.__version__} has no mujoco.batch; use driver 'loop'", option="driver")
    if result.contact_margin_m > 0 and not _margins_add():
        raise InvalidOption(
            f"MuJoCo {mujoco.__version__} combines contact margins the pre-4.0 way; this backend's contact "
            "calibration needs MuJoCo >= 4.0 (or pass contact_margin_m=0 and contact_preload_m=0, less accurate)",
            option="contact_margin_m",
        )
    return result


@lru_cache(maxsize=1)
def _margins_add() -> bool:
    """Whether two geoms' margins add up (MuJoCo >= 4 semantics: margin is inflation)."""
    probe = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="plane" size="0 0 1" margin="0.001"/>'
        '<body pos="0 0 0.1"><freejoint/><geom type="box" size="0.1 0.1 0.1" margin="0.001"/></body>'
        "</worldbody></mujoco>"
    )
    data = mujoco.MjData(probe)
    mujoco.mj_forward(probe, data)
    return data.ncon > 0 and abs(data.contact[0].includemargin - 0.002) < 1e-9


def _fmt(values: tuple[float, ...] | float) -> str:
    if isinstance(values, tuple):
        return " ".join(repr(float(v)) for v in values)
    return repr(float(values))


def validate_scene(scene: Scene, options: EngineOptions | None = None) -> None:
    if not isinstance(scene, Scene):
        raise InvalidInput(f"must be a Scene, got {type(scene).__name__}", field="scene")
    if scene.n_blocks == 0:
        raise InvalidInput("has no blocks", field="scene.bodies")
    shrink = 0.0 if options is None else options.contact_margin_m - options.contact_preload_m
    for i, body in enumerate(scene.bodies):
        where = f"scene.bodies[{i}]"
        size = tuple(body.size_m)
        if len(size) != 3 or not all(math.isfinite(s) and s > 0 for s in size):
            raise InvalidInput(f"size_m must be 3 positive extents, got {body.size_m!r}", field=f"{where}.size_m")
        if min(size) <= 4 * shrink:
            raise InvalidInput(f"size_m {size} is too thin for contact margins of {shrink} m", field=f"{where}.size_m")
        if not (math.isfinite(body.mass_kg) and body.mass_kg > 0):
            raise InvalidInput(f"mass_kg must be positive, got {body.mass_kg!r}", field=f"{where}.mass_kg")
        if not (math.isfinite(body.friction) and body.friction >= 0):
            raise InvalidInput(f"friction must be >= 0, got {body.friction!r}", field=f"{where}.friction")


def scene_mjcf(scene: Scene, options: EngineOptions, up_axes: tuple[int, ...] | None = None,
               variable: bool = False) -> str:
    """The MJCF of one scene: the table plane and one free box per block.

    Bodies are named ``b0``, ``b1``, ... in scene order, so joint i (qpos[7i:7i+7])
    is block i. ``up_axes[i]`` is the local axis (0, 1, 2) of block i that points
    up in its initial pose (default 2, lying flat); that axis is the one shrunk
    to offset the contact margin. Every rollout overwrites the default pose. ``variable``: the model
    of rollouts with their own physical parameters (:func:`set_parameters`): bodies are not compiled as
    "simple" (their centre of mass may leave the body frame's origin).
    """
    validate_scene(scene, options)
    up_axes = up_axes or (2,) * scene.n_blocks
    table = 'friction="0 0 0"'
    if options.table_friction is not None:
        table = f'friction="{_fmt(options.table_friction)} 0 0" priority="1"'
    shrink = options.contact_margin_m - options.contact_preload_m
    lines = [
        '<mujoco model="stackcause">',
        f'  <option timestep="{_fmt(options.timestep_s)}" gravity="0 0 -9.81" integrator="Euler"'
        f' cone="pyramidal" solver="Newton" iterations="{options.iterations}" tolerance="{_fmt(options.tolerance)}"/>',
        "  <default>",
        f'    <geom condim="3" solref="{_fmt(options.solref)}" solimp="{_fmt(options.solimp)}"'
        f' margin="{_fmt(options.contact_margin_m)}"/>',
        "  </default>",
        "  <worldbody>",
        # margin 0: the table-box margin is then the box's alone, as for its top face
        f'    <geom name="table" type="plane" size="0 0 1" margin="0" {table}/>',
    ]
    z = 0.0
    for i, body in enumerate(scene.bodies):
        half = [0.5 * float(s) for s in body.size_m]
        mass = float(body.mass_kg)
        inertia = tuple(mass / 3.0 * (half[(k + 1) % 3] ** 2 + half[(k + 2) % 3] ** 2) for k in range(3))
        collision = list(half)
        collision[up_axes[i]] -= shrink
        z += half[2]
        lines += [
            f'    <body name="b{i}" pos="0 0 {_fmt(z)}"' + (' simple="false">' if variable else '>'),
            f'      <freejoint name="j{i}"/>',
            f'      <inertial pos="0 0 0" mass="{_fmt(mass)}" diaginertia="{_fmt(inertia)}"/>',
            f'      <geom name="g{i}" type="box" size="{_fmt(tuple(collision))}"'
            f' friction="{_fmt(float(body.friction))} 0 0"/>',
            "    </body>",
        ]
        z += half[2]
    lines += ["  </worldbody>", "</mujoco>"]
    return "\n".join(lines) + "\n"


def compile_scene(scene: Scene, options: EngineOptions, up_axes: tuple[int, ...] | None = None,
                  variable: bool = False) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_string(scene_mjcf(scene, options, up_axes, variable))
    except ValueError as exc:  # the MJCF compiler's errors
        raise SimulationFailed(f"MuJoCo could not compile the scene: {exc}", field="scene") from exc


def up_axes_of(poses: np.ndarray) -> np.ndarray:
    """(R, n) index of each block's local axis closest to world up, from (R, n, 7) poses."""
    q = poses[..., 3:7] / np.linalg.norm(poses[..., 3:7], axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # world z in block coordinates: the third row of the rotation matrix
    up = np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1)
    return np.argmax(np.abs(up), axis=-1).astype(np.int8)


def poses_to_qpos(poses: np.ndarray) -> np.ndarray:
    """(R, n, 7) poses [x y z qx qy qz qw] -> (R, 7n) free-joint qpos [x y z qw qx qy qz]."""
    quat = poses[..., 3:7] / np.linalg.norm(poses[..., 3:7], axis=-1, keepdims=True)
    qpos = np.concatenate([poses[..., 0:3], quat[..., 3:4], quat[..., 0:3]], axis=-1)
    return np.ascontiguousarray(qpos.reshape(poses.shape[0], -1))


def qpos_to_poses(qpos: np.ndarray, n_blocks: int) -> np.ndarray:
    """(R, 7n) free-joint qpos -> (R, n, 7) poses [x y z qx qy qz qw]."""
    q = qpos.reshape(qpos.shape[0], n_blocks, 7)
    return np.concatenate([q[..., 0:3], q[..., 4:7], q[..., 3:4]], axis=-1)


def validate_poses(scene: Scene, poses: Any) -> np.ndarray:
    try:
        poses = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInput(f"must be an array of numbers: {exc}", field="poses") from None
    if poses.ndim != 3 or poses.shape[1:] != (scene.n_blocks, POSE_WIDTH):
        raise InvalidInput(
            f"must have shape (rollouts, {scene.n_blocks}, {POSE_WIDTH}), got {poses.shape}", field="poses"
        )
    if not np.isfinite(poses).all():
        raise InvalidInput("must be finite", field="poses")
    if (np.linalg.norm(poses[..., 3:7], axis=-1) < 1e-6).any():
        raise InvalidInput("has a zero orientation quaternion", field="poses")
    return poses


def snap_to_contact(scene: Scene, poses: np.ndarray, tilt_deg: float, gap_m: float) -> np.ndarray:
    """``poses`` with near-contacts made exact (module docstring, "Snapping").

    Every block within ``tilt_deg`` of lying on a face is laid flat on it (the smallest rotation, heading
    kept); then, bottom to top as listed, a block whose bottom is within ``gap_m`` of the top of a block
    under its footprint (or of the table) is set down exactly on the highest such top. Blocks farther
    from any support than ``gap_m`` are left where they are."""
    sizes = np.array([b.size_m for b in scene.bodies], dtype=float)
    out = poses.copy()
    laid = False
    if tilt_deg > 0:
        flat, angle = lay_flat(poses[..., 3:7])
        small = (angle > 0) & (angle < math.radians(tilt_deg))
        if small.any():
            out[..., 3:7] = np.where(small[..., None], flat, poses[..., 3:7])
            laid = True
    if gap_m <= 0:
        return out
    hz = half_height(sizes[None], out[..., 3:7])  # (R, n)
    hz_seen = half_height(sizes[None], poses[..., 3:7]) if laid else hz  # the same orientations if none was laid flat
    axes = footprint_axes(sizes[None], out[..., 3:7])
    top = np.zeros(hz.shape)  # after snapping
    overlap = pairwise_overlap_depth(out[..., :2], axes) > OVERLAP_EPS_M  # every pair in one call
    top_seen = poses[..., 2] + hz_seen
    for i in range(scene.n_blocks):
        # near-contacts are judged in the poses as given, so small offsets do not add up along a column
        bottom = poses[:, i, 2] - hz_seen[:, i]
        base = np.where(np.abs(bottom) <= gap_m, 0.0, -np.inf)
        if i:  # the highest snapped top among the blocks below that it touches (all of them at once)
            touching = (np.abs(top_seen[:, :i] - bottom[:, None]) <= gap_m) & overlap[:, i, :i]
            base = np.maximum(base, np.where(touching, top[:, :i], -np.inf).max(axis=1))
        near = np.isfinite(base)
        out[:, i, 2] = np.where(near, base + hz[:, i], out[:, i, 2])
        top[:, i] = out[:, i, 2] + hz[:, i]
    return out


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


# ufunc reductions called directly: the ndarray methods (any, all, max) add a Python layer per call, and a
# check makes a dozen such calls on small arrays
_any, _all, _max = np.logical_or.reduce, np.logical_and.reduce, np.maximum.reduce


def _sum3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(a + b) + c: what ``np.add.reduce`` (so ``np.sum`` and ``np.linalg.norm``) gives over an axis of three,
    as three whole-array operations instead of a reduction whose inner loop is three elements long
    (tests/test_engine_fast_paths.py checks the order against numpy's)."""
    out = a + b
    out += c
    return out


def _steps(seconds: float, timestep_s: float) -> int:
    # the first whole step at or after `seconds`, forgiving float noise in seconds / dt
    return int(math.ceil(seconds / timestep_s - 1e-9))


class Termination:
    """The termination rule of :class:`SimSettings` over a batch of rollouts.

    A vectorised state machine. Check j (j = 1, 2, ...) comes after
    :meth:`steps_at` (j) steps, ``ceil(j * check_interval_s / timestep_s)`` (one
    step per check if the interval is shorter than a step), so checks stay on the
    nominal grid; time is kept in whole steps, so every driver checks at exactly
    the same instants. :meth:`check` takes the state of rollouts ``ids`` at check
    j and says which of them are now finished. After a fall a rollout runs on to
    the first check at least ``fall_grace_s`` later, even past ``horizon_s``.

    Cost. A check runs after every 10 ms step, so it is written for few numpy
    calls over contiguous memory: the state is transposed once per check to
    (component, rollout, block), sums of three are ``(a + b) + c`` (numpy's own
    order over such an axis), the initial pose's components and the cross
    product's permutations are split once per call, the state of the rollouts
    being checked is held compacted in the order of their ids (rewritten only
    when one finishes), and work that cannot change anything at this check is
    skipped (no fall bookkeeping without a crossing, no quiet-run bookkeeping
    while no rollout is quiet, no standing test before ``settle_time_s``).
    Every quantity is computed with the same floating-point operations in the
    same order as the plain form (bench/engine_reference.py,
    ``ReferenceTermination``), so outcomes are bit for bit the same
    (tests/test_engine_fast_paths.py).
    """

    _YZX = np.array([1, 2, 0])
    _ZXY = np.array([2, 0, 1])
    # per-rollout state that changes at checks, held compacted for the rollouts being checked
    _MUTABLE = ("fell", "fall_step", "slow_checks", "run_tilt", "block_fell", "maxima")

    def __init__(self, qpos0: np.ndarray, n_blocks: int, settings: SimSettings, timestep_s: float):
        rollouts = qpos0.shape[0]
        self.n = n_blocks
        self.settings = settings
        self.dt = timestep_s
        self.settle_steps = _steps(settings.settle_time_s, timestep_s)
        self.horizon_steps = _steps(settings.horizon_s, timestep_s)
        self.grace_steps = _steps(settings.fall_grace_s, timestep_s)
        self.max_tilt_rad = math.radians(settings.fall_tilt_deg)
        self.growth_rad = math.radians(settings.rest_tilt_growth_deg)
        self._fall_limits = np.array([settings.fall_displacement_m, self.max_tilt_rad])[:, None, None]
        self._rest_limits = np.array([settings.rest_linear_speed_m_s, settings.rest_angular_speed_rad_s])[:, None, None]
        q0 = qpos0.reshape(rollouts, n_blocks, 7)
        # the initial pose by component, (component, R, block), each contiguous: position, w, (x y z), and
        # (x y z) permuted for the cross product
        c0 = np.ascontiguousarray(q0.transpose(2, 0, 1))
        self._initial = {
            "pos0": c0[0:3].copy(),
            "w0": c0[3:4].copy(),
            "v0": c0[4:7].copy(),
            "v0_yzx": c0[4:7][self._YZX].copy(),
            "v0_zxy": c0[4:7][self._ZXY].copy(),
        }
        # every rollout's state; rows of the rollouts being checked are current in self._active
        self.fell = np.zeros(rollouts, dtype=bool)
        self.fall_step = np.full(rollouts, -1, dtype=np.int64)
        self.slow_checks = np.zeros(rollouts, dtype=np.int64)
        self.run_tilt = np.zeros((rollouts, n_blocks))  # each block's tilt at the first check of its quiet run
        self.end_step = np.zeros(rollouts, dtype=np.int64)
        self.block_fell = np.zeros((rollouts, n_blocks), dtype=bool)
        self.maxima = np.zeros((rollouts, 2))  # largest displacement and tilt so far
        self.final_qpos = qpos0.copy()
        self._ids = np.arange(rollouts)
        self._pose0 = self._initial  # the initial poses of the rollouts being checked (rollout axis 1)
        self._active = {k: getattr(self, k).copy() for k in self._MUTABLE}  # their state (rollout axis 0)

    def steps_at(self, check: int) -> int:
        """Steps from the start to check number ``check`` (1-based)."""
        ratio = self.settings.check_interval_s / self.dt
        return check if ratio <= 1 else int(math.ceil(check * ratio - 1e-9))

    def steps_before(self, check: int) -> int:
        """Steps between check ``check - 1`` and check ``check``."""
        return self.steps_at(check) - self.steps_at(check - 1)

    def _store(self) -> None:
        """Write the compacted rows back to every rollout's state."""
        for k in self._MUTABLE:
            getattr(self, k)[self._ids] = self._active[k]

    def _select(self, ids: np.ndarray) -> None:
        """Make ``ids`` the rollouts being checked (the loop driver checks one rollout at a time)."""
        self._store()
        self._ids = np.array(ids, copy=True)
        self._pose0 = {k: v[:, ids] for k, v in self._initial.items()}
        self._active = {k: getattr(self, k)[ids] for k in self._MUTABLE}

    def check(self, ids: np.ndarray, check: int, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Rollouts ``ids`` at check number ``check``: return the mask of those now finished.

        ``ids`` is kept for the next check (not to be changed in place); the batch driver passes the same
        array until a rollout finishes, then ``ids[~done]``."""
        if ids is not self._ids:
            if ids.shape == self._ids.shape and np.array_equal(ids, self._ids):
                self._ids = ids  # the same rollouts: the next check with this array skips the comparison
            else:
                self._select(ids)
        s = self.settings
        a, p0 = self._active, self._pose0
        step = self.steps_at(check)
        k = len(ids)
        # the state by component, (component, k, block), so that every operation runs over whole contiguous
        # blocks: x y z w qx qy qz, and the six velocities
        c = np.ascontiguousarray(qpos.reshape(k, self.n, 7).transpose(2, 0, 1))
        vel = np.ascontiguousarray(qvel.reshape(k, self.n, 6).transpose(2, 0, 1))
        # displacement and tilt of every block (tilt: the angle of conj(q0) * q, with atan2, as tilt_rad); the
        # displacement and the rotation's vector part side by side, so that one pass gives both norms
        w1, v1 = c[3], c[4:7]
        pair = np.empty((2, 3, k, self.n))
        np.subtract(c[0:3], p0["pos0"], out=pair[0])
        vec = pair[1]  # w0 * v1 - w1 * v0 - cross(v0, v1)
        np.multiply(p0["w0"], v1, out=vec)
        vec -= w1 * p0["v0"]
        cross = p0["v0_yzx"] * v1[self._ZXY]
        cross -= p0["v0_zxy"] * v1[self._YZX]
        vec -= cross
        dot = p0["v0"] * v1
        w = p0["w0"][0] * w1
        w += _sum3(dot[0], dot[1], dot[2])
        sq = pair * pair
        moved = np.sqrt(_sum3(sq[:, 0], sq[:, 1], sq[:, 2]))  # (2, k, n): displacement, |vector part|
        tilt = moved[1]
        np.arctan2(tilt, np.abs(w), out=tilt)
        tilt *= 2.0
        exceed = moved > self._fall_limits
        over = exceed[0] | exceed[1]  # (k, n): each block over a threshold
        np.maximum(a["maxima"], _max(moved, axis=2).T, out=a["maxima"])

        falling = a["fell"]  # updated in place
        crossing = _any(over, axis=1)
        if _any(crossing):
            newly = crossing & ~falling
            if _any(newly):
                falling[newly] = True
                a["fall_step"][newly] = step
                a["block_fell"][newly] = over[newly]  # the blocks that made it fall

        vv = vel * vel
        speeds = np.sqrt(_sum3(vv[0::3], vv[1::3], vv[2::3]))  # (2, k, n): linear, angular
        slow = speeds < self._rest_limits
        quiet = _all(slow[0] & slow[1], axis=1)
        slow_checks = a["slow_checks"]
        if _any(quiet):
            run_tilt = a["run_tilt"]
            starting = quiet & (slow_checks == 0)
            if _any(starting):
                run_tilt[starting] = tilt[starting]
            turning = quiet & ~starting & _any((tilt - run_tilt) > self.growth_rad, axis=1)
            if _any(turning):
                run_tilt[turning] = tilt[turning]  # still turning: the quiet run starts again here
            slow_checks += 1
            slow_checks[turning] = 1
            if not _all(quiet):
                slow_checks[~quiet] = 0
        else:
            slow_checks[:] = 0

        if step >= self.horizon_steps:
            stood = ~falling
        elif step >= self.settle_steps:
            stood = ~falling & (slow_checks >= s.rest_checks)
        else:
            stood = None
        grace_over = falling & (step >= a["fall_step"] + self.grace_steps) if _any(falling) else None
        if stood is None and grace_over is None:
            return np.zeros(k, dtype=bool)
        done = stood if grace_over is None else grace_over if stood is None else stood | grace_over
        if not _any(done):
            return done
        if stood is not None:
            self.end_step[ids[stood]] = step
        if grace_over is not None:
            self.end_step[ids[grace_over]] = a["fall_step"][grace_over]
            a["block_fell"][grace_over] |= over[grace_over]  # ... and those the collapse carried
        self.final_qpos[ids[done]] = qpos[done]
        for key in self._MUTABLE:
            getattr(self, key)[ids[done]] = a[key][done]
        keep = ~done
        self._ids = ids[keep]
        self._active = {key: value[keep] for key, value in a.items()}
        self._pose0 = {key: value[:, keep] for key, value in p0.items()}
        return done

    def outcomes(self, record_final_poses: bool) -> RolloutOutcomes:
        self._store()
        return RolloutOutcomes(
            fell=self.fell.copy(),
            block_fell=self.block_fell.copy(),
            max_displacement_m=self.maxima[:, 0].copy(),
            max_tilt_deg=np.degrees(self.maxima[:, 1]),
            sim_time_s=self.end_step * self.dt,
            final_poses=qpos_to_poses(self.final_qpos, self.n) if record_final_poses else None,
        )


class _SceneModel:
    """One compiled scene and the engine state reused across calls."""

    def __init__(self, model: mujoco.MjModel, options: EngineOptions):
        self.model = model
        self.options = options
        self._batch: Any = None
        self._data: mujoco.MjData | None = None
        self.expanded = False  # the batch holds per-simulation masses, frictions, centres of mass

    def batch(self, nsim: int) -> Any:
        if self._batch is None or self._batch.nsim < nsim:
            self._batch = _mjbatch.Batch(self.model, nsim=nsim, nthread=self.options.threads)
        return self._batch

    def data(self) -> mujoco.MjData:
        if self._data is None:
            self._data = mujoco.MjData(self.model)
        return self._data


class MujocoBackend(PhysicsBackend):
    """MuJoCo rollouts of stacked boxes; options as :func:`parse_options`.

    Safe to share between threads (calls are serialised); each process should
    have its own backend.
    """

    name = "mujoco"
    supports_parameters = True

    def __init__(self, **options: Any):
        self.options = parse_options(**options)
        self._models: OrderedDict[tuple[Scene, tuple[int, ...], bool], _SceneModel] = OrderedDict()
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
            "iterations": o.iterations,
            "tolerance": o.tolerance,
            "cone": "pyramidal",
            "condim": 3,
            "solref": list(o.solref),
            "solimp": list(o.solimp),
            "contact_margin_m": o.contact_margin_m,
            "contact_preload_m": o.contact_preload_m,
            "snap_tilt_deg": o.snap_tilt_deg,
            "snap_gap_m": o.snap_gap_m,
            "friction": "larger of the two geoms'; table: "
            + ("each block's own" if o.table_friction is None else f"{o.table_friction} (priority)"),
        }

    def close(self) -> None:
        with self._lock:
            self._models.clear()
            self._closed = True

    def model(self, scene: Scene, up_axes: tuple[int, ...] | None = None) -> mujoco.MjModel:
        """The compiled model of ``scene`` (cached), for blocks lying with ``up_axes`` up."""
        with self._lock:
            return self._model(scene, tuple(up_axes or (2,) * scene.n_blocks)).model

    def _model(self, scene: Scene, up_axes: tuple[int, ...], variable: bool = False) -> _SceneModel:
        key = (scene, up_axes, variable)
        entry = self._models.get(key)
        if entry is None:
            entry = _SceneModel(compile_scene(scene, self.options, up_axes, variable), self.options)
            self._models[key] = entry
            while len(self._models) > self.options.model_cache_size:
                self._models.popitem(last=False)
        else:
            self._models.move_to_end(key)
        return entry

    def simulate(self, scene: Scene, poses: np.ndarray, settings: SimSettings,
                 parameters: RolloutParameters | None = None) -> RolloutOutcomes:
        if not isinstance(settings, SimSettings):
            raise InvalidInput(f"must be SimSettings, got {type(settings).__name__}", field="settings")
        validate_scene(scene, self.options)
        poses = validate_poses(scene, poses)
        params = None if parameters is None or parameters.is_empty else parameters.checked(*poses.shape[:2])
        if self.options.snap_tilt_deg > 0 or self.options.snap_gap_m > 0:
            poses = snap_to_contact(scene, poses, self.options.snap_tilt_deg, self.options.snap_gap_m)
        rollouts, n = poses.shape[0], scene.n_blocks
        out = RolloutOutcomes.empty(rollouts, n, settings.record_final_poses)
        if rollouts == 0:
            return out
        run = _run_batch if self.options.driver == "batch" else _run_loop
        # rollouts whose blocks lie on different faces need different models
        axes = up_axes_of(poses)
        groups, group_of = np.unique(axes, axis=0, return_inverse=True)
        group_of = group_of.reshape(-1)
        with self._lock:
            if self._closed:
                raise SimulationFailed("the MuJoCo backend is closed", field="backend")
            for g, group_axes in enumerate(groups):
                entry = self._model(scene, tuple(int(a) for a in group_axes), variable=params is not None)
                rows = np.flatnonzero(group_of == g)
                for start in range(0, rows.size, self.options.max_batch):
                    sel = rows[start : start + self.options.max_batch]
                    part = run(entry, n, poses_to_qpos(poses[sel]), settings, sel,
                               None if params is None else params.rows(sel))
                    out.fell[sel] = part.fell
                    out.block_fell[sel] = part.block_fell
                    out.max_displacement_m[sel] = part.max_displacement_m
                    out.max_tilt_deg[sel] = part.max_tilt_deg
                    out.sim_time_s[sel] = part.sim_time_s
                    if out.final_poses is not None:
                        out.final_poses[sel] = part.final_poses
        return out


def set_parameters(model: mujoco.MjModel, fields: dict[str, np.ndarray], params: RolloutParameters | None) -> None:
    """Write per-rollout physical parameters into model fields of one or more simulations.

    ``fields`` maps body_mass, body_inertia, body_ipos, geom_friction and geom_priority to (k, ...) arrays
    (k simulations); ``params`` has k rows (None: the compiled scene's values). Body i + 1 and geom i + 1 are
    block i (body 0 is the world, geom 0 the table). A block's inertia scales with its mass (a uniform box
    about its centre of mass); a table friction gives the table contact priority, so its value is used as is.
    """
    fields["body_mass"][:] = model.body_mass
    fields["body_inertia"][:] = model.body_inertia
    fields["body_ipos"][:] = model.body_ipos
    fields["geom_friction"][:] = model.geom_friction
    fields["geom_priority"][:] = model.geom_priority
    if params is None:
        return
    if params.mass_kg is not None:
        ratio = params.mass_kg / model.body_mass[1:]
        fields["body_mass"][:, 1:] = params.mass_kg
        fields["body_inertia"][:, 1:] = model.body_inertia[1:] * ratio[..., None]
    if params.com_offset_m is not None:
        fields["body_ipos"][:, 1:] = params.com_offset_m
    if params.friction is not None:
        fields["geom_friction"][:, 1:, 0] = params.friction
    if params.table_friction is not None:
        fields["geom_friction"][:, 0, 0] = params.table_friction
        fields["geom_priority"][:, 0] = 1


_PARAMETER_FIELDS = ("body_mass", "body_inertia", "body_ipos", "geom_friction", "geom_priority")


def _run_batch(
    entry: _SceneModel, n_blocks: int, qpos0: np.ndarray, settings: SimSettings, rows: np.ndarray,
    params: RolloutParameters | None = None,
) -> RolloutOutcomes:
    rollouts = qpos0.shape[0]
    term = Termination(qpos0, n_blocks, settings, entry.options.timestep_s)
    batch = entry.batch(rollouts)
    if params is not None or entry.expanded:  # per-simulation fields, or back to the scene's after such a call
        set_parameters(entry.model, {f: batch.expand(f)[:rollouts] for f in _PARAMETER_FIELDS}, params)
        batch.set_const()
        entry.expanded = True
    ids = np.arange(rollouts, dtype=np.int32)
    qpos, qvel, warning = batch.bind("qpos"), batch.bind("qvel"), batch.warning
    # the fatal counters of this call's rows: all zero after the reset, and a finished row is no longer stepped,
    # so "any of them set" is "any set in a running rollout", one call instead of a gather per check
    fatal_counts = warning[:rollouts, _FATAL_SLICE, 1] if _FATAL_SLICE is not None else None
    try:
        batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        qpos[:rollouts] = qpos0
        check = 0
        all_rows = rollouts == batch.nsim  # the batch has no rows beyond this call's
        while ids.size:
            check += 1
            whole = ids.size == rollouts  # every row of this call still running: slices, not gathers
            batch.step(None if whole and all_rows else ids, nstep=term.steps_before(check))
            if fatal_counts is None or fatal_counts.any():
                bad = (warning[ids][:, _FATAL_IDS, 1] > 0).any(axis=1)
                if bad.any():
                    first = int(ids[np.argmax(bad)])
                    _fail(int(rows[first]), warning[first], term.steps_at(check))
            if whole:
                done = term.check(ids, check, qpos[:rollouts], qvel[:rollouts])
            else:
                done = term.check(ids, check, qpos[ids], qvel[ids])
            if _any(done):
                ids = ids[~done]
    except _mjbatch.SimulationError as exc:
        where = [int(rows[i]) for i in exc.ids[:5]]
        raise SimulationFailed(f"MuJoCo failed in rollouts {where}: {exc}", rollout=where[0]) from exc
    return term.outcomes(settings.record_final_poses)


def _run_loop(
    entry: _SceneModel, n_blocks: int, qpos0: np.ndarray, settings: SimSettings, rows: np.ndarray,
    params: RolloutParameters | None = None,
) -> RolloutOutcomes:
    model, data = entry.model, entry.data()
    term = Termination(qpos0, n_blocks, settings, entry.options.timestep_s)
    for i in range(qpos0.shape[0]):
        if params is not None:  # this rollout's own copy of the model
            model = copy.copy(entry.model)
            set_parameters(model, {f: getattr(model, f)[None] for f in _PARAMETER_FIELDS}, params.rows([i]))
            mujoco.mj_setConst(model, data)
        mujoco.mj_resetData(model, data)
        data.qpos[:] = qpos0[i]
        ids = np.array([i])
        check = 0
        while True:
            check += 1
            for _ in range(term.steps_before(check)):
                mujoco.mj_step(model, data)
            if any(data.warning[int(w)].number for w in _FATAL_WARNINGS):
                counts = np.array([[w.lastinfo, w.number] for w in data.warning])
                _fail(int(rows[i]), counts, term.steps_at(check))
            if term.check(ids, check, data.qpos[None, :], data.qvel[None, :])[0]:
                break
    return term.outcomes(settings.record_final_poses)


def _fail(rollout: int, warning: np.ndarray, step: int) -> None:
    names = [w.name for w in _FATAL_WARNINGS if warning[int(w), 1] > 0]
    raise SimulationFailed(
        f"MuJoCo diverged in rollout {rollout} by step {step} ({', '.join(names)}); check its initial poses "
        "(deep interpenetration, absurd values) or lower timestep_s",
        rollout=rollout,
    )
