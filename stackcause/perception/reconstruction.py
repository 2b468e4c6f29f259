"""From marker sightings to a tower: the pure core of perception (numpy and scipy, no OpenCV, no files).

:func:`reconstruct` turns the markers seen in one view into the tower the model reasons about:

1. **Identify.** Each sighting is looked up in the catalogue; a marker on no block (and not on the
   table board) is an error (:class:`~stackcause.errors.UnknownMarker`), as is a catalogue block none
   of whose markers is seen (:class:`~stackcause.errors.BlockNotSeen`, every such block named) unless
   the caller says it is not in view (``absent``): a tower is never silently reconstructed without one
   of its blocks.
2. **One pose per marker.** Every candidate pose of a marker (a square seen from afar is ambiguous:
   two poses explain its corners almost equally well) gives a candidate pose of its block in the
   table frame. Among the candidates that explain the corners about as well as the best, the
   reconstruction takes for each block the combination whose markers agree best, and, for a block
   seen by one marker, the candidate that lies flattest (blocks rest on faces).
3. **Fuse.** The markers of one block must agree: their block poses within ``agreement_deg`` and,
   without rays, ``agreement_m``; with the corners' viewing rays known (an image, or marker poses in
   the camera frame), the block's pose (6 degrees of freedom) is fitted to all its corners' rays at once
   and every marker must lie within ``agreement_px`` of that fit.
   :class:`~stackcause.errors.MarkersDisagree` names the markers otherwise (a marker on another face or
   position than the catalogue says, or two blocks carrying one block's markers).
4. **Order.** Blocks are listed bottom to top by the height of their lowest point.
5. **Rest.** With rays, each block, bottom to top, is laid flat and moved along its line of sight to
   rest at a level it can rest at (the table, or the top of blocks under it: something carries it
   there and it passes through nothing placed before it; every such level is tried, since its depth
   along the line of sight does not tell), and its x, y and yaw are fitted to its corners' rays there. A marker's distance along the line of sight is the least certain thing a camera
   measures (a 3 cm marker seen 30 px wide puts it a few millimetres off), and a block resting on a
   known support no longer needs it. Whether a block may be laid flat and seated is judged by the rays:
   a block whose corners a resting block cannot explain within ``max_residual_px`` is refused (it leans
   on something, rests on a block not seen, or its catalogue entry is wrong).
6. **Condition.** The tower is conditioned (:func:`stackcause.conditioning.condition_observation`): laid
   flat, pushed apart, re-seated, its corrections reported; beyond the tolerances it refuses. Without
   rays (marker poses in the table frame) this is where tilts and heights are corrected. What rests on
   what comes from the answer's contact patches (:func:`stackcause.equilibrium.supports`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from .. import geometry
from ..conditioning import ConditionedTower, Tolerances, condition_observation, lay_flat
from ..errors import BlockNotSeen, MarkersDisagree, NoTableBoard, PerceptionError, UnknownMarker
from ..tower import Block, Tower
from .camera import TableBoard
from .catalog import BlockSpec, Catalog, MarkerKey, MarkerSpec, marker_corners
from .frames import Transform, fit_rigid, mean_rotation, rotation_about_z, rotation_angle_rad, rotation_from_rotvec
from .markers import MarkerSighting

DEFAULT_AGREEMENT_M = 0.015
DEFAULT_AGREEMENT_DEG = 20.0
DEFAULT_AGREEMENT_PX = 3.0
DEFAULT_MAX_RESIDUAL_PX = 3.0
AMBIGUITY_FACTOR = 4.0  # candidates within this factor of the best reprojection error (plus the slack) stay in
AMBIGUITY_SLACK_PX = 0.5
MAX_COMBINATIONS = 256
TIE_FACTOR = 1.25  # pose hypotheses of one block whose resting residuals are this close explain the view equally well
TIE_SLACK_PX = 0.3
AMBIGUOUS_M = 0.005  # tied hypotheses closer than this are the same answer
LEVEL_TIE_FACTOR = 2.0  # levels whose resting fits are this close (plus the slack) are told apart by nothing but depth
LEVEL_TIE_SLACK_PX = 0.5
LEVEL_TOLERANCE_M = 0.002  # tops this close are one level
PASS_THROUGH_M = 0.010  # footprints of blocks sharing height overlapping more than this: one passes through the other


@dataclass(frozen=True)
class ReconstructionOptions:
    """How strict the reconstruction is. Distances in metres, angles in degrees."""

    agreement_m: float = DEFAULT_AGREEMENT_M
    agreement_deg: float = DEFAULT_AGREEMENT_DEG
    agreement_px: float = DEFAULT_AGREEMENT_PX
    absent: tuple[str, ...] = ()
    ignore_unknown: bool = False
    conditioning: Tolerances = field(default_factory=Tolerances)
    refine: bool = True
    max_residual_px: float = DEFAULT_MAX_RESIDUAL_PX


@dataclass(frozen=True)
class View:
    """Where the sightings were made from: the camera in the table frame, and its pixel scale."""

    table_from_camera: Transform
    source: str  # how the table frame was found
    pixels_per_radian: float | None = None  # converts ray residuals to pixels; None: no image behind the sightings


@dataclass(frozen=True, eq=False)
class PerceivedBlock:
    """What the reconstruction made of one block."""

    name: str
    markers: tuple[str, ...]
    observed_pose: np.ndarray  # (7,), fused from its markers, before conditioning
    pose: np.ndarray  # (7,), in the answer
    disagreement_m: float = 0.0  # largest distance between the block poses its markers give
    disagreement_deg: float = 0.0
    residual_px: float | None = None  # RMS of its corners against the answer's block, from an image
    tilt_deg: float = 0.0  # how far from lying on a face its fused observation was
    moved_m: float = 0.0  # how far it is from its fused observation in the answer (resting, conditioned)
    turned_deg: float = 0.0
    rests_on: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "name": self.name, "markers": list(self.markers),
            "position": [round(float(v), 6) for v in self.pose[:3]],
            "orientation": [round(float(v), 6) for v in self.pose[3:]],
            "observed_position": [round(float(v), 6) for v in self.observed_pose[:3]],
            "observed_orientation": [round(float(v), 6) for v in self.observed_pose[3:]],
            "disagreement_mm": round(self.disagreement_m * 1000, 3), "disagreement_deg": round(self.disagreement_deg, 3),
            "tilt_seen_deg": round(self.tilt_deg, 3), "moved_mm": round(self.moved_m * 1000, 3), "turned_deg": round(self.turned_deg, 3),
            "rests_on": list(self.rests_on),
        }
        if self.residual_px is not None:
            out["residual_px"] = round(self.residual_px, 3)
        return out


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """The perceived tower, how it was obtained, and what was changed on the way."""

    tower: Tower  # conditioned (and refined): what goes to the model
    observation: Tower  # fused from the markers, bottom to top, before conditioning
    conditioning: ConditionedTower  # the observation's conditioning: what was changed and why
    blocks: tuple[PerceivedBlock, ...]  # in tower order
    view: View
    absent: tuple[str, ...] = ()
    ignored: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "tower": self.tower.to_dict(),
            "observation": self.observation.to_dict(),
            "conditioning": self.conditioning.summary(),
            "blocks": [b.to_dict() for b in self.blocks],
            "table_from_camera": self.view.table_from_camera.to_dict(),
            "table_source": self.view.source,
            "absent": list(self.absent),
            "ignored_markers": list(self.ignored),
        }

    def text(self) -> str:
        lines = [f"{self.tower.n_blocks} blocks, bottom to top (table frame from {self.view.source}):"]
        for b in self.blocks:
            p = b.pose
            yaw = math.degrees(_heading(geometry.quat_to_matrix(p[3:7])))
            extra = []
            if b.residual_px is not None:
                extra.append(f"residual {b.residual_px:.2f} px")
            if len(b.markers) > 1:
                extra.append(f"markers agree to {b.disagreement_m * 1000:.1f} mm, {b.disagreement_deg:.1f} deg")
            on = " and ".join("the table" if s == "table" else repr(s) for s in b.rests_on) or "nothing"
            lines.append(f"  {b.name}: x {p[0] * 100:+.2f} cm, y {p[1] * 100:+.2f} cm, z {p[2] * 100:.2f} cm, "
                         f"yaw {yaw:+.1f} deg, on {on}; {len(b.markers)} marker(s)"
                         + (f" ({', '.join(extra)})" if extra else ""))
        if self.conditioning.corrections:
            lines.append("  conditioning: " + "; ".join(c.text() for c in self.conditioning.corrections))
        else:
            lines.append("  conditioning: nothing to correct")
        if self.absent:
            lines.append(f"  not in view (as told): {', '.join(self.absent)}")
        if self.ignored:
            lines.append(f"  ignored unknown markers: {', '.join(self.ignored)}")
        return "\n".join(lines)


def table_from_board_markers(sightings: Sequence[MarkerSighting], board: TableBoard) -> tuple[Transform, str]:
    """The camera's pose in the table frame from the board markers among marker *poses* (no image).

    The corners each marker's pose implies are fitted rigidly (least squares) to where they lie on the
    board. An image is better served by fitting the board's pixel corners (the detection shell does)."""
    keys = set(board.keys())
    seen = [s for s in sightings if s.key in keys]
    if len(seen) < board.min_markers:
        raise NoTableBoard(
            f"{len(seen)} marker(s) of the table board ({board.describe()}) seen; at least {board.min_markers} are needed "
            "to find the table, or give table_from_camera in the camera file", field="camera.board",
            seen=len(seen), limit=board.min_markers)
    src = np.vstack([s.candidates[0].camera_from_marker.apply(marker_corners(board.marker_side_m)) for s in seen])
    dst = np.vstack([board.corners_table(s.key.id) for s in seen])
    fit = fit_rigid(src, dst)
    rms = float(np.sqrt(np.mean(np.sum((fit.apply(src) - dst) ** 2, axis=1))))
    return fit, f"the table board ({len(seen)} of {len(board.ids)} markers, {rms * 1000:.2f} mm rms)"


