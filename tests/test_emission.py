"""Stability jobs leave lazily and in batches: the first job after one small sampling call, the same answer
whatever the batching (sample k's state depends on k only)."""

from __future__ import annotations

import numpy as np

from stackcause.coordinator.local import run_plan
from stackcause.coordinator.plans import StabilityPlan
from stackcause.coordinator.requests import Limits, parse_stability
from stackcause.noise import sample_true_states
from stackcause.physics import RolloutOutcomes
from tests.test_geometry_vectorised import column


class PoseRule:
    """Outcomes as a pure function of each rollout's initial poses (the top block's x beyond 2 mm: 'fell'), so
    plan bookkeeping can be checked on many samples without an engine."""

    name = "pose-rule"

    def __init__(self):
        self.jobs = []

    def simulate(self, scene, poses, settings):
        self.jobs.append(poses.shape[0])
        out = RolloutOutcomes.empty(poses.shape[0], poses.shape[1])
        out.fell[:] = poses[:, -1, 0] > 0.002
        out.block_fell[:, -1] = out.fell
        out.sim_time_s[:] = 1.0
        return out


def request(samples, blocks=20):
    return parse_stability({"tower": column(blocks).to_dict(), "samples": samples, "seed": 4,
                            "sensor_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}}, Limits())


def test_the_first_jobs_of_a_large_query_leave_after_one_small_sampling_call():
    plan = StabilityPlan(request(10_000))
    step = plan.start()
    assert 1 <= len(step.jobs) <= 8  # not the whole window, not every job
    assert plan._planned == len(step.jobs)  # and nothing beyond them drawn
    first = step.jobs[0]
    np.testing.assert_array_equal(first.poses, sample_true_states(
        plan.request.tower.poses, plan.request.tower.sizes, plan.request.sensor_noise, 4, np.arange(first.rollouts)))


def test_refills_come_in_batches_and_never_exceed_the_window():
    plan = StabilityPlan(request(3000, blocks=5), window=32, first=4, refill=8)
    in_flight = list(plan.start().jobs)
    sizes = []
    while in_flight:
        job = in_flight.pop(0)
        out = RolloutOutcomes.empty(job.rollouts, 5)
        step = plan.on_result(job, out)
        if step.jobs:
            sizes.append(len(step.jobs))
        in_flight.extend(step.jobs)
        assert len(in_flight) <= 32
    assert sizes and all(s == 8 for s in sizes[:-1])  # one sampling call per 8 jobs, not per result


def test_the_answer_does_not_depend_on_batching():
    answers = []
    for window, first, refill, job_rollouts in ((64, 8, 16, 25), (4, 1, 1, 25), (16, 16, 16, 7), (1, 1, 1, 100)):
        backend = PoseRule()
        answers.append(run_plan(StabilityPlan(request(900, blocks=5), job_rollouts=job_rollouts, window=window,
                                              first=first, refill=refill), backend))
        assert sum(backend.jobs) == 900
    for a in answers[1:]:
        assert a == answers[0]
    assert 0 < answers[0]["p_stable"] < 1
