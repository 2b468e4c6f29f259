"""Post-hoc counterfactual explanations: why did the tower fall (or stand)?

:class:`ExplainPlan` answers ``stackcause/api/v1/explain`` with twin worlds that
share their exogenous draws (design.md section 1):

1. **Abduction** by rejection sampling. Sample k draws the hidden true tower
   ``S0 = z0 + Ws`` (sensor stream, index k) and the actuation noise ``Wa``
   (actuation stream, index k; pinned to, or drawn from its posterior given, a
   logged release pose). The *factual world* (the episode's command executed
   from that true state) is simulated; a sample is accepted when it reproduces
   the observed outcome (and, if given, the observed final poses within their
   tolerance). The accepted samples are the posterior; with rejection their
   weights are equal, so the effective sample size is their count.
2. **Necessity**: for each explanation variable X, the accepted samples are
   simulated again with X at its contrast value x' and every other exogenous
   draw unchanged. ``PN = P(Y_x' = y' | X = x, Y = y)``.
3. **Sufficiency** needs an explicit contrast, because conditioning on the
   whole episode collapses PNS to PN. The contrast used here: *prior worlds*
   (fresh draws j from p(S0 | z0) and p(Wa), index range starting at
   :data:`PRIOR_BASE`) with X at its contrast value; among those with the
   opposite outcome y', X is set to the value abducted from the episode
   (accepted sample ``acc[j mod n_acc]``, every other draw from world j).
   ``PS = P(Y_x = y | X = x', Y = y')`` over those worlds and
   ``PNS = P(Y_x = y, Y_x' = y')`` over all the prior worlds.
4. **Flips**: for the top causes, per accepted sample that flipped, bisection
   over a scale s of the abducted deviation (``x' + s (x - x')``) for the
   largest deviation that still flips the outcome; run as further jobs.
5. **Contrastive search**: P(stands | z0, do(A = a)) over a small grid of
   commands around the episode's command (common random numbers over prior
   worlds), and the nearest command that would have stood with high
   probability: what a search over actions would blame.

Explanation variables and their contrast values (x'):

- ``actuation``: Wa = 0 (the block released exactly at the command).
- ``sensor``: belief equals truth. Sensor noise acts only through the action,
  so the action is *re-planned*: the command is kept relative to the perceived
  supporting block and moved with it onto the true block. The answer is the
  **total effect** (with the action held fixed the world would be unchanged:
  the direct effect is zero by construction).
- ``action``: the commanded x, y moved to the centre of the perceived top face
  of the supporting block (yaw kept). The placement planner's own choice is
  not used (the placement query is built separately); the centred placement is
  the nominal contrast.
- ``block:<name>`` for each block resting on other blocks: x, y centred over
  its supports (orientation kept; every other block stays where it is).

Every world is an ordinary rollout job tagged with its world and variable. The
answer depends only on the outcomes by sample index: phases start when every
job of the previous phase is in, and the next jobs are built from index-ordered
data, so arrival order and worker count never change it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stackcause import geometry, stats
from stackcause.errors import ContradictoryEvidence, InvalidInput
from stackcause.noise import ACTUATION_STREAM, SENSOR_STREAM, normals, perturb_poses
from stackcause.physics import BlockBody, RolloutOutcomes, Scene, SimSettings
from stackcause.tower import Tower

from .episodes import Episode, parse_episode
from .plans import DEFAULT_JOB_ROLLOUTS, RolloutJob, Step, sample_chunks
from .requests import (
    MAX_SEED,
    Limits,
    backend_field,
    check_fields,
    float_field,
    int_field,
    settings_field,
)

PRIOR_BASE = 2**37
"""Sample indices of the prior (contrast) worlds start here, disjoint from the episode's."""

RELEASE_MAX_SD = 8.0
"""A logged release further than this many standard deviations from the command is contradictory."""
FINAL_POSE_GRACE_S = 1.0
"""With final-pose evidence, factual rollouts run this long after a fall so the blocks come to rest."""

_REQUEST_FIELDS = {
    "v", "episode", "samples", "contrast_samples", "seed", "backend", "settings", "variables",
    "flip_samples", "flip_rounds", "flip_top", "grid", "grid_samples", "success_threshold", "given_standing",
    "min_accepted", "max_samples",
}
ROUND_MARGIN = 1.25  # a further abduction round asks for this much more than the acceptance rate says
MAX_SAMPLES_FACTOR = 10  # default max_samples: this many times samples (within the configured limit)


# --- the request --------------------------------------------------------------------


@dataclass(frozen=True)
class ExplainRequest:
    episode: Episode
    samples: int = 1000
    contrast_samples: int = 1000
    seed: int = 0
    backend: str | None = None
    settings: SimSettings = field(default_factory=SimSettings)
    variables: tuple[str, ...] | None = None
    flip_samples: int = 16
    flip_rounds: int = 5
    flip_top: int = 2
    grid: int = 5
    grid_samples: int = 100
    success_threshold: float = 0.95
    given_standing: bool = True  # every world's true tower stood before the placement (the robot saw it standing)
    min_accepted: int | None = None  # draw further abduction rounds until this many samples are consistent
    max_samples: int | None = None  # ... or this many were drawn in all