def reconstruct(sightings: Sequence[MarkerSighting], catalog: Catalog, view: View,
                options: ReconstructionOptions | None = None, board: TableBoard | None = None) -> Reconstruction:
    """The tower seen in ``sightings`` (module docstring). Board markers among them are set aside."""
    opt = options or ReconstructionOptions()
    index = catalog.marker_index()
    board_keys = set(board.keys()) if board is not None else set()
    for key in board_keys & set(index):
        block, _ = index[key]
        raise PerceptionError(f"marker {key} is both on block {block.name!r} and on the table board", field="catalog",
                              marker=str(key))
    for name in opt.absent:
        if name not in catalog.names:
            raise PerceptionError(f"block {name!r} said to be out of view is not in the catalogue "
                                  f"({', '.join(catalog.names)})", field="absent")

    # 1. Identify.
    by_block: dict[str, list[tuple[MarkerSighting, MarkerSpec]]] = {b.name: [] for b in catalog.blocks}
    unknown: list[MarkerSighting] = []
    seen_keys: dict[MarkerKey, MarkerSighting] = {}
    for s in sightings:
        if s.key in board_keys:
            continue
        if s.key in seen_keys:
            raise PerceptionError(f"marker {s.key} is seen twice{seen_keys[s.key].where()} and{s.where()}: "
                                  "two printed copies of one marker cannot both be where the catalogue says",
                                  field="markers", marker=str(s.key))
        seen_keys[s.key] = s
        if s.key not in index:
            unknown.append(s)
            continue
        block, marker = index[s.key]
        by_block[block.name].append((s, marker))
    if unknown and not opt.ignore_unknown:
        listed = ", ".join(f"{s.key}{s.where()}" for s in unknown)
        raise UnknownMarker(f"marker(s) on no catalogue block and not on the table board: {listed}", field="markers",
                            markers=[str(s.key) for s in unknown])
    unseen = [b for b in catalog.blocks if not by_block[b.name] and b.name not in opt.absent]
    if unseen:
        detail = "; ".join(f"{b.name!r} (markers {', '.join(str(m.key.id) for m in b.markers)})" for b in unseen)
        raise BlockNotSeen(
            f"{len(unseen)} catalogue block(s) not seen: {detail}. Occluded or out of view: move the camera, or say "
            "the block is not in the scene (absent)", field="catalog.blocks", blocks=[b.name for b in unseen])
    for name in opt.absent:
        if by_block[name]:
            s, _ = by_block[name][0]
            raise PerceptionError(f"block {name!r} was said to be out of view, but its marker {s.key} is seen{s.where()}",
                                  field="absent", block=name)

    # 2.-3. One pose per block, fused from its markers.
    fused: list[tuple[BlockSpec, list[Transform], float, float, list[tuple[MarkerSighting, MarkerSpec]]]] = []
    for spec in catalog.blocks:
        seen = by_block[spec.name]
        if not seen:
            continue
        pose, dist_m, ang_deg = _fuse_block(spec, seen, view, opt)
        fused.append((spec, pose, dist_m, ang_deg, seen))

    # 4. Order bottom to top; 5. with rays, rest every block on its support along its line of sight.
    def bottom(item: tuple[BlockSpec, list[Transform], Any, Any, Any]) -> float:
        spec, pose = item[0], item[1][0]
        return float(pose.translation_m[2] - 0.5 * np.abs(pose.rotation[2, :]) @ np.array(spec.size_m))

    fused.sort(key=bottom)
    observation = Tower(tuple(spec.block(tuple(poses[0].translation_m), tuple(poses[0].quaternion()))
                              for spec, poses, *_ in fused))
    have_rays = view.pixels_per_radian is not None and all(s.bearings_camera is not None for *_, seen in fused
                                                         for s, _ in seen)
    perceived = observation
    if have_rays and opt.refine:
        # Tilts and heights seen from one view are judged by the rays below (max_residual_px), not by the
        # conditioning's tolerances: a single small marker's tilt and distance are the least certain things it gives.
        rested, chosen = _rest_on_rays([(f[0], f[1], f[4]) for f in fused], observation, view, opt.max_residual_px)
        observation = observation.with_poses(np.array([np.concatenate([f[1][k].translation_m, f[1][k].quaternion()])
                                                       for f, k in zip(fused, chosen)]))
        perceived = observation.with_poses(rested)
    conditioned = condition_observation(perceived, opt.conditioning, field="perceived.blocks")
    tower = conditioned.tower

    residuals: list[float | None] = [None] * tower.n_blocks
    if have_rays:
        for i, (spec, _, _, _, seen) in enumerate(fused):
            pose = Transform.from_pose(tower.poses[i, :3], tower.poses[i, 3:7])
            residuals[i] = _rms_px(_ray_residuals(spec, seen, view, pose), view)
            if residuals[i] > opt.max_residual_px:
                raise PerceptionError(
                    f"block {spec.name!r} resting where the tower puts it would show its markers {residuals[i]:.1f} px rms "
                    f"from where they are seen (limit {opt.max_residual_px:g} px): it leans on something, rests on a "
                    "block not seen, or its catalogue entry (size, marker faces and positions) is wrong",
                    field="perceived.blocks", block=spec.name, residual_px=residuals[i], limit=opt.max_residual_px)

    from ..equilibrium import supports

    names = [b.name for b in tower.blocks]
    rests = [tuple("table" if j is None else names[j] for j in s) for s in supports(tower)]
    blocks = []
    for i, (spec, _, dist_m, ang_deg, seen) in enumerate(fused):
        moved = float(np.linalg.norm(tower.poses[i, :3] - observation.poses[i, :3]))
        turned = math.degrees(rotation_angle_rad(geometry.quat_to_matrix(tower.poses[i, 3:7]),
                                                 geometry.quat_to_matrix(observation.poses[i, 3:7])))
        tilt = math.degrees(float(geometry.tilt_from_vertical_rad(observation.poses[i, 3:7])))
        blocks.append(PerceivedBlock(spec.name, tuple(f"{s.key} ({m.face})" for s, m in seen), observation.poses[i],
                                     tower.poses[i], dist_m, ang_deg, residuals[i], tilt, moved, turned, rests[i]))
    ignored = tuple(str(s.key) for s in unknown)
    return Reconstruction(tower, observation, conditioned, tuple(blocks), view, tuple(opt.absent), ignored)


