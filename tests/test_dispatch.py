"""The dispatcher as a pure state machine: stimuli in, instructions out, no network."""

import numpy as np
import pytest

from stackcause.coordinator import dispatch as d
from stackcause.coordinator.plans import StabilityPlan
from stackcause.coordinator.requests import StabilityRequest
from stackcause.errors import Busy, NoWorkers
from stackcause.noise import SensorNoise
from stackcause.physics import RolloutOutcomes

from .towers import aligned


def plan(samples=100, job_rollouts=10):
    noisy = SensorNoise(0.001, 0.001)  # with noise every sample is its own rollout (without, one rollout decides)
    return StabilityPlan(StabilityRequest(tower=aligned(2), samples=samples, seed=3, sensor_noise=noisy),
                         job_rollouts=job_rollouts)


def outcomes_for(job, fell_every=3):
    """Outcomes that depend only on the job's sample indices, as the physics would."""
    idx = job.tag
    out = RolloutOutcomes.empty(len(idx), job.scene.n_blocks)
    out.fell[:] = idx % fell_every == 0
    out.block_fell[:, -1] = out.fell
    return out


def sends(instructions):
    return [i for i in instructions if isinstance(i, d.SendJob)]


def of_type(instructions, cls):
    return [i for i in instructions if isinstance(i, cls)]


def run_to_answer(disp, pending, now=0.0, drop=()):
    """Complete every SendJob in FIFO order until an answer appears."""
    answers = []
    while pending:
        s = pending.pop(0)
        now += 0.01
        if s.attempt_id in drop:
            out = disp.handle(d.AttemptFinished(s.attempt_id, now))
        else:
            out = disp.handle(d.AttemptFinished(s.attempt_id, now, outcomes=outcomes_for(s.job)))
        pending.extend(sends(out))
        answers += of_type(out, d.ReplyAnswer)
    return answers


def expected_p_stable(samples=100, fell_every=3):
    idx = np.arange(samples)
    return float(np.mean(idx % fell_every != 0))


def test_credits_bound_jobs_in_flight_per_worker():
    disp = d.Dispatcher(d.DispatchConfig(credits_per_slot=2))
    disp.handle(d.WorkerJoined("w1", "mujoco", 1, 0.0))
    disp.handle(d.WorkerJoined("w2", "mujoco", 3, 0.0))
    out = sends(disp.handle(d.QuerySubmitted("q", plan(), 0.0)))
    per_worker = {w: sum(1 for s in out if s.worker_id == w) for w in ("w1", "w2")}
    assert per_worker == {"w1": 2, "w2": 6}
    answers = run_to_answer(disp, out)
    assert len(answers) == 1
    assert answers[0].answer["p_stable"] == pytest.approx(expected_p_stable())
    assert disp.attempts == {}


def test_query_for_a_backend_without_workers_fails_at_once():
    disp = d.Dispatcher()
    disp.handle(d.WorkerJoined("w1", "pybullet", 1, 0.0))
    out = disp.handle(d.QuerySubmitted("q", plan(), 0.0))
    [err] = of_type(out, d.ReplyError)
    assert isinstance(err.error, NoWorkers)
    assert "mujoco" in err.error.message and "pybullet" in err.error.message


def test_queries_beyond_the_bound_are_refused_as_busy():
    disp = d.Dispatcher(d.DispatchConfig(max_active_queries=2))
    disp.handle(d.WorkerJoined("w1", "mujoco", 1, 0.0))
    disp.handle(d.QuerySubmitted("a", plan(), 0.0))
    disp.handle(d.QuerySubmitted("b", plan(), 0.0))
    [err] = of_type(disp.handle(d.QuerySubmitted("c", plan(), 0.0)), d.ReplyError)
    assert isinstance(err.error, Busy)


def test_a_dead_workers_jobs_are_redispatched_and_the_answer_is_unchanged():
    disp = d.Dispatcher()
    disp.handle(d.WorkerJoined("w1", "mujoco", 1, 0.0))
    disp.handle(d.WorkerJoined("w2", "mujoco", 1, 0.0))
    out = sends(disp.handle(d.QuerySubmitted("q", plan(), 0.0)))
    pending = [s for s in out if s.worker_id == "w2"]
    out2 = disp.handle(d.WorkerLeft("w1", 0.5))
    pending += sends(out2)
    assert all(s.worker_id == "w2" for s in pending)
    answers = run_to_answer(disp, pending, now=0.5)
    assert answers[0].answer["p_stable"] == pytest.approx(expected_p_stable())
    assert answers[0].answer["rollouts"] == 100


def test_a_failed_attempt_is_retried_and_its_worker_quarantined():
    disp = d.Dispatcher(d.DispatchConfig(quarantine_s=1.0))
    disp.handle(d.WorkerJoined("w1", "mujoco", 1, 0.0))
    disp.handle(d.WorkerJoined("w2", "mujoco", 1, 0.0))
    out = sends(disp.handle(d.QuerySubmitted("q", plan(), 0.0)))
    failed = next(s for s in out if s.worker_id == "w1")
    again = sends(disp.handle(d.AttemptFinished(failed.attempt_id, 0.1)))
    assert [s.job_id for s in again] == [] or all(s.worker_id == "w2" for s in again)
    assert disp.workers["w1"].quarantined_until == pytest.approx(1.1)
    rest = [s for s in out if s is not failed] + again
    answers = run_to_answer(disp, rest, now=1.2)
    assert answers[0].answer["p_stable"] == pytest.approx(expected_p_stable())