def parse_explain(data: Any, limits: Limits) -> ExplainRequest:
    data = check_fields(data, _REQUEST_FIELDS, {"episode"})
    episode = parse_episode(data["episode"], limits)
    samples = int_field(data, "samples", 1000, 1, limits.max_explain_samples, limit_name="max_explain_samples")
    variables = data.get("variables")
    if variables is not None:
        known = variable_names(episode)
        if not isinstance(variables, list) or not variables or not all(isinstance(v, str) for v in variables):
            raise InvalidInput("must be a non-empty list of variable names", field="variables")
        for k, v in enumerate(variables):
            if v not in known:
                raise InvalidInput(f"unknown explanation variable {v!r} (known: {', '.join(known)})", field=f"variables[{k}]")
        variables = tuple(dict.fromkeys(variables))
    given_standing = data.get("given_standing", True)
    if not isinstance(given_standing, bool):
        raise InvalidInput("must be a boolean", field="given_standing")
    min_accepted = None
    max_samples = samples
    if data.get("min_accepted") is not None:
        min_accepted = int_field(data, "min_accepted", 1, 1, limits.max_explain_samples,
                                 limit_name="max_explain_samples")
        max_samples = int_field(data, "max_samples", min(limits.max_explain_samples, MAX_SAMPLES_FACTOR * samples),
                                samples, limits.max_explain_samples, limit_name="max_explain_samples")
    elif data.get("max_samples") is not None:
        raise InvalidInput("max_samples bounds the rounds min_accepted asks for; give min_accepted too",
                           field="max_samples")
    return ExplainRequest(
        episode=episode,
        samples=samples,
        contrast_samples=int_field(data, "contrast_samples", samples, 1, limits.max_explain_samples,
                                   limit_name="max_explain_samples"),
        seed=int_field(data, "seed", 0, 0, MAX_SEED),
        backend=backend_field(data),
        settings=settings_field(data),
        variables=variables,
        flip_samples=int_field(data, "flip_samples", 16, 0, 200),
        flip_rounds=int_field(data, "flip_rounds", 5, 1, 12),
        flip_top=int_field(data, "flip_top", 2, 0, 8),
        grid=int_field(data, "grid", 5, 0, 9),
        grid_samples=int_field(data, "grid_samples", min(samples, 100), 1, limits.max_samples_per_candidate,
                               limit_name="max_samples_per_candidate"),
        success_threshold=float_field(data, "success_threshold", 0.95, 0.5, 1.0),
        given_standing=given_standing,
        min_accepted=min_accepted,
        max_samples=max_samples,
    )


# --- the structural model: exogenous draws -> world poses ------------------------


def supports_of(tower: Tower) -> list[list[int]]:
    """For each block, the blocks it rests on (empty: the table)."""
    sizes, poses = tower.sizes, tower.poses
    hz = geometry.half_height(sizes, poses[:, 3:7])
    axes = geometry.footprint_axes(sizes, poses[:, 3:7])
    bottom, top = poses[:, 2] - hz, poses[:, 2] + hz
    out: list[list[int]] = []
    for i in range(tower.n_blocks):
        under = []
        for j in range(i):
            depth = float(geometry.footprint_overlap_depth(poses[i, :2], axes[i], poses[j, :2], axes[j]))
            if depth > geometry.OVERLAP_EPS_M and abs(top[j] - bottom[i]) < 3e-3:
                under.append(j)
        out.append(under)
    return out


def support_block(tower: Tower, xy: tuple[float, float]) -> int:
    """The block the command is placed on: the highest one whose footprint contains it (else the topmost)."""
    axes = geometry.footprint_axes(tower.sizes, tower.poses[:, 3:7])
    corners = geometry.footprint_corners(tower.poses[:, :2], axes)
    hz = geometry.half_height(tower.sizes, tower.poses[:, 3:7])
    tops = tower.poses[:, 2] + hz
    best, best_top = int(np.argmax(tops)), -np.inf
    for i in range(tower.n_blocks):
        if geometry.signed_distance_inside(np.array(xy), corners[i]) >= 0 and tops[i] > best_top:
            best, best_top = i, tops[i]
    return best


def variable_names(ep: Episode) -> list[str]:
    names = ["actuation", "sensor", "action"]
    for i, under in enumerate(supports_of(ep.tower)):
        if under:
            names.append(f"block:{ep.tower.blocks[i].name}")
    return names