def _rest_on_rays(blocks: list[tuple[BlockSpec, list[Transform], list[tuple[MarkerSighting, MarkerSpec]]]],
                  observation: Tower, view: View,
                  max_residual_px: float = DEFAULT_MAX_RESIDUAL_PX) -> tuple[np.ndarray, list[int]]:
    """Poses ``(n, 7)``: each block laid flat, resting on what is under it, x, y and yaw fitted to its corners' rays;
    and which of each block's pose hypotheses that came from.

    Bottom to top. A block rests at a level: the table, or the top of a block placed before it. It is
    moved along its line of sight to that height and its x, y and yaw fitted to its corners' rays there;
    the level is possible if the block there rests on something at that level (the table, or blocks
    whose tops are there and whose footprints it overlaps) and passes through no block placed before it
    (footprints overlapping by more than :data:`PASS_THROUGH_M` where their heights overlap). Its
    markers' depth is the least certain thing they give, so it does not choose the level: of the possible
    levels whose resting fits explain the corners (within the residual limit, and within
    :data:`LEVEL_TIE_FACTOR` of the best), one is taken; two at which the tower stands make the view
    ambiguous (an error naming the block and the levels). With none allowed, the best-fitting possible
    level, else the one nearest the markers' depth (the residual check then refuses it). Of a block's
    hypotheses (a single marker's two poses), the one whose resting block explains the rays best wins."""
    sizes = observation.sizes
    poses = observation.poses.copy()
    tops = np.zeros(len(blocks))
    chosen: list[int] = []
    camera = view.table_from_camera.translation_m
    for i, (spec, hypotheses, seen) in enumerate(blocks):
        trials: list[tuple[float, np.ndarray, float, int]] = []
        levels = sorted({0.0, *(round(float(t), 6) for t in tops[:i])})
        for k, hypothesis in enumerate(hypotheses):
            flat, _ = lay_flat(hypothesis.quaternion())
            hz = float(geometry.half_height(sizes[i], flat))
            nearest = min(levels, key=lambda level: abs(level + hz - float(hypothesis.translation_m[2])))
            at_levels = []  # (residual, poses, top, level, possible)
            for level in levels:
                trial = poses.copy()
                z = level + hz
                ray = hypothesis.translation_m - camera
                xy = camera[:2] + ray[:2] * (z - camera[2]) / ray[2] if abs(ray[2]) > 1e-9 else hypothesis.translation_m[:2]
                fit = _fit_resting(spec, seen, view, Transform(geometry.quat_to_matrix(flat), np.array([xy[0], xy[1], z])))
                trial[i, :3], trial[i, 3:7] = fit.translation_m, fit.quaternion()
                residual = _rms_px(_ray_residuals(spec, seen, view, fit), view)
                at_levels.append((residual, trial, z + hz, level, _possible_rest(i, trial, sizes, tops, level)))
            # Levels its rays allow: possible, and explaining the corners within the residual limit. The markers'
            # depth cannot be trusted to choose among them (a far 3 cm marker puts it centimetres off), so two
            # such levels at which the tower seen so far stands make the block ambiguous.
            allowed = [t for t in at_levels if t[4] and t[0] <= max_residual_px]
            if allowed:
                fit_best = min(t[0] for t in allowed)
                allowed = [t for t in allowed if t[0] <= LEVEL_TIE_FACTOR * fit_best + LEVEL_TIE_SLACK_PX]
            if len(allowed) > 1:
                from ..equilibrium import static_margin

                allowed = [t for t in allowed if static_margin(Tower(observation.with_poses(t[1]).blocks[: i + 1])) > 0] or allowed
            if len(allowed) > 1 and _pose_gap_m([(t[0], t[1], t[2], k) for t in allowed], i) > AMBIGUOUS_M:
                levels_text = ", ".join(f"{'on the table' if t[3] == 0 else f'at {t[3] * 100:.1f} cm'} ({t[0]:.2f} px)"
                                        for t in allowed)
                raise PerceptionError(
                    f"block {spec.name!r} is ambiguous from this view: along its line of sight it could rest {levels_text}, "
                    "and its markers' distance from the camera does not tell which; a nearer view, or one that shows "
                    "what it rests on, decides", field="perceived.blocks", block=spec.name)
            chosen_level = allowed[0] if allowed else next(
                (t for t in sorted(at_levels, key=lambda t: t[0]) if t[4]),
                next(t for t in at_levels if t[3] == nearest))
            trials.append((chosen_level[0], chosen_level[1], chosen_level[2], k))
        best = min(trials, key=lambda t: t[0])
        tied = [t for t in trials if t[0] <= TIE_FACTOR * best[0] + TIE_SLACK_PX]
        if len(tied) > 1:
            # One marker seen from afar fits two poses about equally well. A tower seen at rest stands: prefer the
            # pose under which the block is held by what is under it; if that does not decide, say so.
            from ..equilibrium import static_margin

            standing = [t for t in tied if static_margin(Tower(observation.with_poses(t[1]).blocks[: i + 1])) > 0]
            if len(standing) == 1:
                best = standing[0]
            elif _pose_gap_m(tied, i) > AMBIGUOUS_M:
                raise PerceptionError(
                    f"block {spec.name!r} is ambiguous from this view: its one marker seen "
                    f"({seen[0][0].key}{seen[0][0].where()}) fits {len(tied)} poses about equally well "
                    f"({', '.join(f'{t[0]:.2f} px' for t in tied)}) that lie {_pose_gap_m(tied, i) * 1000:.0f} mm apart; "
                    "a view that shows a second marker of it decides", field="perceived.blocks", block=spec.name)
        poses[i], tops[i] = best[1][i], best[2]
        chosen.append(best[3])
    return poses, chosen


