"""Next-best block placement: argmax_a P(Y = stands | z0, do(A = a)) over a grid.

The request names the observed tower, the next block and the noise. Candidates
are an N x N grid of (x, y) positions over the top face of a support block (the
block whose top is highest, unless the request names one), laid out in that
block's own frame (cell centres, so N = 1 is the face's centre and no
candidate sits on an edge), times optional candidate yaws relative to that
frame. The new block is appended as the last block of the scene and released
resting on whatever supports it (:func:`stackcause.geometry.settle_heights`).

Common random numbers: sample k of *every* candidate uses the same sensor draw
(the hidden true tower S0, ``sample_true_states`` at index k) and the same
actuation draw (``ActuationNoise.draw(seed, "actuation", k, 1)`` added to the
commanded x, y and yaw), so candidates are compared on paired samples and a
candidate sampled to the cap has exactly the exhaustive estimate.

Adaptive sampling (on unless ``exhaustive``): every candidate is judged only at
fixed sample counts (the *looks*: 10, 20, 30, 50, 75, then doubling, then the
cap) and only once all of its samples below that count have returned; results
beyond a candidate's stop point are ignored. At a look with s stood of n the
candidate is

- decided exactly if the cap cannot change the verdict any more (s already at
  the number of stood samples the cap needs, or too many falls to reach it);
- *above* if the one-sided Clopper-Pearson lower bound at level ``alpha`` is at
  or over the threshold, *below* if the upper bound is under it;
- otherwise sampled on to the next look, up to the cap, where the estimate
  itself decides (as in the exhaustive grid).

Every decision is a function of one candidate's outcomes on a fixed prefix of
its sample indices, so the answer does not depend on the order results arrive
in, the number of workers, retries, or how candidates were packed into jobs.

Then the strategy picks the pose:

- ``centroid`` (the paper's): the centroid of the cleared candidates (of the
  candidate yaw with most cleared candidates), evaluated again at the cap with
  its own P(stable) and interval, since the cleared set need not be convex.
- ``argmax``: every cleared candidate is sampled to the cap and the highest
  estimate wins (ties: the one nearest the tied candidates' centroid).

When no candidate clears the threshold the answer says so (``cleared`` empty,
``reason``) and gives the best candidate: the candidates that could still be
best (upper bound at or over the best lower bound) are sampled to the cap and
the highest estimate wins.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stackcause import defaults, geometry, stats
from stackcause.errors import InvalidInput, LimitExceeded
from stackcause.conditioning import ConditionedTower
from stackcause.noise import ACTUATION_STREAM, ActuationNoise, SensorNoise, sample_true_states
from stackcause.physics import BlockBody, RolloutOutcomes, Scene, SimSettings
from stackcause.tower import Block, Tower, parse_block

from .evidence import GivenStanding, conditioned_on_standing
from .lattice import in_any_shadow, in_hull, lattice_hull
from .plans import DEFAULT_JOB_ROLLOUTS, RolloutJob, Step
from .requests import (
    MAX_SEED,
    Limits,
    backend_field,
    bool_field,
    check_fields,
    float_field,
    int_field,
    settings_field,
    observation_field,
)
from .stopping import clopper_pearson, judge, looks_for

DEFAULT_GRID = defaults.GRID
DEFAULT_THRESHOLD = defaults.THRESHOLD
DEFAULT_SAMPLES_PER_CANDIDATE = defaults.SAMPLES_PER_CANDIDATE
WAVE_JOBS = 4  # a wave goes out as at least this many jobs (2 workers x 2 credits on the embedded farm) ...
MIN_JOB_ROLLOUTS = 6  # ... of at least this many rollouts each (smaller batches cost more per rollout)
DEFAULT_ALPHA = 0.01  # per look; 0.05 let a near-threshold column flip (docs/placement.md)
MAX_YAWS = 16
STRATEGIES = ("centroid", "argmax")
IMPUTE_MODES = ("convex", "none")
LIKELY_STAND = 0.5  # probe choice only (see PlacementPlan._probes); any value is sound
FIT_TOLERANCE_M = 1e-9


@dataclass(frozen=True)
class PlacementRequest:
    tower: Tower
    block: Block
    support: str | None = None
    grid: int = DEFAULT_GRID
    yaws: tuple[float, ...] = (0.0,)
    threshold: float = DEFAULT_THRESHOLD
    samples_per_candidate: int = DEFAULT_SAMPLES_PER_CANDIDATE
    strategy: str = "centroid"
    exhaustive: bool = False
    impute: str = "convex"
    alpha: float = DEFAULT_ALPHA
    seed: int = 0
    sensor_noise: SensorNoise = field(default_factory=SensorNoise)
    actuation_noise: ActuationNoise = field(default_factory=ActuationNoise)
    backend: str | None = None
    settings: SimSettings = field(default_factory=SimSettings)
    candidates: tuple[tuple[float, float], ...] | None = None  # explicit (u, v) in the support frame, instead of the grid
    given_standing: bool = True  # condition the belief on the observed tower standing (coordinator/evidence.py)
    observation: ConditionedTower | None = None  # what conditioning changed to get ``tower``
    physics_only: bool = False  # simulate every outcome, certify none (coordinator/certify.py)

    @property
    def deterministic(self) -> bool:
        """No sensor and no actuation noise: every sample of a candidate is the same rollout."""
        return self.sensor_noise.is_zero and self.actuation_noise.is_zero


MAX_CANDIDATES = 256

PLACEMENT_FIELDS = {
    "v", "tower", "block", "support", "grid", "candidates", "yaws", "threshold", "samples_per_candidate", "strategy",
    "exhaustive", "impute", "alpha", "seed", "sensor_noise", "actuation_noise", "backend", "settings", "given_standing",
    "conditioning", "physics_only",
}


def parse_placement(data: Any, limits: Limits) -> PlacementRequest:
    """Validate a placement request; errors name the field and the limit."""
    data = check_fields(data, PLACEMENT_FIELDS, {"tower", "block"})
    observation = observation_field(data, limits)
    tower = observation.tower
    block = parse_block(data.get("block"), field="block", require_position=False)
    if "name" not in (data.get("block") or {}):
        block = Block("placed", block.size_m, block.mass_kg, block.position_m, block.orientation_xyzw, block.friction)
    if block.name in {b.name for b in tower.blocks}:
        raise InvalidInput(f"the new block's name {block.name!r} is already a block of the tower", field="block.name")
    if tower.n_blocks + 1 > limits.max_blocks:
        raise LimitExceeded(
            f"the tower and the new block make {tower.n_blocks + 1} blocks; the configured limit is {limits.max_blocks}",
            field="tower.blocks",
            limit=limits.max_blocks,
        )
    support = data.get("support")
    if support is not None:
        if not isinstance(support, str) or support not in {b.name for b in tower.blocks}:
            raise InvalidInput(
                f"must name a block of the tower ({', '.join(b.name for b in tower.blocks)}), got {support!r}",
                field="support",
            )
    strategy = data.get("strategy", defaults.STRATEGY)
    if strategy not in STRATEGIES:
        raise InvalidInput(f"must be one of {', '.join(STRATEGIES)}, got {strategy!r}", field="strategy")
    exhaustive = data.get("exhaustive", False)
    if not isinstance(exhaustive, bool):
        raise InvalidInput("must be a boolean", field="exhaustive")
    impute = data.get("impute", "convex")
    if impute not in IMPUTE_MODES:
        raise InvalidInput(f"must be one of {', '.join(IMPUTE_MODES)}, got {impute!r}", field="impute")
    yaws_data = data.get("yaws", [0.0])
    if not isinstance(yaws_data, list) or not yaws_data:
        raise InvalidInput("must be a non-empty list of yaw angles in radians", field="yaws")
    if len(yaws_data) > MAX_YAWS:
        raise LimitExceeded(f"{len(yaws_data)} candidate yaws is over the limit of {MAX_YAWS}", field="yaws", limit=MAX_YAWS)
    yaws = []
    for k, y in enumerate(yaws_data):
        if isinstance(y, bool) or not isinstance(y, (int, float)) or not math.isfinite(y) or abs(y) > 2 * math.pi:
            raise InvalidInput("must be a finite angle in radians within [-2pi, 2pi]", field=f"yaws[{k}]", limit=2 * math.pi)
        yaws.append(float(y))
    if len(set(yaws)) != len(yaws):
        raise InvalidInput("candidate yaws must be distinct", field="yaws")
    candidates = _candidates_field(data)
    given_standing = data.get("given_standing", defaults.GIVEN_STANDING)
    if not isinstance(given_standing, bool):
        raise InvalidInput("must be a boolean", field="given_standing")
    request = PlacementRequest(
        tower=tower,
        observation=observation,
        physics_only=bool_field(data, "physics_only", False),
        block=block,
        support=support,
        grid=int_field(data, "grid", DEFAULT_GRID, 1, limits.max_grid, limit_name="max_grid"),
        yaws=tuple(yaws),
        threshold=float_field(data, "threshold", DEFAULT_THRESHOLD, 0.0, 1.0),
        samples_per_candidate=int_field(
            data, "samples_per_candidate", DEFAULT_SAMPLES_PER_CANDIDATE, 1, limits.max_samples_per_candidate,
            limit_name="max_samples_per_candidate",
        ),
        strategy=strategy,
        exhaustive=exhaustive,
        impute="none" if exhaustive else impute,
        alpha=float_field(data, "alpha", DEFAULT_ALPHA, 1e-6, 0.5),
        seed=int_field(data, "seed", defaults.SEED, 0, MAX_SEED),
        sensor_noise=SensorNoise.from_dict(data.get("sensor_noise"), "sensor_noise"),
        actuation_noise=ActuationNoise.from_dict(data.get("actuation_noise"), "actuation_noise"),
        backend=backend_field(data),
        settings=settings_field(data),
        candidates=candidates,
        given_standing=given_standing,
    )
    CandidateGrid.build(request)  # the footprint check: fail at validation, not in the plan
    if request.deterministic:  # every sample of a candidate is the same rollout: one is the exact answer
        request = dataclasses.replace(request, samples_per_candidate=1)
    return request


def _candidates_field(data: dict[str, Any]) -> tuple[tuple[float, float], ...] | None:
    """Optional explicit candidate positions [[u, v], ...] (metres, support frame), replacing the grid."""
    raw = data.get("candidates")
    if raw is None:
        return None
    if not isinstance(raw, list) or not raw:
        raise InvalidInput("must be a non-empty list of [u, v] offsets in metres in the support's frame", field="candidates")
    if len(raw) > MAX_CANDIDATES:
        raise LimitExceeded(f"{len(raw)} candidates is over the limit of {MAX_CANDIDATES}", field="candidates",
                            limit=MAX_CANDIDATES)
    out = []
    for k, c in enumerate(raw):
        if (not isinstance(c, list) or len(c) != 2
                or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in c)):
            raise InvalidInput("must be [u, v], two finite numbers in metres", field=f"candidates[{k}]")
        out.append((float(c[0]), float(c[1])))
    return tuple(out)


# --- candidate geometry ------------------------------------------------------------


@dataclass(frozen=True)
class CandidateGrid:
    """Commanded placements: world x, y, yaw and orientation per candidate."""

    support: int
    centre: np.ndarray  # (2,) the support's top-face centre
    frame_yaw: float  # yaw of the support's first footprint axis
    half_extents: tuple[float, float]  # of the support's top face along its axes
    local: np.ndarray  # (G, 2) candidate offsets in the support frame (metres)
    yaw_rel: np.ndarray  # (G,) candidate yaw relative to the support frame
    xy: np.ndarray  # (G, 2) world
    yaw: np.ndarray  # (G,) world yaw of the commanded placement
    quat: np.ndarray  # (G, 4) commanded orientation of the new block
    yaw_index: np.ndarray  # (G,) which of the request's yaws

    @classmethod
    def build(cls, req: PlacementRequest) -> "CandidateGrid":
        tower = req.tower
        tops = tower.poses[:, 2] + geometry.half_height(tower.sizes, tower.poses[:, 3:7])
        if req.support is None:
            # The highest top; among equal tops (within 0.1 mm) the last listed.
            best = float(np.max(tops))
            support = max(i for i in range(tower.n_blocks) if tops[i] >= best - 1e-4)
        else:
            support = [b.name for b in tower.blocks].index(req.support)
        pose = tower.poses[support]
        axes = geometry.footprint_axes(tower.sizes[support], pose[3:7])  # (2, 2) half-axes
        hu, hv = float(np.linalg.norm(axes[0])), float(np.linalg.norm(axes[1]))
        u_hat, v_hat = axes[0] / hu, axes[1] / hv
        frame_yaw = math.atan2(u_hat[1], u_hat[0])
        n = req.grid
        steps = -1.0 + (2.0 * np.arange(n) + 1.0) / n  # cell centres in (-1, 1)
        base_q = np.array(req.block.orientation_xyzw, dtype=float)
        # "Too large for the top face": the block's footprint, in the best of its two
        # alignments with the face, sticks out. Candidate yaws may then overhang.
        b_axes = geometry.footprint_axes(np.array(req.block.size_m), base_q)
        b_ext = sorted(float(np.linalg.norm(a)) for a in b_axes)
        f_ext = sorted((hu, hv))
        if b_ext[0] > f_ext[0] + FIT_TOLERANCE_M or b_ext[1] > f_ext[1] + FIT_TOLERANCE_M:
            raise InvalidInput(
                f"the block's footprint ({2 * b_ext[1] * 100:.1f} x {2 * b_ext[0] * 100:.1f} cm) does not fit the top "
                f"face of {tower.blocks[support].name!r} ({2 * f_ext[1] * 100:.1f} x {2 * f_ext[0] * 100:.1f} cm)",
                field="block.size",
                limit=[2 * f_ext[1], 2 * f_ext[0]],
            )
        if req.candidates is not None:
            positions = list(req.candidates)
            for k, (u, v) in enumerate(positions):
                if abs(u) > hu + FIT_TOLERANCE_M or abs(v) > hv + FIT_TOLERANCE_M:
                    raise InvalidInput(
                        f"candidate ({u:.4f}, {v:.4f}) m is off the top face of {tower.blocks[support].name!r} "
                        f"(|u| <= {hu:.4f}, |v| <= {hv:.4f})", field=f"candidates[{k}]", limit=[hu, hv],
                    )
        else:
            positions = [(steps[i] * hu, steps[j] * hv) for j in range(n) for i in range(n)]  # rows v, columns u
        local, yaw_rel, yaw_index = [], [], []
        for k, yaw in enumerate(req.yaws):
            for uv in positions:
                local.append(uv)
                yaw_rel.append(yaw)
                yaw_index.append(k)
        local_arr = np.array(local, dtype=float)
        yaw_rel_arr = np.array(yaw_rel, dtype=float)
        xy = pose[:2][None, :] + local_arr[:, :1] * u_hat[None, :] + local_arr[:, 1:] * v_hat[None, :]
        yaw_world = frame_yaw + yaw_rel_arr
        quat = geometry.apply_yaw(np.broadcast_to(base_q, (len(local_arr), 4)), yaw_world)
        return cls(support, pose[:2].copy(), frame_yaw, (hu, hv), local_arr, yaw_rel_arr, xy, yaw_world, quat,
                   np.array(yaw_index))

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def to_local(self, xy: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.frame_yaw), math.sin(self.frame_yaw)
        d = np.asarray(xy, dtype=float) - self.centre
        return np.array([d[0] * c + d[1] * s, -d[0] * s + d[1] * c])


# --- the plan ----------------------------------------------------------------------------


@dataclass
class _Candidate:
    stood: np.ndarray  # (cap,) int8: 1 stood, 0 fell, -1 not known
    live: np.ndarray  # (cap,) bool: the sample is in a job not yet returned
    look: int = 0  # index of the next look to judge
    used: int = 0  # samples the verdict (and the estimate) rest on
    verdict: str | None = None  # 'above' | 'below' once decided
    target: int = 0  # samples this candidate needs next (a look, or the cap once topped up)


class PlacementPlan:
    """The placement query as a pure state machine (see the module docstring).

    ``lookahead`` schedules that many looks beyond the one being waited for, so
    workers are not idle between looks; what a decided candidate no longer needs
    is cancelled (or, if it already ran, ignored). Decisions never depend on it.
    """

    kind = "placement"
    impute_early = True  # impute a sample once its part of a wave is in (False: at the wave's end; the same state)

    def __init__(self, request: PlacementRequest, job_rollouts: int = DEFAULT_JOB_ROLLOUTS, lookahead: int = 0,
                 state_indices: np.ndarray | None = None):
        """``state_indices``: the belief's sample indices to use as samples 0, 1, ... (the standing ones, from
        :class:`stackcause.coordinator.evidence.StandingEvidence`); the cap is then their number. None: 0 .. cap - 1."""
        self.request = request
        self.backend = request.backend
        self.job_rollouts = max(1, int(job_rollouts))
        self.lookahead = max(0, int(lookahead))
        self.grid = CandidateGrid.build(request)
        self.cap = request.samples_per_candidate if state_indices is None else len(state_indices)
        if self.cap < 1:
            raise ValueError("a placement plan needs at least one sample")
        self.looks = looks_for(self.cap, request.exhaustive)
        tower = request.tower
        self.scene = Scene(tower.scene.bodies + (BlockBody(request.block.name, request.block.size_m,
                                                           request.block.mass_kg, request.block.friction),))
        self.sizes = np.vstack([tower.sizes, np.array(request.block.size_m)[None, :]])
        idx = np.arange(self.cap)
        states = idx if state_indices is None else np.asarray(state_indices, dtype=np.int64)
        # The exogenous draws, shared by every candidate (common random numbers).
        self._true_states = sample_true_states(tower.poses, tower.sizes, request.sensor_noise, request.seed, states)
        self._actuation = request.actuation_noise.draw(request.seed, ACTUATION_STREAM, idx, 1)[:, 0, :]
        q = self._true_states[..., 3:7]
        self._tower_tops = self._true_states[..., 2] + geometry.half_height(tower.sizes[None], q)
        self._tower_axes = geometry.footprint_axes(tower.sizes[None], q)
        n_grid = len(self.grid)
        self.convex = request.impute == "convex" and not request.exhaustive
        # Outcomes known per (candidate, sample): simulated or imputed; candidates' rows are views.
        self._known_mat = np.full((n_grid, self.cap), -1, dtype=np.int8)
        self._sim = np.full((n_grid, self.cap), -1, dtype=np.int8)  # simulated only
        cell = np.arange(n_grid) % (request.grid * request.grid)
        self._lattice = np.stack([cell % request.grid, cell // request.grid], axis=1).astype(np.int64)
        self._groups = [np.flatnonzero(self.grid.yaw_index == y) for y in range(len(request.yaws))]
        self._dirty: set[int] = set()  # samples with simulated outcomes not yet used for imputation
        self._open = np.zeros(self.cap, dtype=np.int64)  # per sample: segments of live jobs covering it
        self.cands: list[_Candidate] = [
            _Candidate(self._known_mat[c], np.zeros(self.cap, dtype=bool)) for c in range(n_grid)
        ]
        self._extra: _Candidate | None = None  # the centroid, once known
        self._extra_xy: np.ndarray | None = None
        self._extra_quat: np.ndarray | None = None
        self._extra_yaw = 0.0
        self._jobs: dict[int, list[tuple[int, int, int]]] = {}  # key -> segments (candidate, lo, hi)
        self._next_key = 0
        self._planned = 0
        self._done = 0

    def _new_candidate(self) -> _Candidate:
        return _Candidate(np.full(self.cap, -1, dtype=np.int8), np.zeros(self.cap, dtype=bool))

    # -- poses ------------------------------------------------------------------------

    def _command(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        if c < len(self.grid):
            return self.grid.xy[c], self.grid.quat[c]
        assert self._extra_xy is not None and self._extra_quat is not None
        return self._extra_xy, self._extra_quat

    def poses_for(self, c: int, lo: int, hi: int) -> np.ndarray:
        """Initial states of samples [lo, hi) of candidate c: true tower + executed placement."""
        return self._poses([(c, lo, hi)])

    def _poses(self, segments: list[tuple[int, int, int]]) -> np.ndarray:
        """Initial states of several segments at once, the new block dropped onto the true tower.

        The sampled towers are settled already, so only the new block's height is
        computed: the highest top among the blocks its footprint overlaps (or the
        table), exactly what :func:`geometry.settle_heights` gives for the last block.
        """
        idx = np.concatenate([np.arange(lo, hi) for _, lo, hi in segments])
        xy = np.concatenate([np.broadcast_to(self._command(c)[0], (hi - lo, 2)) for c, lo, hi in segments])
        q = np.concatenate([np.broadcast_to(self._command(c)[1], (hi - lo, 4)) for c, lo, hi in segments])
        wa = self._actuation[idx]
        base = self._true_states[idx]
        new = np.zeros((len(idx), 1, 7))
        new[:, 0, 0:2] = xy + wa[:, 0:2]
        new[:, 0, 3:7] = geometry.apply_yaw(q, wa[:, 2])
        size = np.array(self.request.block.size_m)
        axes = geometry.footprint_axes(size[None], new[:, 0, 3:7])
        # the new block against every block of its sample's tower in one call (the same values as pair by pair)
        depth = geometry.footprint_overlap_depth(new[:, :, :2], axes[:, None], base[:, :, :2], self._tower_axes[idx])
        floor = np.max(np.where(depth > geometry.OVERLAP_EPS_M, self._tower_tops[idx], 0.0), axis=1, initial=0.0)
        new[:, 0, 2] = floor + geometry.half_height(size[None], new[:, 0, 3:7])
        return np.concatenate([base, new], axis=1)

    def nominal_z(self, xy: np.ndarray, q: np.ndarray) -> float:
        tower = self.request.tower
        new = np.concatenate([[xy[0], xy[1], 0.0], q])[None, :]
        return float(geometry.settle_heights(self.sizes, np.vstack([tower.poses, new]))[-1, 2])

    # -- jobs ---------------------------------------------------------------------------

    def _cand(self, c: int) -> _Candidate:
        if c < len(self.cands):
            return self.cands[c]
        assert self._extra is not None
        return self._extra

    def _schedule(self, c: int, upto: int, segments: list[tuple[int, int, int]]) -> None:
        """Ask for every sample below ``upto`` that is neither known nor in a live job."""
        cand = self._cand(c)
        missing = (cand.stood[:upto] < 0) & ~cand.live[:upto]
        k = 0
        while k < upto:
            if not missing[k]:
                k += 1
                continue
            j = k
            while j < upto and missing[j]:
                j += 1
            segments.append((c, k, j))
            cand.live[k:j] = True
            k = j

    def _pack(self, segments: list[tuple[int, int, int]]) -> list[RolloutJob]:
        """Segments (of one or several candidates) into jobs of at most ``job_rollouts``, and a wave into at least
        ``WAVE_JOBS`` jobs of about equal size while each keeps ``MIN_JOB_ROLLOUTS`` (a wave in one job would leave
        every other worker idle until it is in). How a wave is split never changes what is decided."""
        jobs: list[RolloutJob] = []
        current: list[tuple[int, int, int]] = []
        size = 0
        total = sum(hi - lo for _, lo, hi in segments)
        count = max(math.ceil(total / self.job_rollouts), min(WAVE_JOBS, total // MIN_JOB_ROLLOUTS), 1)
        limit = max(1, math.ceil(total / count))

        def flush() -> None:
            nonlocal current, size
            if not current:
                return
            poses = self._poses(current)
            key = self._next_key
            self._next_key += 1
            self._jobs[key] = list(current)
            for _, lo, hi in current:
                self._open[lo:hi] += 1
            jobs.append(RolloutJob(key, self.scene, poses, self.request.settings, tag=tuple(current)))
            self._planned += size
            current, size = [], 0

        for c, lo, hi in segments:
            while lo < hi:
                take = min(hi - lo, limit - size)
                current.append((c, lo, lo + take))
                size += take
                lo += take
                if size >= limit:
                    flush()
        flush()
        return jobs

    # -- the protocol ---------------------------------------------------------------------

    def start(self) -> Step:
        segments: list[tuple[int, int, int]] = []
        for c, cand in enumerate(self.cands):
            cand.target = self.looks[0]
            if not self.convex:
                self._schedule(c, self._ahead(cand), segments)
        if self.convex:
            return self._wave_step()
        return Step(jobs=self._pack(segments))

    def _ahead(self, cand: _Candidate) -> int:
        return self.looks[min(len(self.looks) - 1, cand.look + self.lookahead)]

    def on_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> Step:
        segments = self._jobs.pop(job.key, None)
        if segments is None:
            return Step()  # a duplicate, or a job cancelled after it ran
        row = 0
        touched: list[int] = []
        for c, lo, hi in segments:
            cand = self._cand(c)
            m = hi - lo
            cand.stood[lo:hi] = np.where(outcomes.fell[row:row + m], 0, 1)
            cand.live[lo:hi] = False
            if c < len(self.cands):
                self._sim[c, lo:hi] = cand.stood[lo:hi]
                self._dirty.update(range(lo, hi))
            row += m
            if c not in touched:
                touched.append(c)
        for _, lo, hi in segments:
            self._open[lo:hi] -= 1
        self._done += row
        if self.convex:
            # Waves: nothing is judged until every job of the wave is in, so the state after a wave is a
            # function of the wave's outcomes alone. A sample is imputed as soon as every job of the wave
            # that covers it is in: imputing sample k reads and writes column k only, which nothing else
            # of the wave changes any more, so that is the state imputing it at the wave's end would give,
            # for any arrival order (and the work overlaps the jobs still out).
            if self._jobs:
                if self.impute_early:
                    self._impute([k for k in sorted(self._dirty) if self._open[k] == 0])
                return Step()
            return self._wave_step()
        new_segments: list[tuple[int, int, int]] = []
        for c in sorted(touched):
            self._advance(c, new_segments)
        step = Step(jobs=self._pack(new_segments), cancel=self._cancellable())
        if not self._jobs:
            more = self._next_phase()
            assert more is not None
            step.jobs.extend(more)
            if not more:
                step.answer = self.answer()
        return step

    def _known(self, cand: _Candidate) -> int:
        """Length of the prefix of samples whose outcomes are all in."""
        unknown = np.flatnonzero(cand.stood < 0)
        return int(unknown[0]) if unknown.size else self.cap

    def _advance(self, c: int, segments: list[tuple[int, int, int]]) -> None:
        """Judge candidate c at every look its complete prefix now covers; schedule what it needs next."""
        cand = self._cand(c)
        known = self._known(cand)
        if c >= len(self.cands) or cand.verdict is not None:
            # The centroid, or a decided candidate being topped up to the cap.
            if known >= cand.target:
                cand.used = cand.target
                if c < len(self.cands) and cand.used >= self.cap:
                    stood = int(cand.stood[: self.cap].sum())
                    cand.verdict = judge(stood, self.cap, self.cap, self.request.threshold, self.request.alpha)
            return
        while cand.verdict is None and self.looks[cand.look] <= known:
            n = self.looks[cand.look]
            stood = int(cand.stood[:n].sum())
            cand.verdict = judge(stood, n, self.cap, self.request.threshold, self.request.alpha)
            cand.used = n
            cand.target = n  # a later pass over a decided candidate must not reset ``used`` to an older look
            cand.look += 1  # judge() always decides at the cap, so this never runs past the last look
        if cand.verdict is None:
            cand.target = self.looks[cand.look]
            if not self.convex:
                self._schedule(c, self._ahead(cand), segments)

    def _cancellable(self) -> list[int]:
        """Live jobs whose every segment lies beyond what its candidate still needs."""
        out = []
        for key, segments in self._jobs.items():
            if all(self._cand(c).verdict is not None and lo >= self._cand(c).target for c, lo, hi in segments):
                out.append(key)
        for key in out:
            for c, lo, hi in self._jobs.pop(key):
                self._cand(c).live[lo:hi] = False
                self._open[lo:hi] -= 1
        return out

    # -- imputation (impute = "convex") ------------------------------------------------------

    def _wave_step(self) -> Step:
        """Impute, judge, and ask for the next wave of simulations (or finish)."""
        while True:
            self._impute()
            for c in range(len(self.cands)):
                self._advance(c, [])
            if self._extra is not None:
                self._advance(len(self.cands), [])
            segments = self._probes()
            if segments:
                return Step(jobs=self._pack(segments))
            more = self._next_phase()
            if more is None:
                continue
            if more:
                return Step(jobs=more)
            return Step(answer=self.answer())

    def _impute(self, samples: list[int] | None = None) -> None:
        """Fill unknown outcomes that per-sample convexity implies from the simulated ones, for ``samples``
        (default: every sample with new simulated outcomes). Sample k's imputation depends on column k alone."""
        todo = sorted(self._dirty) if samples is None else samples
        for k in todo:
            for cols in self._groups:
                sim = self._sim[cols, k]
                stood = cols[sim == 1]
                unknown = cols[self._known_mat[cols, k] < 0]
                if not len(stood) or not len(unknown):
                    continue
                hull = lattice_hull(self._lattice[stood])
                fell = cols[sim == 0]
                if len(fell) and in_hull(hull, self._lattice[fell]).any():
                    continue  # a convexity conflict in this sample: impute nothing more from it (counted in the answer)
                inside = in_hull(hull, self._lattice[unknown])
                self._known_mat[unknown[inside], k] = 1
                rest = unknown[~inside]
                if len(fell) and len(rest):  # beyond any fall, as seen from the stood hull
                    self._known_mat[rest[in_any_shadow(hull, self._lattice[fell], self._lattice[rest])], k] = 0
        if samples is None:
            self._dirty.clear()
        else:
            self._dirty.difference_update(samples)

    def _probes(self) -> list[tuple[int, int, int]]:
        """The next wave: per sample, simulations that bisect toward the needed unknown outcomes.

        Needed: outcomes below each open candidate's target that are neither
        simulated nor imputed. Per sample and yaw, with no stood outcome yet, the
        anchor (the unknown candidate with the best Laplace estimate so far, ties:
        nearest the grid's centre, then the lower index) is simulated; if it fell,
        a 3 x 3 spread of lattice points over the grid; if nothing stood there
        either, the sample's needed outcomes are simulated directly.
        Otherwise the needed candidates likely to stand (Laplace
        estimate >= 0.5) ask for the vertices of their convex hull (if those stand,
        all of them are imputed), and each needed candidate u unlikely to stand asks
        for the lattice midpoint between u and its nearest known-stood candidate (u
        itself when that midpoint is already known or is that neighbour), so that a
        fall there is imputed for the candidates beyond it.
        """
        n = self.request.grid
        need = np.zeros_like(self._known_mat, dtype=bool)
        for c, cand in enumerate(self.cands):
            if cand.verdict is None or cand.used < cand.target:
                need[c, : cand.target] = self._known_mat[c, : cand.target] < 0
        if not need.any():
            return []
        known = self._known_mat >= 0
        n_known = known.sum(axis=1)
        p_hat = ((self._known_mat == 1).sum(axis=1) + 1.0) / (n_known + 2.0)
        centre = (n - 1) / 2.0
        probe = np.zeros_like(need)
        for k in np.flatnonzero(need.any(axis=0)):
            for cols in self._groups:
                wanted = cols[need[cols, k]]
                if not len(wanted):
                    continue
                col_known = self._known_mat[cols, k]
                stood = cols[col_known == 1]
                if not len(stood):
                    tried = int(np.sum(self._sim[cols, k] >= 0))
                    if tried > 1:
                        probe[wanted, k] = True  # fell at the anchor and the spread: simulate directly
                        continue
                    if tried == 1:
                        # The anchor fell: a spread of 3 x 3 lattice points over the grid, to find a stood one.
                        q = np.unique(np.rint(np.array([1, 3, 5]) * (n - 1) / 6.0).astype(np.int64))
                        spread = cols[0] + (q[:, None] * n + q[None, :]).ravel()
                        probe[spread[self._known_mat[spread, k] < 0], k] = True
                        continue
                    open_ = cols[col_known < 0]
                    dist = np.abs(self._lattice[open_] - centre).sum(axis=1)
                    order = np.lexsort((open_, dist, -p_hat[open_]))
                    probe[open_[order[0]], k] = True
                    continue
                likely = wanted[p_hat[wanted] >= LIKELY_STAND]
                if len(likely):
                    # Expand: the extreme points of the likely-stand set; if they stand, the hull imputes the rest.
                    ext = lattice_hull(self._lattice[likely])
                    probe[cols[0] + ext[:, 1] * n + ext[:, 0], k] = True
                unlikely = wanted[p_hat[wanted] < LIKELY_STAND]
                if len(unlikely):
                    # Bisect from the stood side, so that a fall there is imputed beyond it.
                    lat_s, lat_u = self._lattice[stood], self._lattice[unlikely]
                    d2 = ((lat_u[:, None, :] - lat_s[None, :, :]) ** 2).sum(axis=2)
                    near = lat_s[np.argmin(d2, axis=1)]
                    mid = near + np.trunc((lat_u - near) / 2.0).astype(np.int64)
                    mid_c = cols[0] + mid[:, 1] * n + mid[:, 0]
                    direct = (self._known_mat[mid_c, k] >= 0) | np.all(mid == near, axis=1)
                    probe[np.where(direct, unlikely, mid_c), k] = True
        segments: list[tuple[int, int, int]] = []
        for c in range(len(self.cands)):
            ks = np.flatnonzero(probe[c])
            if not len(ks):
                continue
            breaks = np.flatnonzero(np.diff(ks) > 1)
            starts = np.concatenate([[0], breaks + 1])
            ends = np.concatenate([breaks, [len(ks) - 1]])
            for a, b in zip(starts, ends):
                segments.append((c, int(ks[a]), int(ks[b]) + 1))
                self.cands[c].live[ks[a]:ks[b] + 1] = True
        return segments

    def imputation_counts(self) -> dict[str, int]:
        """Outcomes the estimates rest on, simulated vs imputed; convexity conflicts among the simulated."""
        simulated = imputed = 0
        for c, cand in enumerate(self.cands):
            used = self._sim[c, : cand.used] >= 0
            simulated += int(used.sum())
            imputed += int(cand.used - used.sum())
        conflicts = 0
        for k in range(self.cap):
            for cols in self._groups:
                sim = self._sim[cols, k]
                stood, fell = cols[sim == 1], cols[sim == 0]
                if len(stood) and len(fell):
                    conflicts += int(in_hull(lattice_hull(self._lattice[stood]), self._lattice[fell]).sum())
        return {"simulated": simulated, "imputed": imputed, "conflicts": conflicts}

    # -- after the grid is judged ---------------------------------------------------------

    def cleared(self) -> list[int]:
        return [c for c, cand in enumerate(self.cands) if cand.verdict == "above"]

    def _estimate(self, cand: _Candidate) -> tuple[int, int]:
        n = cand.used
        return int(cand.stood[:n].sum()), n

    def _next_phase(self) -> list[RolloutJob] | None:
        """Top-ups to the cap and the centroid evaluation; [] when the answer is ready."""
        segments: list[tuple[int, int, int]] = []
        cleared = self.cleared()
        if self.request.strategy == "argmax" and cleared:
            wanted = cleared
        elif not cleared:
            wanted = self._contenders()
        else:
            wanted = []
        topped = False
        for c in wanted:
            cand = self.cands[c]
            if cand.used < self.cap:
                cand.target = self.cap
                topped = True
                if not self.convex:
                    self._schedule(c, self.cap, segments)
        if self.convex and topped:
            return None  # the waves fill the top-ups in (imputing what they can)
        if segments:
            return self._pack(segments)
        if self.request.strategy == "centroid" and cleared and self._extra_xy is None:
            yaw_k = self._centroid_yaw(cleared)
            members = [c for c in cleared if self.grid.yaw_index[c] == yaw_k]
            self._extra_xy = self.grid.xy[members].mean(axis=0)
            self._extra_quat = self.grid.quat[members[0]]
            self._extra_yaw = float(self.grid.yaw[members[0]])
            self._extra = self._new_candidate()
            self._extra.target = self.cap
            self._schedule(len(self.cands), self.cap, segments)
            return self._pack(segments)
        return []

    def _centroid_yaw(self, cleared: list[int]) -> int:
        counts = np.bincount(self.grid.yaw_index[cleared], minlength=len(self.request.yaws))
        return int(np.argmax(counts))  # most cleared candidates; ties: the first listed yaw

    def _contenders(self) -> list[int]:
        """Candidates that could still be the best: upper bound at or over the best lower bound."""
        alpha = self.request.alpha
        bounds = [clopper_pearson(*self._estimate(cand), alpha) for cand in self.cands]
        best_lower = max(lo for lo, _ in bounds)
        return [c for c, (_, hi) in enumerate(bounds) if hi >= best_lower]

    def _best(self, among: list[int]) -> int:
        p = np.array([self._estimate(self.cands[c])[0] / max(1, self.cands[c].used) for c in among])
        top = [among[i] for i in np.flatnonzero(p == p.max())]
        if len(top) == 1:
            return top[0]
        centre = self.grid.local[top].mean(axis=0)
        d = np.linalg.norm(self.grid.local[top] - centre, axis=1)
        return top[int(np.argmin(np.round(d, 12)))]  # nearest the tied set's centroid; ties: the lower index

    # -- answer ---------------------------------------------------------------------------

    def progress(self) -> tuple[int, int]:
        return self._done, max(self._planned, self._done)

    def _candidate_dict(self, c: int) -> dict[str, Any]:
        cand = self.cands[c]
        stood, n = self._estimate(cand)
        lo, hi = stats.wilson_interval(stood, n)
        return {
            "x": float(self.grid.xy[c, 0]),
            "y": float(self.grid.xy[c, 1]),
            "yaw": float(self.grid.yaw[c]),
            "u": float(self.grid.local[c, 0]),
            "v": float(self.grid.local[c, 1]),
            "yaw_rel": float(self.grid.yaw_rel[c]),
            "p": stood / n if n else float("nan"),
            "ci": [lo, hi],
            "samples": n,
            "cleared": cand.verdict == "above",
        }

    def answer(self) -> dict[str, Any]:
        req = self.request
        grid = [self._candidate_dict(c) for c in range(len(self.cands))]
        cleared = self.cleared()
        out: dict[str, Any] = {
            "query": "placement",
            "strategy": req.strategy,
            "threshold": req.threshold,
            "cleared": cleared,
            "seed": req.seed,
            "samples_per_candidate": self.cap,
            "adaptive": not req.exhaustive,
            "alpha": req.alpha,
            "looks": list(self.looks),
            "sensor_noise": req.sensor_noise.to_dict(),
            "actuation_noise": req.actuation_noise.to_dict(),
            "block": req.block.to_dict(),
        }
        if cleared and req.strategy == "centroid":
            cand = self._extra
            assert cand is not None
            stood, n = int(cand.stood[:self.cap].sum()), self.cap
            xy, q = self._extra_xy, self._extra_quat
            source = "centroid"
        else:
            c = self._best(cleared if cleared else list(range(len(self.cands))))
            stood, n = self._estimate(self.cands[c])
            xy, q = self.grid.xy[c], self.grid.quat[c]
            source = f"candidate {c}"
        assert xy is not None and q is not None
        local = self.grid.to_local(xy)
        lo, hi = stats.wilson_interval(stood, n)
        yaw = self._extra_yaw if source == "centroid" else float(self.grid.yaw[int(source.split()[1])])
        chosen = {
            "x": float(xy[0]), "y": float(xy[1]), "yaw": yaw, "z": self.nominal_z(xy, q),
            "u": float(local[0]), "v": float(local[1]),
            "orientation": [float(v) for v in q],
            "p_stable": stood / n, "ci": [lo, hi], "samples": n, "source": source,
        }
        out["chosen"] = chosen
        out["p_stable"] = chosen["p_stable"]
        out["ci"] = chosen["ci"]
        if not cleared:
            best = max(grid, key=lambda g: g["p"])["p"]
            out["reason"] = (
                f"no candidate cleared the threshold {req.threshold:g} (best P(stable) = {best:.3f}); "
                "the chosen pose is the best candidate, not a safe placement"
            )
        elif req.strategy == "centroid" and chosen["p_stable"] < req.threshold:
            out["note"] = (
                f"the centroid of the cleared candidates has P(stable) = {chosen['p_stable']:.3f}, under the "
                "threshold: the cleared set is not convex"
            )
        rollouts = sum(c["samples"] for c in grid) + (self.cap if source == "centroid" else 0)
        out["rollouts"] = rollouts
        out["impute"] = req.impute
        counts = self.imputation_counts()
        extra_sims = self.cap if source == "centroid" else 0
        out["outcomes"] = {"simulated": counts["simulated"], "imputed": counts["imputed"]}
        # Rollouts run: in the convex mode every simulated outcome (probes that no estimate
        # rests on included); otherwise what the estimates rest on (lookahead extras that
        # were cancelled or ignored depend on timing and are not counted here).
        out["rollouts_simulated"] = int((self._sim >= 0).sum()) + extra_sims if self.convex else rollouts
        out["imputation_conflicts"] = counts["conflicts"]
        out["rollouts_exhaustive"] = len(grid) * self.cap + (self.cap if source == "centroid" else 0)
        support = req.tower.blocks[self.grid.support]
        out["grid"] = {
            "n": req.grid if req.candidates is None else None,
            "explicit": req.candidates is not None,
            "yaws": list(req.yaws),
            "support": support.name,
            "support_index": self.grid.support,
            "frame": {
                "x": float(self.grid.centre[0]), "y": float(self.grid.centre[1]), "yaw": self.grid.frame_yaw,
                "half_extents": list(self.grid.half_extents),
            },
            "candidates": grid,
        }
        out["deterministic"] = req.deterministic
        if req.deterministic:  # one exact rollout per candidate: no sampling interval
            for est in (*grid, chosen):
                est["ci"] = [est["p"] if "p" in est else est["p_stable"]] * 2
            out["ci"] = chosen["ci"]
        return out