class Model:
    """The SCM of one episode: exogenous draws by sample index, and world poses under interventions.

    A variable's *deviation* is its value relative to its contrast value, an
    ``(N, 3)`` array of (dx, dy, dyaw): the actuation noise; the misperception
    of the supporting block (truth minus belief); the command minus the centred
    command; a block's offset from centred over its supports.
    """

    def __init__(self, ep: Episode, seed: int):
        self.ep = ep
        self.seed = seed
        tower = ep.tower
        self.n = tower.n_blocks
        self.z0 = tower.poses
        self.sizes = np.vstack([tower.sizes, np.array(ep.block.size_m)[None]])
        self.scene = Scene(tower.scene.bodies + (BlockBody(ep.block.name, ep.block.size_m, ep.block.mass_kg, ep.block.friction),))
        self.command = np.array(ep.action, dtype=float)
        self.support = support_block(tower, ep.action[:2])
        self.centred = np.array([self.z0[self.support, 0], self.z0[self.support, 1], ep.action[2]])
        self.supports = supports_of(tower)
        self.block_vars = {f"block:{tower.blocks[i].name}": i for i, u in enumerate(self.supports) if u}
        self._release = self._release_posterior()

    # exogenous draws

    def sensor_offsets(self, g: np.ndarray) -> np.ndarray:
        """(N, n, 3): true state minus observation, S0 = z0 + Ws offsets."""
        return self.ep.sensor_noise.draw(self.seed, SENSOR_STREAM, g, self.n)

    def actuation(self, g: np.ndarray, posterior: bool) -> np.ndarray:
        """(N, 3) actuation noise; from its posterior given the logged release for the episode's samples."""
        eps = normals(self.seed, ACTUATION_STREAM, g, 3)
        if posterior and self._release is not None:
            mean, sd = self._release
            return mean[None] + eps * sd[None]
        return eps * self.ep.actuation_noise.sigmas[None]

    def _release_posterior(self) -> tuple[np.ndarray, np.ndarray] | None:
        rel = self.ep.release
        if rel is None:
            return None
        r = np.array([rel.x_m, rel.y_m, rel.yaw_rad]) - self.command
        r[2] = (r[2] + math.pi) % (2 * math.pi) - math.pi
        prior = self.ep.actuation_noise.sigmas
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

    # deviations (abducted values relative to nominal)

    def deviation(self, var: str, ws: np.ndarray, wa: np.ndarray) -> np.ndarray:
        N = ws.shape[0]
        if var == "actuation":
            return wa.copy()
        if var == "sensor":
            return ws[:, self.support, :].copy()
        if var == "action":
            return np.broadcast_to(self.command - self.centred, (N, 3)).copy()
        i = self.block_vars[var]
        truth = self.z0[None, :, :2] + ws[..., :2]
        dev = np.zeros((N, 3))
        dev[:, :2] = truth[:, i] - truth[:, self.supports[i]].mean(axis=1)
        return dev

    def trivial(self, var: str) -> bool:
        """True when the variable sits at its contrast value in every sample: Y_x' = Y_x exactly."""
        ep = self.ep
        if var == "actuation":
            return ep.actuation_noise.is_zero and (self._release is None or not np.any(self._release[0]))
        if var == "sensor":
            return ep.sensor_noise.is_zero
        if var == "action":
            return not np.any(self.command - self.centred)
        return False

    # worlds

    def poses(self, g: np.ndarray, *, posterior: bool, var: str | None = None, value: np.ndarray | None = None,
              action: np.ndarray | None = None) -> np.ndarray:
        """Initial poses ``(N, n + 1, 7)`` of the worlds of samples ``g``, with ``var`` set to deviation ``value``."""
        g = np.asarray(g)
        ws = self.sensor_offsets(g)
        wa = self.actuation(g, posterior)
        N = len(g)
        truth = perturb_poses(np.broadcast_to(self.z0, (N,) + self.z0.shape), ws)
        command = np.broadcast_to(self.command if action is None else action, (N, 3)).copy()
        misperception = ws[:, self.support, :]
        if var == "actuation":
            wa = value
        elif var == "action":
            command = self.centred[None] + value
        elif var == "sensor":
            misperception = value
        elif var is not None:
            i = self.block_vars[var]
            truth[:, i, :2] = truth[:, self.supports[i], :2].mean(axis=1) + value[:, :2]
        # Re-plan: the command is kept relative to the perceived support; the belief
        # of the support is truth minus misperception (= z0 in the factual world).
        belief_shift = ws[:, self.support, :] - misperception
        rel = command[:, :2] - self.z0[self.support, :2][None]
        c, s = np.cos(belief_shift[:, 2]), np.sin(belief_shift[:, 2])
        command[:, 0] = self.z0[self.support, 0] + belief_shift[:, 0] + c * rel[:, 0] - s * rel[:, 1]
        command[:, 1] = self.z0[self.support, 1] + belief_shift[:, 1] + s * rel[:, 0] + c * rel[:, 1]
        command[:, 2] += belief_shift[:, 2]
        placed = np.zeros((N, 1, 7))
        placed[:, 0, 0] = command[:, 0] + wa[:, 0]
        placed[:, 0, 1] = command[:, 1] + wa[:, 1]
        placed[:, 0, 3:7] = geometry.yaw_quat(command[:, 2] + wa[:, 2])
        world = geometry.settle_heights(self.sizes, np.concatenate([truth, placed], axis=1))
        # A release that misses the tower drops from the height of its support's top, as it would.
        hz = geometry.half_height(self.sizes, world[..., 3:7])
        support_top = world[:, self.support, 2] + hz[:, self.support]
        world[:, -1, 2] = np.maximum(world[:, -1, 2], support_top + hz[:, -1])
        return world

    def tower_poses(self, g: np.ndarray) -> np.ndarray:
        """``(N, n, 7)``: the true tower S0 of samples ``g`` alone, before the placement (settled)."""
        g = np.asarray(g)
        truth = perturb_poses(np.broadcast_to(self.z0, (len(g),) + self.z0.shape), self.sensor_offsets(g))
        return geometry.settle_heights(self.sizes[: self.n], truth)

    def deviations(self, var: str, g: np.ndarray, posterior: bool) -> np.ndarray:
        g = np.asarray(g)
        return self.deviation(var, self.sensor_offsets(g), self.actuation(g, posterior))

    def grid(self, points: int) -> list[np.ndarray]:
        """Commands on a points x points grid around the command, on the perceived support's top face."""
        if points <= 0:
            return []
        tower = self.ep.tower
        axes = geometry.footprint_axes(tower.sizes[self.support], tower.poses[self.support, 3:7])
        corners = geometry.footprint_corners(tower.poses[self.support, :2], axes)
        half = float(np.min(np.linalg.norm(axes, axis=-1)))
        step = half / 5.0
        offsets = (np.arange(points) - (points - 1) / 2) * step
        out = [self.command.copy()]
        for dy in offsets:
            for dx in offsets:
                if dx == 0 and dy == 0:
                    continue
                cand = self.command + np.array([dx, dy, 0.0])
                if geometry.signed_distance_inside(cand[:2], corners) >= 0:
                    out.append(cand)
        return out


# --- the plan ------------------------------------------------------------------------


@dataclass(frozen=True)
class WorldTag:
    """What a job simulates: which world, for which variable, for which samples."""

    world: str  # factual | necessity | contrast | sufficiency | grid | flip | picture
    variable: str | None
    samples: tuple[int, ...]  # positions within the world's sample list
    candidate: int | None = None