def _possible_rest(i: int, poses: np.ndarray, sizes: np.ndarray, tops: np.ndarray, level: float) -> bool:
    """Whether block ``i`` of ``poses`` (the blocks before it placed, their tops ``tops``) rests at ``level``:
    something carries it there and it passes through nothing placed before it."""
    if i == 0:
        return level == 0.0
    axes = geometry.footprint_axes(sizes[: i + 1], poses[: i + 1, 3:7])
    depth = np.array([float(geometry.footprint_overlap_depth(poses[i, :2], axes[i], poses[j, :2], axes[j]))
                      for j in range(i)])
    hz = float(geometry.half_height(sizes[i], poses[i, 3:7]))
    bottoms = tops[:i] - 2 * np.array([float(geometry.half_height(sizes[j], poses[j, 3:7])) for j in range(i)])
    below = tops[:i] <= level + LEVEL_TOLERANCE_M  # blocks under or level with this one's bottom
    carried = np.any(below & (np.abs(tops[:i] - level) <= LEVEL_TOLERANCE_M) & (depth > geometry.OVERLAP_EPS_M))
    if level > 0.0 and not carried:
        return False
    # a block it shares height with (not under it) must not overlap it by more than perception noise
    shares_height = ~below & (bottoms < level + 2 * hz - LEVEL_TOLERANCE_M)
    return not np.any(shares_height & (depth > PASS_THROUGH_M))


