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
5. **Contrastive search**: P(stands | z0, do(A = a)) for the command and a grid
   over the whole top face of the support (common random numbers over prior
   worlds), refined along the segment to the grid's nearest success: the
   smallest change of command that would have succeeded.
6. **Ranking**: necessary causes (PN >= 0.5) first, then by PNS; the headline
   is the first cause only if it was necessary (text.py).

The explanation variables and their contrast worlds are in :mod:`.model`; the
robot deciding again (``sensor_redecided``) in :mod:`.policy`.

Every world is an ordinary rollout job tagged with its world and variable. The
answer depends only on the outcomes by sample index: phases start when every
job of the previous phase is in, and the next jobs are built from index-ordered
data, so arrival order and worker count never change it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from stackcause import stats
from stackcause.errors import ContradictoryEvidence
from stackcause.physics import RolloutOutcomes, Scene, SimSettings

from ..plans import DEFAULT_JOB_ROLLOUTS, RolloutJob, Step, sample_chunks
from .abduction import consistent
from .model import Model, variable_names
from .policy import Redecisions
from .request import PRIOR_BASE, ROUND_MARGIN, ExplainRequest
from .text import deviation_summary, estimate, headline, label, nominal, quantiles, rank_key, sentence

FINAL_POSE_GRACE_S = 1.0
"""With final-pose evidence, factual rollouts run this long after a fall so the blocks come to rest."""
REFINE_FRACTIONS = (0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875)
"""Points on the segment from the command to the grid's nearest success that are tried too (smallest change)."""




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
        redecided = ["sensor_redecided"] if request.redecide is not None and not ep.sensor_noise.is_zero else []
        self.variables = list(request.variables or variable_names(ep) + redecided)
        self.active = [v for v in self.variables if not self.model.trivial(v)]
        # Variables with necessity and sufficiency worlds; sensor_redecided has necessity worlds only (policy.py).
        self.contrasted = [v for v in self.active if v != "sensor_redecided"]
        self.redecide: Redecisions | None = None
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
               values: np.ndarray | None = None, scene: Scene | None = None,
               physical: tuple[str, np.ndarray] | None = None) -> list[RolloutJob]:
        """Jobs of one world. Each rollout's physical parameters are those of its sample (the episode's prior,
        none without uncertainty); ``physical`` = (variable, deviation) sets one of them (a physical variable's
        contrast or abducted value); ``scene`` the tower alone takes its first n bodies' parameters."""
        key = (name, var)
        pvar, pvalue = physical if physical is not None else (None, None)
        params = self.model.parameters(np.asarray(g), pvar, pvalue,
                                       bodies=None if scene is None else len(scene.bodies))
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
                                                tuple(int(c) for c in chunk), var[1] if isinstance(var, tuple) else None),
                                   parameters=None if params is None else params.rows(np.asarray(chunk))))
            self._pending.add(self._keys)
            self._keys += 1
            self._planned += len(chunk)
        return jobs

    def start(self) -> Step:
        req, m = self.request, self.model
        self.phase = "abduction"
        jobs = self._abduction_round(0, req.samples)
        prior = PRIOR_BASE + np.arange(req.contrast_samples)
        for var in self.contrasted:
            zero = np.zeros((len(prior), 3))
            jobs += self._world("contrast", var, prior, m.poses(prior, posterior=False, var=var, value=zero), req.settings,
                                physical=(var, zero))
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
        if self.redecide is not None and self.redecide.owns(job.key):
            return self._redecision_result(job, outcomes)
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
        return consistent(fell, self.y, self._stood_before("samples", len(fell)), self.final.get(("factual", None)),
                          self.request.episode.final_poses)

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
        if "sensor_redecided" in self.active:
            jobs += self._start_redecisions(acc)
        for var in self.contrasted:
            zero = np.zeros((len(acc), 3))
            jobs += self._world("necessity", var, acc, m.poses(acc, posterior=True, var=var, value=zero), req.settings,
                                physical=(var, zero))
            contrast_fell = self.fell[("contrast", var)]
            # prior worlds (whose tower stood before the placement) with the opposite outcome at x'
            flipped = np.flatnonzero((contrast_fell != self.y) & self._stood_before("prior", len(contrast_fell)))
            if len(flipped):
                g = self.g[("contrast", var)][flipped]
                partner = acc[flipped % len(acc)]
                values = m.deviations(var, partner, posterior=True)
                jobs += self._world("sufficiency", var, g, m.poses(g, posterior=False, var=var, value=values),
                                    req.settings, values=values, physical=(var, values))
                self.values[("sufficiency_pos", var)] = flipped
        return Step(jobs=jobs) if jobs else self._next_phase()

    def _start_flips(self) -> Step:
        req, m = self.request, self.model
        self.phase = "flips"
        ranked = self._ranked()
        self.flip_vars = [c["variable"] for c in ranked[: req.flip_top] if c["pn"]["value"] and c["pn"]["value"] > 0
                          and c["variable"] in self.contrasted]
        for var in self.flip_vars:
            nec = self.fell[("necessity", var)]
            flipped = self.acc[np.flatnonzero(nec != self.y)][: req.flip_samples]
            if len(flipped) == 0:
                continue
            self.flip[var] = {"g": flipped, "dev": m.deviations(var, flipped, posterior=True),
                              "lo": np.zeros(len(flipped)), "hi": np.ones(len(flipped))}
        jobs = self._flip_jobs() + self._picture_jobs(ranked) + self._refine_jobs()
        return Step(jobs=jobs) if jobs else self._next_phase()

    def _refine_jobs(self) -> list[RolloutJob]:
        """Commands on the segment from the command to the grid's nearest success: a smaller change may do."""
        self.refine_commands: list[np.ndarray] = []
        found = self._contrastive(refined=False)
        if found is None or found["nearest_success"] is None or not self.y:
            return []
        near = found["nearest_success"]
        target = np.array([near["x"], near["y"], near["yaw"]])
        g = PRIOR_BASE + np.arange(self.request.grid_samples)
        jobs: list[RolloutJob] = []
        for c, f in enumerate(REFINE_FRACTIONS):
            cmd = self.model.command + f * (target - self.model.command)
            self.refine_commands.append(cmd)
            jobs += self._world("refine", ("refine", c), g, self.model.poses(g, posterior=False, action=cmd),
                                self.request.settings)
        return jobs

    def _flip_jobs(self) -> list[RolloutJob]:
        jobs: list[RolloutJob] = []
        if self.flip_round >= self.request.flip_rounds:
            return jobs
        for var, f in self.flip.items():
            mid = 0.5 * (f["lo"] + f["hi"])
            f["mid"] = mid
            value = f["dev"] * mid[:, None]
            poses = self.model.poses(f["g"], posterior=True, var=var, value=value)
            jobs += self._world("flip", var, f["g"], poses, self.request.settings, physical=(var, value))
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
        if top is None or top not in self.contrasted:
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
        jobs += self._world("picture", ("picture", 1), g, self.picture_initial["counterfactual"][None], settings,
                            physical=(top, np.zeros((1, 3))))
        return jobs

    # -- the answer -----------------------------------------------------------------

    def _start_redecisions(self, acc: np.ndarray) -> list[RolloutJob]:
        """The robot decides again on the corrected belief of the first accepted samples (policy.py)."""
        options = self.request.redecide
        assert options is not None

        def new_key() -> int:
            key = self._keys
            self._keys += 1
            self._pending.add(key)
            return key

        self.redecide = Redecisions(self.model, acc[: options.samples], options, self.request.settings, new_key)
        jobs = self.redecide.start()
        self._planned += sum(j.rollouts for j in jobs)
        return jobs

    def _redecision_result(self, job: RolloutJob, outcomes: RolloutOutcomes) -> Step:
        assert self.redecide is not None
        jobs, cancel = self.redecide.on_result(job, outcomes)
        self._planned += sum(j.rollouts for j in jobs)
        for key in cancel:
            self._pending.discard(key)
        if self.redecide.done and ("necessity", "sensor_redecided") not in self.fell:
            g = self.redecide.samples
            poses = self.model.poses(g, posterior=True, commands=self.redecide.commands())
            jobs += self._world("necessity", "sensor_redecided", g, poses, self.request.settings)
        if self._pending:
            return Step(jobs=jobs, cancel=cancel)
        return self._next_phase()

    def _estimates(self, var: str) -> dict[str, Any]:
        acc = self.acc
        M = int(self._stood_before("prior", self.request.contrast_samples).sum())
        if var == "sensor_redecided" and var in self.active:
            nec = self.fell[("necessity", var)]
            return {"pn": estimate(int(np.sum(nec != self.y)), len(nec)), "ps": estimate(None, 0),
                    "pns": estimate(None, 0), "trivial": False}
        if var not in self.active:
            # X is at its contrast value in every sample: the counterfactual world is the factual one.
            return {"pn": estimate(0, len(acc)), "ps": estimate(None, 0), "pns": estimate(0, M), "trivial": True}
        nec = self.fell[("necessity", var)]
        pn_count = int(np.sum(nec != self.y))
        contrast = self.fell[("contrast", var)]
        flipped = np.flatnonzero((contrast != self.y) & self._stood_before("prior", len(contrast)))
        suff = self.fell.get(("sufficiency", var))
        ps_count = int(np.sum(suff == self.y)) if suff is not None else 0
        return {"pn": estimate(pn_count, len(acc)), "ps": estimate(ps_count, len(flipped)), "pns": estimate(ps_count, M),
                "trivial": False}

    def _ranked(self) -> list[dict[str, Any]]:
        causes = []
        m = self.model
        for var in self.variables:
            est = self._estimates(var)
            dev = m.deviations(var, self.acc, posterior=True)
            causes.append({"variable": var, "label": label(var), **est, "value": deviation_summary(dev, var),
                           "nominal": nominal(var)})
        causes.sort(key=rank_key)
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
        top = headline(causes)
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
                "block_contrast": "centred in x, y over its true supports, orientation kept; every block it carries "
                "(and the release, if it lands on one of them) moves with it",
                "perception_contrast": "block k where it was seen, every other block where it truly was, the command "
                "unchanged",
                "headline": "the first ranked cause if its PN is at least 0.5 (necessary in this episode), else none; "
                "ranked: necessary causes first (release, perception and command before a block's pose offset, which "
                "derives from what was seen and the misperceptions), then by PNS, then by PN",
            },
            "causes": causes,
            "top_cause": top["variable"] if top is not None else None,
            "necessary_cause": top is not None,
            "top_separated": separated,
            "contrastive": contrastive,
            "summary": sentence(causes, contrastive, self.model),
            "picture": self._picture(),
            "rollouts": rollouts,
            "worlds": self._world_counts(),
            "support_block": ep.tower.blocks[self.model.support].name,
            "redecide": self.redecide.summary(self.model.command) if self.redecide is not None else None,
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
        if var in self.model.physical_vars and self.model.physical_vars[var][0] != "com":
            # a mass or friction: its deviation is a log ratio, so the flip point is a ratio to the nominal
            return {"samples": int(len(mag)), "rounds": self.flip_round, "scale": quantiles(threshold),
                    "flips_at_ratio": quantiles(np.exp(threshold * f["dev"][:, 0])),
                    "meaning": "scale the abducted log ratio towards the nominal: the outcome flips once the ratio to "
                    "the nominal is past flips_at_ratio (median and 10-90% over samples)"}
        return {
            "samples": int(len(mag)),
            "rounds": self.flip_round,
            "scale": quantiles(threshold),
            "flips_below_m": quantiles(at),
            "change_m": quantiles(change),
            "meaning": "scale the abducted deviation towards the contrast value: the outcome flips once the "
            "deviation is below flips_below_m, a change of change_m (median and 10-90% over samples)",
        }

    def _contrastive(self, refined: bool = True) -> dict[str, Any] | None:
        if not self.grid_commands:
            return None
        standing = self._stood_before("prior", self.request.grid_samples)
        n = int(standing.sum())
        if n == 0:
            return None
        command_xy = self.model.command[:2]

        def candidate(world: str, c: int, cmd: np.ndarray) -> dict[str, Any]:
            stood = int(np.sum(~self.fell[(world, (world, c))] & standing))
            lo, hi = stats.wilson_interval(stood, n)
            return {"x": float(cmd[0]), "y": float(cmd[1]), "yaw": float(cmd[2]),
                    "distance_m": float(np.hypot(*(cmd[:2] - command_xy))), "p_stands": stood / n, "ci": [lo, hi]}

        cands = [candidate("grid", c, cmd) for c, cmd in enumerate(self.grid_commands)]
        refine = [candidate("refine", c, cmd) for c, cmd in enumerate(getattr(self, "refine_commands", []))
                  if refined and ("refine", ("refine", c)) in self.fell]
        command = cands[0]
        thr = self.request.success_threshold

        def nearest(pool: list[dict[str, Any]]) -> dict[str, Any] | None:
            # At or over the threshold, and better than the command beyond its own sampling noise (the
            # candidate's 95% lower bound above the command's estimate): a change, not a coin toss.
            better = [c for c in pool if c["p_stands"] >= thr and c["ci"][0] > command["p_stands"]]
            return min(better, key=lambda c: (c["distance_m"], -c["p_stands"], c["x"], c["y"])) if better else None

        # A command that already reached the threshold needs no change (noise between candidates is not a change).
        near = nearest(cands[1:] + refine) if command["p_stands"] < thr else None
        best = max(cands, key=lambda c: (c["p_stands"], -c["distance_m"]))
        return {"command": command, "nearest_success": near, "nearest_on_grid": nearest(cands[1:]) if command["p_stands"] < thr else None, "best": best,
                "threshold": thr, "samples": n, "candidates": cands, "refined": refine,
                "meaning": "P(stands | z0, do(A = a)) for the command and a grid over the whole top face of the "
                "support (prior worlds, common random numbers); nearest_success is the smallest change of command "
                "with P >= threshold found, after refining along the segment to the grid's nearest success"}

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