def test_a_result_arriving_twice_is_counted_once():
    disp = d.Dispatcher(d.DispatchConfig(job_timeout_s=1.0))
    disp.handle(d.WorkerJoined("w1", "mujoco", 1, 0.0))
    disp.handle(d.WorkerJoined("w2", "mujoco", 1, 0.0))
    p = plan(samples=20, job_rollouts=10)
    out = sends(disp.handle(d.QuerySubmitted("q", p, 0.0)))
    slow = out[0]
    # The slow job is duplicated on the other worker after its timeout.
    fast = out[1]
    dup = sends(disp.handle(d.AttemptFinished(fast.attempt_id, 0.5, outcomes=outcomes_for(fast.job))))
    dup += sends(disp.handle(d.Tick(2.0)))
    assert [s.job_id for s in dup] == [slow.job_id]
    assert dup[0].worker_id != slow.worker_id
    out3 = disp.handle(d.AttemptFinished(dup[0].attempt_id, 2.1, outcomes=outcomes_for(dup[0].job)))
    [answer] = of_type(out3, d.ReplyAnswer)
    assert answer.answer["samples"] == 20
    assert of_type(out3, d.CancelJobs) == [d.CancelJobs(slow.worker_id, (slow.job_id,))]
    # The original finally answers too: ignored, nothing double-counted, credit returned.
    late = disp.handle(d.AttemptFinished(slow.attempt_id, 3.0, outcomes=outcomes_for(slow.job)))
    assert late == []
    assert disp.completed_rollouts == 20
    assert disp.workers[slow.worker_id].credits == disp.config.credits_per_slot


def test_concurrent_queries_are_served_round_robin():
    disp = d.Dispatcher(d.DispatchConfig(credits_per_slot=1))
    disp.handle(d.WorkerJoined("w1", "mujoco", 2, 0.0))
    first = sends(disp.handle(d.QuerySubmitted("big", plan(samples=200), 0.0)))
    disp.handle(d.QuerySubmitted("small", plan(samples=10), 0.0))
    nxt = sends(disp.handle(d.AttemptFinished(first[0].attempt_id, 0.1, outcomes=outcomes_for(first[0].job))))
    assert nxt[0].job_id.startswith("small.")


def test_every_worker_of_the_backend_leaving_fails_the_query_after_a_grace():
    disp = d.Dispatcher(d.DispatchConfig(no_worker_grace_s=2.0))
    disp.handle(d.WorkerJoined("w1", "mujoco", 1, 0.0))
    disp.handle(d.QuerySubmitted("q", plan(), 0.0))
    disp.handle(d.WorkerLeft("w1", 0.1))
    assert of_type(disp.handle(d.Tick(1.0)), d.ReplyError) == []
    [err] = of_type(disp.handle(d.Tick(3.5)), d.ReplyError)
    assert isinstance(err.error, NoWorkers)


def test_a_worker_joining_mid_query_gets_work():
    disp = d.Dispatcher(d.DispatchConfig(credits_per_slot=1))
    disp.handle(d.WorkerJoined("w1", "mujoco", 1, 0.0))
    out = sends(disp.handle(d.QuerySubmitted("q", plan(), 0.0)))
    assert len(out) == 1
    out2 = sends(disp.handle(d.WorkerJoined("w2", "mujoco", 1, 0.2)))
    assert [s.worker_id for s in out2] == ["w2"]


def test_deterministic_engine_errors_fail_the_query_without_retry():
    disp = d.Dispatcher()
    disp.handle(d.WorkerJoined("w1", "mujoco", 1, 0.0))
    out = sends(disp.handle(d.QuerySubmitted("q", plan(), 0.0)))
    res = disp.handle(d.AttemptFinished(out[0].attempt_id, 0.1, error={"code": "simulation_failed", "message": "boom"}))
    [err] = of_type(res, d.ReplyError)
    assert "boom" in err.error.message
    assert of_type(res, d.CancelJobs)


def test_an_abandoned_query_cancels_its_jobs_frees_its_slot_and_ignores_late_results():
    disp = d.Dispatcher(d.DispatchConfig(max_active_queries=1))
    disp.handle(d.WorkerJoined("w1", "mujoco", 2, 0.0))
    out = sends(disp.handle(d.QuerySubmitted("q", plan(), 0.0)))
    assert len(out) == 4
    cancelled = disp.handle(d.QueryAbandoned("q", 0.1))
    cancels = of_type(cancelled, d.CancelJobs)
    assert {c.worker_id for c in cancels} == {"w1"}
    assert sorted(j for c in cancels for j in c.job_ids) == sorted(s.job_id for s in out)
    assert not of_type(cancelled, d.ReplyAnswer) and not of_type(cancelled, d.ReplyError)  # the shell replies
    assert disp.status(0.1)["queries_cancelled"] == 1 and disp.status(0.1)["queries_active"] == 0
    # A late result is ignored and sends nothing more; the slot takes a new query.
    late = disp.handle(d.AttemptFinished(out[0].attempt_id, 0.2, outcomes=outcomes_for(out[0].job)))
    assert not sends(late) and not of_type(late, d.ReplyAnswer)
    assert sends(disp.handle(d.QuerySubmitted("q2", plan(), 0.3)))
    unknown = disp.handle(d.QueryAbandoned("no-such-query", 0.4))  # nothing to cancel, nothing to reply
    assert not of_type(unknown, d.CancelJobs) and not of_type(unknown, d.ReplyError)
    assert disp.status(0.4)["queries_cancelled"] == 1