def _pose_gap_m(trials: list[tuple[float, np.ndarray, float, int]], i: int) -> float:
    """How far apart the centres of block ``i`` are among the trials."""
    centres = [t[1][i, :3] for t in trials]
    return max(float(np.linalg.norm(a - b)) for a in centres for b in centres)


def _carriers(i: int, poses: np.ndarray, sizes: np.ndarray, beside: np.ndarray) -> tuple[int, ...]:
    axes = geometry.footprint_axes(sizes, poses[:, 3:7])
    return tuple(j for j in range(i) if not beside[i, j] and float(
        geometry.footprint_overlap_depth(poses[i, :2], axes[i], poses[j, :2], axes[j])) > geometry.OVERLAP_EPS_M)


def _rms_px(residuals: np.ndarray, view: View) -> float:
    """RMS over corners of the angle between predicted and seen rays, in pixels."""
    per_corner = np.linalg.norm(residuals.reshape(-1, 3), axis=1)
    return float(np.sqrt(np.mean(per_corner**2)) * (view.pixels_per_radian or 1.0))


def _heading(r: np.ndarray) -> float:
    vertical = int(np.argmax(np.abs(r[2, :])))
    first = [k for k in range(3) if k != vertical][0]
    return float(np.arctan2(r[1, first], r[0, first]))