class ExplainPlan:
    """Twin-world explanation of one episode as a QueryPlan (see the module docstring)."""

    kind = "explain"

    def __init__(self, request: ExplainRequest, job_rollouts: int = DEFAULT_JOB_ROLLOUTS):
        self.request = request
        self.backend = request.backend
        self.job_rollouts = job_rollouts
        ep = request.episode
        self.model = Model(ep, request.seed)
        self.y = ep.fell
        self.variables = list(request.variables or variable_names(ep))
        self.active = [v for v in self.variables if not self.model.trivial(v)]
        self._keys = 0
        self._pending: set[int] = set()
        self._planned = 0
        self._done = 0
        self.phase = ""
        # world -> variable -> arrays by position in that world's sample list
        self.fell: dict[tuple[str, Any], np.ndarray] = {}
        self.final: dict[tuple[str, Any], np.ndarray] = {}
        self.g: dict[tuple[str, Any], np.ndarray] = {}  # stream indices of each world's samples
        self.values: dict[tuple[str, Any], np.ndarray] = {}
        self.extra_settings = request.settings
        if ep.final_poses is not None:
            self.factual_settings = SimSettings(**{**request.settings.to_dict(), "record_final_poses": True,
                                                   "fall_grace_s": max(request.settings.fall_grace_s, FINAL_POSE_GRACE_S)})
        else:
            self.factual_settings = request.settings
        self.grid_commands = self.model.grid(request.grid)
        self.flip: dict[str, dict[str, np.ndarray]] = {}
        self.flip_round = 0
        self.drawn = 0  # abduction samples drawn so far (indices 0 .. drawn - 1)
        self.rounds = 0  # further abduction rounds drawn (min_accepted)

    # -- job bookkeeping ----------------------------------------------------------

    def _world(self, name: str, var: Any, g: np.ndarray, poses: np.ndarray, settings: SimSettings,
               values: np.ndarray | None = None, scene: Scene | None = None) -> list[RolloutJob]:
        key = (name, var)
        self.g[key] = np.asarray(g)
        self.fell[key] = np.zeros(len(g), dtype=bool)
        if values is not None:
            self.values[key] = values
        if settings.record_final_poses:
            self.final[key] = np.zeros((len(g), self.model.n + 1, 7))
        jobs = []
        for chunk in sample_chunks(len(g), self.job_rollouts):
            jobs.append(RolloutJob(self._keys, scene or self.model.scene, poses[chunk], settings,
                                   tag=WorldTag(name, None if isinstance(var, tuple) else var,
                                                tuple(int(c) for c in chunk), var[1] if isinstance(var, tuple) else None)))
            self._pending.add(self._keys)
            self._keys += 1
            self._planned += len(chunk)
        return jobs

    def start(self) -> Step:
        req, m = self.request, self.model
        self.phase = "abduction"
        jobs = self._abduction_round(0, req.samples)
        prior = PRIOR_BASE + np.arange(req.contrast_samples)
        for var in self.active:
            zero = np.zeros((len(prior), 3))
            jobs += self._world("contrast", var, prior, m.poses(prior, posterior=False, var=var, value=zero), req.settings)
        grid_g = PRIOR_BASE + np.arange(req.grid_samples)
        for c, cmd in enumerate(self.grid_commands):
            jobs += self._world("grid", ("grid", c), grid_g, m.poses(grid_g, posterior=False, action=cmd), req.settings)
        if req.given_standing:
            # The tower alone under do(A = NULL), for the episode's samples and the prior worlds: a world
            # counts only if its tower stood before the placement, as the robot saw it.
            before = SimSettings(**{**req.settings.to_dict(), "record_final_poses": False})
            tower_scene = req.episode.tower.scene
            prior_all = PRIOR_BASE + np.arange(max(req.contrast_samples, req.grid_samples))
            jobs += self._world("before", "prior", prior_all, m.tower_poses(prior_all), before, scene=tower_scene)
        return Step(jobs=jobs)

    def _abduction_round(self, lo: int, hi: int) -> list[RolloutJob]:
        """Factual worlds (and, with given_standing, the tower alone) of abduction samples [lo, hi)."""
        req, m = self.request, self.model
        g = np.arange(lo, hi)
        first = lo == 0
        var_f = None if first else ("factual", self.rounds)
        jobs = self._world("factual", var_f, g, m.poses(g, posterior=True), self.factual_settings)
        if req.given_standing:
            before = SimSettings(**{**req.settings.to_dict(), "record_final_poses": False})
            var_b = "samples" if first else ("before", self.rounds)
            jobs += self._world("before", var_b, g, m.tower_poses(g), before, scene=req.episode.tower.scene)
        self.drawn = hi
        return jobs

    def _merge_round(self) -> None:
        """Append the last abduction round's worlds to the episode's sample lists (index order kept)."""
        for base, extra in ((("factual", None), ("factual", ("factual", self.rounds))),
                            (("before", "samples"), ("before", ("before", self.rounds)))):
            if extra not in self.fell:
                continue
            self.fell[base] = np.concatenate([self.fell[base], self.fell.pop(extra)])
            self.g[base] = np.concatenate([self.g[base], self.g.pop(extra)])
            if extra in self.final:
                self.final[base] = np.concatenate([self.final[base], self.final.pop(extra)])

    def _more_samples(self) -> Step | None:
        """Another abduction round while fewer than ``min_accepted`` are consistent and draws remain."""
        req = self.request
        if req.min_accepted is None:
            return None
        n_acc = len(self.accepted())
        if n_acc >= req.min_accepted or self.drawn >= req.max_samples:
            return None
        rate = max(n_acc, 1) / self.drawn
        size = max(math.ceil(req.samples / 4), math.ceil((req.min_accepted - n_acc) / rate * ROUND_MARGIN))
        self.rounds += 1
        return Step(jobs=self._abduction_round(self.drawn, min(req.max_samples, self.drawn + size)))

    def _stood_before(self, which: str, n: int) -> np.ndarray:
        """Whether the first n worlds of ``which`` (samples | prior) had a tower standing before the placement."""
        if not self.request.given_standing:
            return np.ones(n, dtype=bool)
        return ~self.fell[("before", which)][:n]

    def on_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> Step:
        if job.key not in self._pending:
            return Step()
        self._pending.discard(job.key)
        self._done += job.rollouts
        tag: WorldTag = job.tag
        key = (tag.world, (tag.world, tag.candidate) if tag.candidate is not None else tag.variable)
        pos = np.array(tag.samples)
        self.fell[key][pos] = outcomes.fell
        if key in self.final and outcomes.final_poses is not None:
            self.final[key][pos] = outcomes.final_poses
        if self._pending:
            return Step()
        return self._next_phase()

    def progress(self) -> tuple[int, int]:
        return self._done, self._planned

    # -- phases ---------------------------------------------------------------------

    def _next_phase(self) -> Step:
        if self.phase == "abduction":
            self._merge_round()
            more = self._more_samples()
            return more if more is not None else self._start_twins()
        if self.phase == "twins":
            return self._start_flips()
        if self.phase == "flips":
            step = self._flip_round_done()
            if step is not None:
                return step
        return Step(answer=self.answer())

    def accepted(self) -> np.ndarray:
        fell = self.fell[("factual", None)]
        ok = (fell == self.y) & self._stood_before("samples", len(fell))
        ev = self.request.episode.final_poses
        if ev is not None:
            final = self.final[("factual", None)]
            for i, xyz in ev.positions:
                ok &= np.linalg.norm(final[:, i, :3] - np.array(xyz)[None], axis=1) <= ev.tolerance_m
        return np.flatnonzero(ok)

    def _start_twins(self) -> Step:
        req, m = self.request, self.model
        acc = self.accepted()
        if len(acc) == 0:
            evidence = "outcome" + (" and evidence" if req.episode.release or req.episode.final_poses else "")
            if req.given_standing:
                evidence += " with the tower standing before the placement"
            raise ContradictoryEvidence(
                f"none of {self.drawn} samples of the model reproduces the observed {evidence} "
                f"(the tower {req.episode.outcome}): its probability is below "
                f"{stats.wilson_interval(0, self.drawn)[1]:.2g} at 95%, and likely zero. Check the episode "
                "(noise models, command, outcome) or ask for more samples",
                field="episode", samples=self.drawn)
        self.acc = acc
        self.phase = "twins"
        jobs: list[RolloutJob] = []
        for var in self.active:
            zero = np.zeros((len(acc), 3))
            jobs += self._world("necessity", var, acc, m.poses(acc, posterior=True, var=var, value=zero), req.settings)
            contrast_fell = self.fell[("contrast", var)]
            # prior worlds (whose tower stood before the placement) with the opposite outcome at x'
            flipped = np.flatnonzero((contrast_fell != self.y) & self._stood_before("prior", len(contrast_fell)))
            if len(flipped):
                g = self.g[("contrast", var)][flipped]
                partner = acc[flipped % len(acc)]
                values = m.deviations(var, partner, posterior=True)
                jobs += self._world("sufficiency", var, g, m.poses(g, posterior=False, var=var, value=values),
                                    req.settings, values=values)
                self.values[("sufficiency_pos", var)] = flipped
        return Step(jobs=jobs) if jobs else self._next_phase()

    def _start_flips(self) -> Step:
        req, m = self.request, self.model
        self.phase = "flips"
        ranked = self._ranked()
        self.flip_vars = [c["variable"] for c in ranked[: req.flip_top] if c["pn"]["value"] and c["pn"]["value"] > 0
                          and c["variable"] in self.active]
        for var in self.flip_vars:
            nec = self.fell[("necessity", var)]
            flipped = self.acc[np.flatnonzero(nec != self.y)][: req.flip_samples]
            if len(flipped) == 0:
                continue
            self.flip[var] = {"g": flipped, "dev": m.deviations(var, flipped, posterior=True),
                              "lo": np.zeros(len(flipped)), "hi": np.ones(len(flipped))}
        jobs = self._flip_jobs() + self._picture_jobs(ranked)
        return Step(jobs=jobs) if jobs else self._next_phase()

    def _flip_jobs(self) -> list[RolloutJob]:
        jobs: list[RolloutJob] = []
        if self.flip_round >= self.request.flip_rounds:
            return jobs
        for var, f in self.flip.items():
            mid = 0.5 * (f["lo"] + f["hi"])
            f["mid"] = mid
            poses = self.model.poses(f["g"], posterior=True, var=var, value=f["dev"] * mid[:, None])
            jobs += self._world("flip", var, f["g"], poses, self.request.settings)
        return jobs

    def _flip_round_done(self) -> Step | None:
        if not self.flip or self.flip_round >= self.request.flip_rounds:
            return None
        for var, f in self.flip.items():
            flipped = self.fell[("flip", var)] != self.y
            f["lo"] = np.where(flipped, f["mid"], f["lo"])
            f["hi"] = np.where(flipped, f["hi"], f["mid"])
        self.flip_round += 1
        jobs = self._flip_jobs()
        return Step(jobs=jobs) if jobs else None

    def _picture_jobs(self, ranked: list[dict[str, Any]]) -> list[RolloutJob]:
        """Factual and counterfactual worlds of one sample for the top cause, with final poses."""
        top = ranked[0]["variable"] if ranked else None
        self.picture_var = None
        if top is None or top not in self.active:
            return []
        nec = self.fell[("necessity", top)]
        idx = np.flatnonzero(nec != self.y)
        k = self.acc[idx[0]] if len(idx) else self.acc[0]
        self.picture_var, self.picture_sample = top, int(k)
        settings = SimSettings(**{**self.request.settings.to_dict(), "record_final_poses": True,
                                  "fall_grace_s": max(self.request.settings.fall_grace_s, FINAL_POSE_GRACE_S)})
        g = np.array([k])
        m = self.model
        self.picture_initial = {"factual": m.poses(g, posterior=True)[0],
                                "counterfactual": m.poses(g, posterior=True, var=top, value=np.zeros((1, 3)))[0]}
        jobs = self._world("picture", ("picture", 0), g, self.picture_initial["factual"][None], settings)
        jobs += self._world("picture", ("picture", 1), g, self.picture_initial["counterfactual"][None], settings)
        return jobs

    # -- the answer -----------------------------------------------------------------

    def _estimates(self, var: str) -> dict[str, Any]:
        acc = self.acc
        M = int(self._stood_before("prior", self.request.contrast_samples).sum())
        if var not in self.active:
            # X is at its contrast value in every sample: the counterfactual world is the factual one.
            return {"pn": _est(0, len(acc)), "ps": _est(None, 0), "pns": _est(0, M), "trivial": True}
        nec = self.fell[("necessity", var)]
        pn_count = int(np.sum(nec != self.y))
        contrast = self.fell[("contrast", var)]
        flipped = np.flatnonzero((contrast != self.y) & self._stood_before("prior", len(contrast)))
        suff = self.fell.get(("sufficiency", var))
        ps_count = int(np.sum(suff == self.y)) if suff is not None else 0
        return {"pn": _est(pn_count, len(acc)), "ps": _est(ps_count, len(flipped)), "pns": _est(ps_count, M),
                "trivial": False}

    def _ranked(self) -> list[dict[str, Any]]:
        causes = []
        m = self.model
        for var in self.variables:
            est = self._estimates(var)
            dev = m.deviations(var, self.acc, posterior=True)
            causes.append({"variable": var, "label": _label(var), **est, "value": _summary(dev),
                           "nominal": _nominal(var)})
        causes.sort(key=lambda c: (-(c["pns"]["value"] or 0.0), -(c["pn"]["value"] or 0.0), c["variable"]))
        return causes

    def answer(self) -> dict[str, Any]:
        req, ep = self.request, self.request.episode
        causes = self._ranked()
        for c in causes:
            c["flip"] = self._flip_summary(c["variable"])
        separated = None
        if len(causes) >= 2:
            separated = bool(causes[0]["pns"]["ci"][0] > causes[1]["pns"]["ci"][1])
        contrastive = self._contrastive()
        rollouts = self._done
        return {
            "query": "explain",
            "episode": ep.name,
            "outcome": ep.outcome,
            "seed": req.seed,
            "samples": self.drawn,
            "abduction_rounds": self.rounds + 1,
            "contrast_samples": req.contrast_samples,
            "given_standing": self._given_standing_summary(),
            "accepted": int(len(self.acc)),
            "effective_sample_size": float(len(self.acc)),
            "acceptance_rate": len(self.acc) / self.drawn,
            "evidence": [e for e, on in (("outcome", True), ("release_pose", ep.release is not None),
                                         ("final_poses", ep.final_poses is not None)) if on],
            "method": {
                "abduction": "rejection sampling: equal weights, effective sample size = accepted samples"
                + ("; actuation noise drawn from its posterior given the logged release" if ep.release else ""),
                "sufficiency_contrast": "prior worlds (fresh draws from p(S0 | z0), p(Wa)) with X at its contrast "
                "value and the opposite outcome, then X set to a value abducted from the episode",
                "sensor_effect": "total effect: the action is re-planned on the true tower (kept relative to the "
                "perceived supporting block); with the action held fixed the effect would be zero",
                "action_contrast": "centred on the perceived top face of the supporting block (yaw kept); the "
                "placement planner's choice is not used",
                "block_contrast": "centred in x, y over its supports, orientation kept, other blocks unmoved",
            },
            "causes": causes,
            "top_cause": causes[0]["variable"] if causes else None,
            "top_separated": separated,
            "contrastive": contrastive,
            "summary": self._sentence(causes, contrastive),
            "picture": self._picture(),
            "rollouts": rollouts,
            "worlds": self._world_counts(),
            "support_block": ep.tower.blocks[self.model.support].name,
        }

    def _given_standing_summary(self) -> dict[str, Any] | None:
        """How many of the episode's samples and of the prior worlds had a tower standing before the placement."""
        if not self.request.given_standing:
            return None
        samples, prior = self.fell[("before", "samples")], self.fell[("before", "prior")]
        return {"samples": int(len(samples)), "samples_stood": int((~samples).sum()),
                "prior_worlds": int(len(prior)), "prior_stood": int((~prior).sum()),
                "p_tower_stands": float((~prior).mean())}

    def _flip_summary(self, var: str) -> dict[str, Any] | None:
        f = self.flip.get(var)
        if f is None:
            return None
        mag = np.linalg.norm(f["dev"][:, :2], axis=1)
        threshold = 0.5 * (f["lo"] + f["hi"])
        at = threshold * mag  # the largest deviation that still flips the outcome
        change = (1 - threshold) * mag
        return {
            "samples": int(len(mag)),
            "rounds": self.flip_round,
            "scale": _quantiles(threshold),
            "flips_below_m": _quantiles(at),
            "change_m": _quantiles(change),
            "meaning": "scale the abducted deviation towards the contrast value: the outcome flips once the "
            "deviation is below flips_below_m, a change of change_m (median and 10-90% over samples)",
        }

    def _contrastive(self) -> dict[str, Any] | None:
        if not self.grid_commands:
            return None
        cands = []
        standing = self._stood_before("prior", self.request.grid_samples)
        n = int(standing.sum())
        if n == 0:
            return None
        for c, cmd in enumerate(self.grid_commands):
            stood = int(np.sum(~self.fell[("grid", ("grid", c))] & standing))
            lo, hi = stats.wilson_interval(stood, n)
            cands.append({"x": float(cmd[0]), "y": float(cmd[1]), "yaw": float(cmd[2]),
                          "distance_m": float(np.hypot(*(cmd[:2] - self.model.command[:2]))),
                          "p_stands": stood / n, "ci": [lo, hi]})
        command = cands[0]
        thr = self.request.success_threshold
        better = [c for c in cands[1:] if c["p_stands"] >= thr and c["p_stands"] > command["p_stands"]]
        nearest = min(better, key=lambda c: (c["distance_m"], -c["p_stands"], c["x"], c["y"])) if better else None
        best = max(cands, key=lambda c: (c["p_stands"], -c["distance_m"]))
        return {"command": command, "nearest_success": nearest, "best": best, "threshold": thr,
                "samples": n, "candidates": cands,
                "meaning": "P(stands | z0, do(A = a)) over a grid around the command (prior worlds, common random numbers)"}

    def _sentence(self, causes: list[dict[str, Any]], contrastive: dict[str, Any] | None) -> str:
        ep = self.request.episode
        verb, other = ("fell", "stood") if ep.fell else ("stood", "fallen")
        if not causes or not causes[0]["pns"]["value"]:
            top_pn = max(causes, key=lambda c: c["pn"]["value"] or 0) if causes else None
            if top_pn is None or not top_pn["pn"]["value"]:
                text = f"No single explanation variable accounts for why the tower {verb}: setting any of them to its " \
                       f"nominal value would not have changed the outcome."
            else:
                text = (f"The tower {verb}; {_cause_text(top_pn, self.model)} was necessary for it in "
                        f"{top_pn['pn']['value']:.0%} of consistent cases (PN {top_pn['pn']['value']:.2f}), "
                        "but no cause is sufficient on its own (PNS 0).")
        else:
            top = causes[0]
            pn = top["pn"]["value"]
            text = (f"The tower most likely {verb} because {_cause_text(top, self.model)} "
                    f"(PNS {top['pns']['value']:.2f}); ")
            if pn >= 0.5:
                text += f"with {_contrast_text(top['variable'])} it would have {other}"
            else:
                text += f"even with {_contrast_text(top['variable'])} it would have {verb} in {1 - pn:.0%} of cases"
            action = next((c for c in causes if c["variable"] == "action"), None)
            if action is not None and top["variable"] != "action":
                apn = action["pn"]["value"] or 0.0
                if action.get("trivial"):
                    text += "; the placement was already centred"
                elif apn < 0.5:
                    text += "; centring the placement would not have helped"
                else:
                    text += f"; centring the placement would also have helped (PN {apn:.2f})"
            text += "."
        if contrastive is not None and ep.fell:
            near = contrastive["nearest_success"]
            cmd = contrastive["command"]
            if near is not None:
                d = np.array([near["x"], near["y"]]) - self.model.command[:2]
                text += (f" A search over actions would blame the action instead: commanding "
                         f"{_distance_text(d)} succeeds with P {near['p_stands']:.2f} "
                         f"(P {cmd['p_stands']:.2f} as commanded).")
            elif cmd["p_stands"] >= contrastive["threshold"]:
                text += (f" A search over actions finds the command itself was fine (P(stands) {cmd['p_stands']:.2f}).")
        return text

    def _picture(self) -> dict[str, Any] | None:
        if getattr(self, "picture_var", None) is None:
            return None
        out: dict[str, Any] = {"variable": self.picture_var, "sample": self.picture_sample}
        for c, world in enumerate(("factual", "counterfactual")):
            key = ("picture", ("picture", c))
            out[world] = {"initial": self.picture_initial[world].tolist(), "final": self.final[key][0].tolist(),
                          "fell": bool(self.fell[key][0])}
        return out

    def _world_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for (world, _), fell in self.fell.items():
            counts[world] = counts.get(world, 0) + int(len(fell))
        return dict(sorted(counts.items()))