def make_placement_plan(request: PlacementRequest, job_rollouts: int = DEFAULT_JOB_ROLLOUTS,
                        lookahead: int = 0) -> "PlacementPlan | GivenStanding":
    """The placement query's plan: conditioned on the observed tower standing unless the request says not."""

    def build(accepted: np.ndarray | None) -> PlacementPlan:
        return PlacementPlan(request, job_rollouts=job_rollouts, lookahead=lookahead, state_indices=accepted)

    return conditioned_on_standing(request, build, kind=PlacementPlan.kind, wanted=request.samples_per_candidate,
                                   job_rollouts=job_rollouts)


def format_placement(answer: dict[str, Any]) -> str:
    """The answer as a few lines for a terminal."""
    ch = answer["chosen"]
    lo, hi = ch["ci"]
    grid = answer["grid"]
    where = f"on {grid['support']!r}"
    lines = []
    head = answer.get("tower", "placement")
    if answer["cleared"]:
        lines.append(
            f"{head}: place at x = {ch['x'] * 100:+.2f} cm, y = {ch['y'] * 100:+.2f} cm, yaw = {ch['yaw']:+.3f} rad, "
            f"z = {ch['z'] * 100:.2f} cm ({where}, {ch['source']})"
        )
    else:
        lines.append(f"{head}: NO candidate cleared the threshold {answer['threshold']:g}")
        lines.append(f"  {answer['reason']}")
        lines.append(
            f"  best candidate: x = {ch['x'] * 100:+.2f} cm, y = {ch['y'] * 100:+.2f} cm, yaw = {ch['yaw']:+.3f} rad ({where})"
        )
    lines.append(f"  P(stands) = {ch['p_stable']:.3f}  95% CI [{lo:.3f}, {hi:.3f}]  ({ch['samples']} samples)")
    given = answer.get("given_standing")
    if given:
        lines.append(f"  given the observed tower stands: {given['stood']} of {given['draws']} belief samples stood "
                     f"(P = {given['p_tower_stands']:.3f})" + ("" if given["applied"] else ", NOT applied"))
    if "note" in answer:
        lines.append(f"  note: {answer['note']}")
    n_cand = len(grid["candidates"])
    mode = "adaptive" if answer["adaptive"] else "exhaustive"
    lines.append(
        f"  {len(answer['cleared'])}/{n_cand} candidates cleared {answer['threshold']:g} ({answer['strategy']}); "
        f"{answer.get('rollouts_simulated', answer['rollouts'])} rollouts simulated"
        + (f", {answer['rollouts_certified']} certified" if answer.get("rollouts_certified") else "")
        + f" ({mode}; exhaustive {answer['rollouts_exhaustive']}), "
        f"{answer.get('backend', '?')}, seed {answer['seed']}, {answer.get('elapsed_s', 0):.2f} s"
    )
    if answer.get("impute") == "convex" and "outcomes" in answer:
        o = answer["outcomes"]
        lines.append(
            f"  convex imputation: of the {o['simulated'] + o['imputed']} "
            f"grid outcomes the estimates use, {o['simulated']} came from rollouts and {o['imputed']} were imputed "
            f"({answer['imputation_conflicts']} convexity conflicts among the simulated)"
        )
    return "\n".join(lines)