def _fuse_block(spec: BlockSpec, seen: list[tuple[MarkerSighting, MarkerSpec]], view: View,
                opt: ReconstructionOptions) -> tuple[list[Transform], float, float]:
    """Poses the block may have from its markers (the likeliest first), and how far apart (metres, degrees)
    the markers put it. A block seen by several markers has one; a block seen by one marker has one per
    pose that marker may have (the rays decide between them, :func:`_rest_on_rays`)."""
    options: list[list[Transform]] = []
    for s, m in seen:
        block_from_marker = m.block_from_marker(spec.size_m)
        cands = list(s.candidates)
        errors = [c.reprojection_px for c in cands]
        if all(e is not None for e in errors):
            best = min(errors)  # type: ignore[type-var]
            cands = [c for c, e in zip(cands, errors) if e <= AMBIGUITY_FACTOR * best + AMBIGUITY_SLACK_PX]  # type: ignore[operator]
        options.append([view.table_from_camera @ c.camera_from_marker @ block_from_marker.inverse() for c in cands])
    combos: Any = itertools.product(*options)
    if math.prod(len(o) for o in options) > MAX_COMBINATIONS:
        combos = [tuple(o[0] for o in options)]
    best_combo, best_score = None, math.inf
    for combo in combos:
        spread = sum(rotation_angle_rad(a.rotation, b.rotation) for a, b in itertools.combinations(combo, 2))
        tilt = sum(float(geometry.tilt_from_vertical_rad(p.quaternion())) for p in combo)
        score = spread + 0.1 * tilt if len(combo) > 1 else tilt
        if score < best_score:
            best_combo, best_score = combo, score
    assert best_combo is not None
    rays = view.pixels_per_radian is not None and all(s.bearings_camera is not None for s, _ in seen)
    worst_m, worst_deg = 0.0, 0.0
    for (a, sa), (b, sb) in itertools.combinations(zip(best_combo, [s for s, _ in seen]), 2):
        d = float(np.linalg.norm(a.translation_m - b.translation_m))
        g = math.degrees(rotation_angle_rad(a.rotation, b.rotation))
        worst_m, worst_deg = max(worst_m, d), max(worst_deg, g)
        if g > opt.agreement_deg or (not rays and d > opt.agreement_m):
            raise MarkersDisagree(
                f"markers {sa.key} and {sb.key} of block {spec.name!r} put it {d * 1000:.1f} mm and {g:.1f} degrees apart "
                f"(limits {'' if rays else f'{opt.agreement_m * 1000:g} mm, '}{opt.agreement_deg:g} degrees): is one of "
                "them on another face or position than the catalogue says?", field="catalog", block=spec.name,
                markers=[str(sa.key), str(sb.key)], distance_m=d, angle_deg=g, limit=[opt.agreement_m, opt.agreement_deg])
    if len(seen) == 1:
        hypotheses = sorted(options[0], key=lambda p: float(geometry.tilt_from_vertical_rad(p.quaternion())))
        return ([_fit_free(spec, seen, view, h) for h in hypotheses] if rays else hypotheses[:1]), 0.0, 0.0
    position = np.mean([p.translation_m for p in best_combo], axis=0)
    rotation = mean_rotation([p.rotation for p in best_combo])
    pose = Transform(rotation, position)
    if rays:
        pose = _fit_free(spec, seen, view, pose)
        if len(seen) > 1:
            per_marker = [(_rms_px(_ray_residuals(spec, [sm], view, pose), view), sm[0]) for sm in seen]
            worst_px, worst = max(per_marker, key=lambda e: e[0])
            if worst_px > opt.agreement_px:
                others = ", ".join(str(s.key) for s, _ in seen if s is not worst)
                raise MarkersDisagree(
                    f"marker {worst.key} of block {spec.name!r} is seen {worst_px:.1f} px rms from where its other markers "
                    f"({others}) put it (limit {opt.agreement_px:g} px): is it on another face or position than the "
                    "catalogue says, or are two blocks carrying the same markers?", field="catalog", block=spec.name,
                    markers=[str(s.key) for s, _ in seen], residual_px=worst_px, limit=opt.agreement_px)
    return [pose], worst_m, worst_deg