# --- helpers ---------------------------------------------------------------------------


def _est(count: int | None, n: int) -> dict[str, Any]:
    if count is None or n == 0:
        return {"value": None, "ci": [0.0, 1.0], "samples": n}
    lo, hi = stats.wilson_interval(count, n)
    return {"value": count / n, "ci": [lo, hi], "samples": n}


def _quantiles(x: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(x)), "p10": float(np.quantile(x, 0.1)), "p90": float(np.quantile(x, 0.9))}


def _summary(dev: np.ndarray) -> dict[str, Any]:
    mag = np.linalg.norm(dev[:, :2], axis=1)
    return {
        "mean": [float(v) for v in dev.mean(axis=0)],
        "ci": [[float(v) for v in np.quantile(dev, 0.025, axis=0)], [float(v) for v in np.quantile(dev, 0.975, axis=0)]],
        "magnitude_m": {"mean": float(mag.mean()), "ci": [float(np.quantile(mag, 0.025)), float(np.quantile(mag, 0.975))]},
        "units": ["m", "m", "rad"],
    }


def _label(var: str) -> str:
    return {"actuation": "actuation noise (release error)", "sensor": "sensor noise (misperception, total effect)",
            "action": "the commanded placement"}.get(var, f"the initial pose of block {var.split(':', 1)[-1]!r}")


