"""The plans' vectorised pieces give exactly what the forms they replaced gave (issue 15, point 2).

Each keeps the old per-item form as the reference: the union of shadows against the shadow loop, the new
block's drop height against the block-by-block maximum, a step's jobs certified in one oracle call against
job by job."""

from __future__ import annotations

import dataclasses
import json
import random

import numpy as np

from stackcause import geometry
from stackcause.coordinator.certify import certify, certify_jobs
from stackcause.coordinator.lattice import in_any_shadow, in_hull, in_shadow, lattice_hull
from stackcause.coordinator.placement import PlacementPlan, parse_placement
from stackcause.coordinator.plans import RolloutJob
from stackcause.coordinator.requests import Limits
from stackcause.noise import SensorNoise, sample_true_states
from stackcause.physics import RolloutOutcomes, SimSettings

from .drivers import run_shuffled
from .towers import column


def _separation_vector_form(c1: np.ndarray, a1: np.ndarray, c2: np.ndarray, a2: np.ndarray,
                            with_direction: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`stackcause.geometry.separation` as it was written before (vectors and reductions): the reference."""
    d = np.asarray(c1, dtype=float) - np.asarray(c2, dtype=float)
    depth = np.full(d.shape[:-1], np.inf)
    direction = np.zeros(d.shape)
    direction[..., 0] = 1.0
    for axes in (a1, a2):
        for k in range(2):
            axis = axes[..., k, :]
            norm = np.linalg.norm(axis, axis=-1)
            u = axis / np.where(norm > 0, norm, 1.0)[..., None]
            r1 = np.abs(np.sum(a1[..., 0, :] * u, -1)) + np.abs(np.sum(a1[..., 1, :] * u, -1))
            r2 = np.abs(np.sum(a2[..., 0, :] * u, -1)) + np.abs(np.sum(a2[..., 1, :] * u, -1))
            along = np.sum(d * u, -1)
            overlap = r1 + r2 - np.abs(along)
            if not with_direction:
                depth = np.minimum(depth, overlap)
                continue
            better = (overlap < depth) & (norm > 0)
            depth = np.where(better, overlap, depth)
            direction = np.where(better[..., None], np.where((along >= 0)[..., None], u, -u), direction)
    return depth, (direction if with_direction else None)


def test_union_of_shadows_equals_the_shadow_loop():
    rng = random.Random(3)
    grid = np.array([[i, j] for j in range(9) for i in range(9)])
    tried = 0
    for _ in range(400):
        stood = grid[rng.sample(range(len(grid)), rng.randint(1, 6))]
        hull = lattice_hull(stood)
        outside = grid[~in_hull(hull, grid)]
        if not len(outside):
            continue
        fell = outside[rng.sample(range(len(outside)), min(len(outside), rng.randint(1, 5)))]
        x = grid[rng.sample(range(len(grid)), 30)]
        expected = np.zeros(len(x), dtype=bool)
        for c in fell:
            expected |= in_shadow(hull, c, x)
        assert np.array_equal(in_any_shadow(hull, fell, x), expected)
        tried += int(expected.any())
    assert tried > 50  # shadows were found, not only empty ones


def _drop_height_pair_by_pair(plan: PlacementPlan, segments) -> np.ndarray:
    """The new block's height as the plan computed it before: block by block of the sampled tower."""
    poses = plan._poses(segments)
    idx = np.concatenate([np.arange(lo, hi) for _, lo, hi in segments])
    new = poses[:, -1]
    size = np.array(plan.request.block.size_m)
    axes = geometry.footprint_axes(size[None], new[:, 3:7])
    floor = np.zeros(len(idx))
    base = poses[:, :-1]
    for j in range(base.shape[1]):
        depth = geometry.footprint_overlap_depth(new[:, :2], axes, base[:, j, :2], plan._tower_axes[idx, j])
        floor = np.where(depth > geometry.OVERLAP_EPS_M, np.maximum(floor, plan._tower_tops[idx, j]), floor)
    return floor + geometry.half_height(size[None], new[:, 3:7])


def test_new_block_drop_height_equals_the_block_by_block_maximum(examples_dir):
    for tower_file, grid in (("tower5.json", 11), ("bridge.json", 7)):
        req = parse_placement({"tower": json.loads((examples_dir / tower_file).read_text()),
                               "block": json.loads((examples_dir / "block.json").read_text()),
                               "grid": grid, "samples_per_candidate": 40, "seed": 5,
                               "sensor_noise": {"sigma_x_m": 0.004, "sigma_y_m": 0.004},
                               "actuation_noise": {"sigma_x_m": 0.006, "sigma_y_m": 0.006}}, Limits())
        plan = PlacementPlan(req)
        segments = [(c, 0, 40) for c in range(0, len(plan.grid), 3)]
        poses = plan._poses(segments)
        assert np.array_equal(poses[:, -1, 2], _drop_height_pair_by_pair(plan, segments))


def test_a_steps_jobs_certified_in_one_call_equal_job_by_job():
    towers = [column([0, 0.01, 0.018, 0.012, 0.0]), column([0, 0.02, 0.04]), column([0.0] * 6)]
    for k, tower in enumerate(towers):
        poses = sample_true_states(tower.poses, tower.sizes, SensorNoise.isotropic(0.006, 0.05), k, np.arange(90))
        jobs = [RolloutJob(i, tower.scene, poses[lo:lo + size], SimSettings())
                for i, (lo, size) in enumerate([(0, 25), (25, 1), (26, 40), (66, 24)])]
        jobs.append(dataclasses.replace(jobs[0], key=9, settings=SimSettings(record_final_poses=True)))
        for falls in (True, False):
            together = certify_jobs(jobs, falls=falls)
            for job, (verdict, outcomes) in zip(jobs, together):
                if job.settings.record_final_poses:
                    assert (verdict == -1).all()
                    continue
                v, o = certify(job, falls=falls)
                assert np.array_equal(verdict, v)
                for f in ("fell", "block_fell", "max_displacement_m", "max_tilt_deg"):
                    assert np.array_equal(getattr(outcomes, f), getattr(o, f)), f
                assert np.array_equal(np.isnan(outcomes.sim_time_s), np.isnan(o.sim_time_s))
        assert any((v >= 0).any() for v, _ in together)  # something was certified


def test_separation_in_components_equals_the_vector_form():
    rng = np.random.default_rng(0)
    shapes = [((), ()), ((7,), (7,)), ((5, 3), (1, 3)), ((4, 1), (4, 6))]
    for trial in range(200):
        s1, s2 = shapes[trial % len(shapes)]
        c1, c2 = rng.normal(0, 0.03, s1 + (2,)), rng.normal(0, 0.03, s2 + (2,))
        q1, q2 = rng.normal(size=s1 + (4,)), rng.normal(size=s2 + (4,))
        if trial % 3 == 0:
            q1[..., :2] = 0.0  # lying flat, yawed
        q1 /= np.linalg.norm(q1, axis=-1, keepdims=True)
        q2 /= np.linalg.norm(q2, axis=-1, keepdims=True)
        a1 = geometry.footprint_axes(np.array([0.05, 0.04, 0.03]), q1)
        a2 = geometry.footprint_axes(np.array([0.05, 0.05, 0.05]), q2)
        if trial % 5 == 0:
            a1[..., 0, :] = 0.0  # a degenerate axis is skipped
        for with_direction in (True, False):
            d0, u0 = _separation_vector_form(c1, a1, c2, a2, with_direction)
            d1, u1 = geometry.separation(c1, a1, c2, a2, with_direction)
            assert d0.shape == d1.shape and np.array_equal(d0, d1)
            if with_direction:
                assert u0.shape == u1.shape and np.array_equal(u0, u1)




def test_imputing_a_sample_once_its_part_of_a_wave_is_in_changes_nothing(examples_dir):
    from stackcause.backends import create_backend
    from stackcause.coordinator.local import run_plan

    class Counting(PlacementPlan):
        early = 0

        def _impute(self, samples=None):
            if samples:
                type(self).early += len(samples)
            super()._impute(samples)

    req = parse_placement({"tower": json.loads((examples_dir / "tower5.json").read_text()),
                           "block": json.loads((examples_dir / "block.json").read_text()),
                           "grid": 7, "samples_per_candidate": 40, "seed": 3,
                           "sensor_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003},
                           "actuation_noise": {"sigma_x_m": 0.006, "sigma_y_m": 0.006}}, Limits())
    with create_backend("mujoco") as backend:
        late = PlacementPlan(req, job_rollouts=9)
        late.impute_early = False
        reference = run_plan(late, backend)
        for seed, job_rollouts in ((1, 9), (2, 5), (3, 25)):
            plan = Counting(req, job_rollouts=job_rollouts)
            answer = run_shuffled(plan, backend, seed)
            assert {**answer, "backend": "mujoco"} == reference
            assert np.array_equal(plan._known_mat, late._known_mat) and np.array_equal(plan._sim, late._sim)
    assert Counting.early > 0  # samples were imputed before their wave ended
    assert reference["outcomes"]["imputed"] > 0 and reference["outcomes"]["simulated"] > 0


def test_imputing_early_changes_nothing_where_outcomes_are_not_convex():
    # a ring with holes (falls inside stood hulls, per sample): what is imputed before a conflict is seen stays,
    # so imputing a sample before every job of its wave that covers it is in would change the state here
    from .towers import aligned

    req = parse_placement({"tower": aligned(2).to_dict(), "block": {"name": "next", "size": [0.05] * 3, "mass": 0.1},
                           "grid": 7, "samples_per_candidate": 30, "seed": 1,
                           "sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002},
                           "actuation_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}}, Limits())
    n = 7
    rng = np.random.default_rng(5)
    holes = rng.random((n * n + 1, 30)) < 0.15

    def run(plan, seed):
        order = random.Random(seed)
        pending = []
        step = plan.start()
        while step.answer is None:
            pending.extend(step.jobs)
            job = pending.pop(order.randrange(len(pending)))
            fell = np.array([c < n * n and (holes[c, k] or abs(c % n - 3) + abs(c // n - 3) > 3 + k % 2)
                             for c, lo, hi in job.tag for k in range(lo, hi)])
            outcomes = RolloutOutcomes.empty(len(fell), 3)
            outcomes.fell = fell
            step = plan.on_result(job, outcomes)
        return step.answer

    late = PlacementPlan(req, job_rollouts=6)
    late.impute_early = False
    reference = run(late, 0)
    assert reference["imputation_conflicts"] > 0
    for seed in (1, 2, 3):
        plan = PlacementPlan(req, job_rollouts=6)
        assert run(plan, seed) == reference
        assert np.array_equal(plan._known_mat, late._known_mat)