def _corner_points(spec: BlockSpec, seen: list[tuple[MarkerSighting, MarkerSpec]]) -> np.ndarray:
    """All the block's seen marker corners ``(k, 4, 3)`` in the block frame."""
    return np.stack([m.block_from_marker(spec.size_m).apply(m.corners_marker()) for _, m in seen])


def _observed_rays(seen: list[tuple[MarkerSighting, MarkerSpec]], view: View) -> np.ndarray:
    return np.stack([s.bearings_camera @ view.table_from_camera.rotation.T for s, _ in seen])  # type: ignore[operator]


def _ray_residuals(spec: BlockSpec, seen: list[tuple[MarkerSighting, MarkerSpec]], view: View, pose: Transform) -> np.ndarray:
    """Differences ``(k*4*3,)`` between the unit rays to the block's corners at ``pose`` and those seen (radians, about)."""
    points = pose.apply(_corner_points(spec, seen))
    rays = points - view.table_from_camera.translation_m
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return (rays - _observed_rays(seen, view)).reshape(-1)


def _fit_free(spec: BlockSpec, seen: list[tuple[MarkerSighting, MarkerSpec]], view: View, start: Transform) -> Transform:
    """The block pose (6 degrees of freedom) that best explains all its corners' rays."""
    from scipy.optimize import least_squares

    local = _corner_points(spec, seen)
    observed = _observed_rays(seen, view)
    centre = view.table_from_camera.translation_m

    def pose_of(x: np.ndarray) -> Transform:
        return Transform(rotation_from_rotvec(x[:3]) @ start.rotation, start.translation_m + x[3:])

    def residuals(x: np.ndarray) -> np.ndarray:
        rays = pose_of(x).apply(local) - centre
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        return (rays - observed).reshape(-1)

    fit = least_squares(residuals, np.zeros(6), method="lm", x_scale=np.array([0.05, 0.05, 0.05, 0.005, 0.005, 0.005]))
    return pose_of(fit.x)


def _fit_resting(spec: BlockSpec, seen: list[tuple[MarkerSighting, MarkerSpec]], view: View, start: Transform) -> Transform:
    """The block's x, y and yaw that best explain its corners' rays, lying flat at ``start``'s height."""
    from scipy.optimize import least_squares

    local = _corner_points(spec, seen)
    observed = _observed_rays(seen, view)
    centre = view.table_from_camera.translation_m

    def pose_of(x: np.ndarray) -> Transform:
        return Transform(rotation_about_z(x[2]) @ start.rotation, start.translation_m + np.array([x[0], x[1], 0.0]))

    def residuals(x: np.ndarray) -> np.ndarray:
        rays = pose_of(x).apply(local) - centre
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        return (rays - observed).reshape(-1)

    fit = least_squares(residuals, np.zeros(3), method="lm", x_scale=np.array([0.005, 0.005, 0.05]))
    return pose_of(fit.x)


def block_of(spec: BlockSpec, pose: Transform) -> Block:
    return spec.block(tuple(pose.translation_m), tuple(pose.quaternion()))