def _nominal(var: str) -> str:
    return {"actuation": "zero actuation noise", "sensor": "belief equals truth, action re-planned",
            "action": "centred on the perceived top face"}.get(var, "centred over its supports")


def _distance_text(d: np.ndarray) -> str:
    parts = []
    if abs(d[0]) >= 5e-4:
        parts.append(f"{abs(d[0]) * 100:.1f} cm {'right' if d[0] > 0 else 'left'}")
    if abs(d[1]) >= 5e-4:
        parts.append(f"{abs(d[1]) * 100:.1f} cm {'forward (+y)' if d[1] > 0 else 'back (-y)'}")
    return (" and ".join(parts) or "0.0 cm") + " of the command"


def _direction(mean_dev: list[float]) -> str:
    d = np.array(mean_dev[:2])
    parts = []
    if abs(d[0]) >= 5e-4:
        parts.append(f"{abs(d[0]) * 100:.1f} cm {'right' if d[0] > 0 else 'left'}")
    if abs(d[1]) >= 5e-4:
        parts.append(f"{abs(d[1]) * 100:.1f} cm {'forward (+y)' if d[1] > 0 else 'back (-y)'}")
    return " and ".join(parts)


def _cause_text(cause: dict[str, Any], model: Model) -> str:
    var = cause["variable"]
    v = cause["value"]
    # A direction only when the deviations agree on one: a mean offset well below the mean
    # magnitude means the samples scatter around the nominal (e.g. a shaky gripper).
    consistent = np.hypot(*v["mean"][:2]) >= 0.5 * v["magnitude_m"]["mean"]
    where = _direction(v["mean"]) if consistent else None
    size = f"{v['magnitude_m']['mean'] * 100:.1f} cm off"
    if var == "actuation":
        return f"the block was released {where or size} of the commanded pose" if where else \
            f"the block was released {size} the commanded pose (in no consistent direction)"
    if var == "sensor":
        name = model.ep.tower.blocks[model.support].name
        return (f"block {name!r} was misperceived: it really sat {where} of where it was seen" if where else
                f"block {name!r} was misperceived by {v['magnitude_m']['mean'] * 100:.1f} cm (in no consistent direction)")
    if var == "action":
        return f"the placement was commanded {where or size} of the top face's centre"
    name = var.split(":", 1)[1]
    return f"block {name!r} sat {where or size} of centre on its support"


def _contrast_text(var: str) -> str:
    if var == "actuation":
        return "an accurate release"
    if var == "sensor":
        return "accurate perception (and the placement re-planned on it)"
    if var == "action":
        return "a centred placement"
    return f"block {var.split(':', 1)[1]!r} centred on its support"


# --- files and text ----------------------------------------------------------------------


def _ci_text(est: dict[str, Any]) -> str:
    if est["value"] is None:
        return "  n/a           "
    lo, hi = est["ci"]
    return f"{est['value']:.2f} [{lo:.2f}, {hi:.2f}]"


def format_explanation(answer: dict[str, Any]) -> str:
    """The answer as a few lines of text for the terminal."""
    lines = [
        answer["summary"],
        f"  outcome {answer['outcome']}; {answer['accepted']} of {answer['samples']} samples consistent with the "
        f"evidence (effective sample size {answer['effective_sample_size']:.0f}"
        + (f", {answer['abduction_rounds']} rounds" if answer.get("abduction_rounds", 1) > 1 else "")
        + f"); {answer['contrast_samples']} prior "
        f"worlds for sufficiency; {answer['rollouts']} rollouts, {answer.get('backend', '?')}, seed {answer['seed']}"
        + (f", {answer['elapsed_s']:.1f} s" if "elapsed_s" in answer else ""),
        *([f"  given the tower stood before the placement: {g['samples_stood']} of {g['samples']} samples and "
           f"{g['prior_stood']} of {g['prior_worlds']} prior worlds stood (P = {g['p_tower_stands']:.3f})"]
          if (g := answer.get("given_standing")) else []),
        f"  {'rank':4s} {'cause':44s} {'PN':18s} {'PS':18s} {'PNS':18s} abducted vs nominal",
    ]
    for k, c in enumerate(answer["causes"], 1):
        mag = c["value"]["magnitude_m"]
        lines.append(f"  {k:<4d} {c['label'][:44]:44s} {_ci_text(c['pn']):18s} {_ci_text(c['ps']):18s} "
                     f"{_ci_text(c['pns']):18s} {mag['mean'] * 100:.2f} cm [{mag['ci'][0] * 100:.2f}, "
                     f"{mag['ci'][1] * 100:.2f}] vs 0 ({c['nominal']})")
        if c.get("flip"):
            f = c["flip"]
            lines.append(f"       flips once below {f['flips_below_m']['median'] * 100:.2f} cm: a change of "
                         f"{f['change_m']['median'] * 100:.2f} cm (10-90%: {f['change_m']['p10'] * 100:.2f}-"
                         f"{f['change_m']['p90'] * 100:.2f} cm, {f['samples']} samples)")
    sep = answer.get("top_separated")
    if sep is not None:
        lines.append("  the top cause is " + ("separated from the next with 95% confidence" if sep
                                             else "NOT separated from the next with 95% confidence (intervals overlap)"))
    con = answer.get("contrastive")
    if con:
        cmd, near, best = con["command"], con["nearest_success"], con["best"]
        lines.append(f"  action search ({len(con['candidates'])} commands x {con['samples']} samples): as commanded "
                     f"P(stands) {cmd['p_stands']:.2f}; best ({best['x']:.4f}, {best['y']:.4f}) P {best['p_stands']:.2f}"
                     + (f"; nearest with P >= {con['threshold']:.2f}: ({near['x']:.4f}, {near['y']:.4f}), "
                        f"{near['distance_m'] * 100:.1f} cm away, P {near['p_stands']:.2f}" if near else ""))
    return "\n".join(lines)
