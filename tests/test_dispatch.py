"""The dispatcher as a pure state machine: stimuli in, instructions out, no network.

``Harness`` runs the plan instructions (BuildPlan, FeedPlan) inline, as the
coordinator's plan threads would, so a test drives a query from admission to
its answer with nothing but stimuli.
"""

import numpy as np
import pytest

from stackcause.coordinator import dispatch as d
from stackcause.coordinator.admission import QueryCost
from stackcause.coordinator.local import run_plan
from stackcause.coordinator.plans import RolloutJob, StabilityPlan
from stackcause.coordinator.requests import StabilityRequest
from stackcause.errors import Busy, FarmError, NoWorkers, SimulationFailed, StackcauseError
from stackcause.noise import SensorNoise
from stackcause.physics import RolloutOutcomes

from .towers import aligned


def plan(samples=100, job_rollouts=10):
    request = StabilityRequest(tower=aligned(2), samples=samples, seed=3,
                               sensor_noise=SensorNoise(sigma_x_m=0.004, sigma_y_m=0.004))
    return StabilityPlan(request, job_rollouts=job_rollouts)


def cost(rollouts=100):
    return QueryCost(rollouts, rollouts * 2 * 2.1, rollouts * 200, "samples")


def outcomes_for(job):
    """Stand-in physics: outcomes that are a function of the initial poses alone, as the engines' are."""
    top_x = job.poses[:, -1, 0] - job.poses[:, 0, 0]
    out = RolloutOutcomes.empty(job.rollouts, job.scene.n_blocks)
    out.fell[:] = top_x > 0.002
    out.block_fell[:, -1] = out.fell
    out.sim_time_s[:] = 0.2 + np.abs(top_x)
    return out


class StandIn:
    """The stand-in physics as a backend, for the in-process reference answer."""

    name = "mujoco"

    def simulate(self, scene, poses, settings):
        return outcomes_for(RolloutJob(0, scene, poses, settings))


def reference(make_plan=plan):
    return run_plan(make_plan(), StandIn())


def lies_for(job):
    """What a lying worker returns: every rollout fell."""
    out = RolloutOutcomes.empty(job.rollouts, job.scene.n_blocks)
    out.fell[:] = True
    out.block_fell[:] = True
    return out


def expected_p_stable():
    return reference()["p_stable"]


def of_type(instructions, cls):
    return [i for i in instructions if isinstance(i, cls)]


def sends(instructions):
    return of_type(instructions, d.SendJob)


class Harness:
    """A dispatcher whose plan work runs inline; ``request`` of a query is a function that makes its plan."""

    def __init__(self, config=None, **kw):
        self.disp = d.Dispatcher(config or d.DispatchConfig(verify_fraction=0.0, **kw))
        self.plans = {}
        self.plan_calls = []  # (query id, kind) in the order the dispatcher asked for them
        self.hold_plans = False  # when set, plan instructions are kept in .held instead of run
        self.held = []

    def handle(self, event):
        return self.run(self.disp.handle(event), getattr(event, "now", 0.0))

    def submit(self, query_id, make_plan=plan, now=0.0, client="c", rollouts=100):
        return self.handle(d.QueryArrived(query_id, make_plan, cost(rollouts), now, client=client))

    def join(self, worker_id, capacity=1, now=0.0, backend="mujoco"):
        return self.handle(d.WorkerJoined(worker_id, backend, capacity, now, zid=f"z-{worker_id}"))

    def run(self, instructions, now):
        out, pending = [], list(instructions)
        while pending:
            ins = pending.pop(0)
            if isinstance(ins, (d.BuildPlan, d.FeedPlan)):
                if self.hold_plans:
                    self.held.append(ins)
                    continue
                pending.extend(self.disp.handle(self.step(ins, now)))
            else:
                out.append(ins)
        return out

    def release(self, now=0.0):
        held, self.held = self.held, []
        out = []
        for ins in held:
            out += self.run(self.disp.handle(self.step(ins, now)), now)
        return out

    def step(self, ins, now):
        self.plan_calls.append((ins.query_id, type(ins).__name__))
        try:
            if isinstance(ins, d.BuildPlan):
                p = ins.request()
                self.plans[ins.query_id] = (ins.generation, p)
                return d.PlanStepped(ins.query_id, ins.generation, now, (p.start(),), progress=p.progress())
            gen, p = self.plans[ins.query_id]
            assert gen == ins.generation
            steps = []
            for job, outcomes in ins.results:
                steps.append(p.on_result(job, outcomes))
                if steps[-1].answer is not None:
                    break
            return d.PlanStepped(ins.query_id, ins.generation, now, tuple(steps), progress=p.progress())
        except StackcauseError as exc:
            return d.PlanStepped(ins.query_id, ins.generation, now, error=exc)

    def complete(self, pending, now=0.0, respond=None, drop=()):
        """Complete every SendJob in FIFO order (``respond(send)`` gives its outcomes) until nothing is left."""
        respond = respond or (lambda s: outcomes_for(s.job))
        replies = []
        pending = list(pending)
        while pending:
            s = pending.pop(0)
            now += 0.01
            if s.attempt_id in drop:
                out = self.handle(d.AttemptFinished(s.attempt_id, now))
            else:
                result = respond(s)
                if isinstance(result, dict):
                    out = self.handle(d.AttemptFinished(s.attempt_id, now, error=result))
                else:
                    out = self.handle(d.AttemptFinished(s.attempt_id, now, outcomes=result))
            pending.extend(sends(out))
            replies += of_type(out, d.ReplyAnswer) + of_type(out, d.ReplyError)
        return replies


# --- credits, membership, failover -------------------------------------------------------


def test_credits_bound_jobs_in_flight_per_worker():
    h = Harness(credits_per_slot=2)
    h.join("w1", 1)
    h.join("w2", 3)
    out = sends(h.submit("q"))
    per_worker = {w: sum(1 for s in out if s.worker_id == w) for w in ("w1", "w2")}
    assert per_worker == {"w1": 2, "w2": 6}
    assert all(s.zid == f"z-{s.worker_id}" for s in out)  # the shell counts replies only from this session
    [answer] = h.complete(out)
    assert answer.answer["p_stable"] == pytest.approx(expected_p_stable())
    assert h.disp.attempts == {}


def test_query_for_a_backend_without_workers_fails_at_once():
    h = Harness()
    h.join("w1", backend="pybullet")
    out = h.submit("q")
    [err] = of_type(out, d.ReplyError)
    assert isinstance(err.error, NoWorkers)
    assert "mujoco" in err.error.message and "pybullet" in err.error.message
    assert of_type(out, d.QueryEnded) == [d.QueryEnded("q")]


def test_a_dead_workers_jobs_are_redispatched_and_the_answer_is_unchanged():
    h = Harness()
    h.join("w1")
    h.join("w2")
    out = sends(h.submit("q"))
    pending = [s for s in out if s.worker_id == "w2"]
    pending += sends(h.handle(d.WorkerLeft("w1", 0.5)))
    assert all(s.worker_id == "w2" for s in pending)
    [answer] = h.complete(pending, now=0.5)
    assert answer.answer["p_stable"] == pytest.approx(expected_p_stable())
    assert answer.answer["rollouts"] == 100


def test_a_look_alike_token_neither_joins_nor_evicts_a_worker():
    h = Harness()
    h.join("w1", capacity=1)
    # Another session declares a token with w1's id (another capacity, its own session), then drops it.
    h.handle(d.WorkerJoined("w1", "mujoco", 64, 0.1, zid="z-intruder"))
    assert h.disp.workers["w1"].capacity == 1 and h.disp.workers["w1"].zid == "z-w1"
    h.handle(d.WorkerLeft("w1", 0.2, "mujoco", 64, "z-intruder"))
    assert "w1" in h.disp.workers
    h.handle(d.WorkerLeft("w1", 0.3, "mujoco", 1, "z-w1"))  # its own token: gone
    assert "w1" not in h.disp.workers


def test_a_failed_attempt_is_retried_and_its_worker_cools_down():
    h = Harness(quarantine_s=1.0)
    h.join("w1")
    h.join("w2")
    out = sends(h.submit("q"))
    failed = next(s for s in out if s.worker_id == "w1")
    again = sends(h.handle(d.AttemptFinished(failed.attempt_id, 0.1)))
    assert all(s.worker_id == "w2" for s in again)
    assert h.disp.workers["w1"].cooldown_until == pytest.approx(1.1)
    [answer] = h.complete([s for s in out if s is not failed] + again, now=1.2)
    assert answer.answer["p_stable"] == pytest.approx(expected_p_stable())


def test_a_result_arriving_twice_is_counted_once():
    h = Harness(job_timeout_s=1.0)
    h.join("w1")
    h.join("w2")
    out = sends(h.submit("q", lambda: plan(samples=20, job_rollouts=10)))
    slow, fast = out[0], out[1]
    dup = sends(h.handle(d.AttemptFinished(fast.attempt_id, 0.5, outcomes=outcomes_for(fast.job))))
    dup += sends(h.handle(d.Tick(2.0)))  # the slow job is duplicated on the other worker after its timeout
    assert [s.job_id for s in dup] == [slow.job_id]
    assert dup[0].worker_id != slow.worker_id
    out3 = h.handle(d.AttemptFinished(dup[0].attempt_id, 2.1, outcomes=outcomes_for(dup[0].job)))
    [answer] = of_type(out3, d.ReplyAnswer)
    assert answer.answer["samples"] == 20
    assert of_type(out3, d.CancelJobs) == [d.CancelJobs(slow.worker_id, (slow.job_id,))]
    late = h.handle(d.AttemptFinished(slow.attempt_id, 3.0, outcomes=outcomes_for(slow.job)))
    assert late == []  # ignored, nothing double-counted, credit returned
    assert h.disp.completed_rollouts == 20
    assert h.disp.workers[slow.worker_id].credits == h.disp.config.credits_per_slot


def test_every_worker_of_the_backend_leaving_fails_the_query_after_a_grace():
    h = Harness(no_worker_grace_s=2.0)
    h.join("w1")
    h.submit("q")
    h.handle(d.WorkerLeft("w1", 0.1))
    assert of_type(h.handle(d.Tick(1.0)), d.ReplyError) == []
    [err] = of_type(h.handle(d.Tick(3.5)), d.ReplyError)
    assert isinstance(err.error, NoWorkers)


def test_a_worker_joining_mid_query_gets_work():
    h = Harness(credits_per_slot=1)
    h.join("w1")
    assert len(sends(h.submit("q"))) == 1
    assert [s.worker_id for s in sends(h.join("w2", now=0.2))] == ["w2"]


def test_an_abandoned_query_cancels_its_jobs_frees_its_slot_and_ignores_late_results():
    h = Harness(max_active_queries=1)
    h.join("w1", capacity=2)
    out = sends(h.submit("q"))
    assert len(out) == 4
    cancelled = h.handle(d.QueryAbandoned("q", 0.1))
    cancels = of_type(cancelled, d.CancelJobs)
    assert {c.worker_id for c in cancels} == {"w1"}
    assert sorted(j for c in cancels for j in c.job_ids) == sorted(s.job_id for s in out)
    assert not of_type(cancelled, d.ReplyAnswer) and not of_type(cancelled, d.ReplyError)  # the shell replies
    assert h.disp.status(0.1)["queries_cancelled"] == 1 and h.disp.status(0.1)["queries_active"] == 0
    late = h.handle(d.AttemptFinished(out[0].attempt_id, 0.2, outcomes=outcomes_for(out[0].job)))
    assert not sends(late) and not of_type(late, d.ReplyAnswer)
    assert sends(h.submit("q2", now=0.3))
    unknown = h.handle(d.QueryAbandoned("no-such-query", 0.4))
    assert not of_type(unknown, d.CancelJobs) and not of_type(unknown, d.ReplyError)


# --- engine faults and malformed results ----------------------------------------------------


def test_an_engine_error_is_retried_elsewhere_and_the_failing_worker_quarantined():
    h = Harness(fault_strikes=2, fault_quarantine_s=30.0)
    h.join("bad")
    h.join("good")
    boom = {"code": "simulation_failed", "message": "mujoco raised RuntimeError"}
    replies = h.complete(sends(h.submit("q")), respond=lambda s: boom if s.worker_id == "bad" else outcomes_for(s.job))
    [answer] = replies
    assert isinstance(answer, d.ReplyAnswer)
    assert answer.answer["p_stable"] == pytest.approx(expected_p_stable())
    status = h.disp.status(1.0)
    bad = next(w for w in status["workers"] if w["id"] == "bad")
    assert bad["quarantined"] and "2 failed attempts in a row" in bad["reason"] and bad["quarantined_for_s"] > 25
    assert h.disp.workers["bad"].jobs_done == 0


def test_a_job_fails_its_query_only_when_every_eligible_worker_failed_it():
    h = Harness(fault_strikes=99)
    h.join("w1")
    h.join("w2")
    out = sends(h.submit("q", lambda: plan(samples=10, job_rollouts=10)))
    boom = {"code": "simulation_failed", "message": "diverged"}
    first = h.handle(d.AttemptFinished(out[0].attempt_id, 0.1, error=boom))
    assert not of_type(first, d.ReplyError)
    [retry] = sends(first)
    assert retry.worker_id != out[0].worker_id and retry.job_id == out[0].job_id
    [err] = of_type(h.handle(d.AttemptFinished(retry.attempt_id, 0.2, error=boom)), d.ReplyError)
    assert isinstance(err.error, SimulationFailed)
    assert "every eligible worker" in err.error.message and "w1" in err.error.message and "w2" in err.error.message


def test_a_malformed_result_quarantines_its_worker_and_leaves_nothing_stuck():
    h = Harness(credits_per_slot=2)
    h.join("broken")
    h.join("good")
    pending = []
    for k in range(4):
        pending += sends(h.submit(f"q{k}", client=f"c{k}"))

    def respond(s):
        out = outcomes_for(s.job)
        if s.worker_id == "broken":
            out.max_tilt_deg = out.max_tilt_deg[:-1]  # one array of the wrong length
        return out

    replies = h.complete(pending, respond=respond)
    assert len([r for r in replies if isinstance(r, d.ReplyAnswer)]) == 4
    status = h.disp.status(1.0)
    assert status["queries_active"] == 0 and status["jobs_in_flight"] == 0
    broken = next(w for w in status["workers"] if w["id"] == "broken")
    assert broken["quarantined"] and "max_tilt_deg" in broken["reason"]


def _all_sends(h):
    """SendJobs the dispatcher issued that have not finished yet (rebuilt from its attempts)."""
    return [d.SendJob(a.attempt_id, a.job_id, a.worker_id, "mujoco", a.job) for a in list(h.disp.attempts.values())]


def test_a_plan_error_fails_its_query_without_leaving_it_stuck():
    def broken_plan():
        p = plan(samples=20, job_rollouts=10)

        def on_result(job, outcomes):
            raise SimulationFailed("the plan refused the result")
        p.on_result = on_result
        return p

    h = Harness()
    h.join("w1", capacity=2)
    [err] = h.complete(sends(h.submit("q", broken_plan)))
    assert isinstance(err, d.ReplyError) and "refused" in err.error.message
    assert h.disp.status(0.1)["queries_active"] == 0 and h.disp.attempts == {}


# --- verification -----------------------------------------------------------------------------


def test_verification_reruns_jobs_on_another_worker_and_never_changes_the_answer():
    plain = Harness()
    checked = Harness(d.DispatchConfig(verify_fraction=1.0, verify_seed=7))
    answers = []
    for h in (plain, checked):
        h.join("w1")
        h.join("w2")
        [answer] = h.complete(sends(h.submit("q")))
        answers.append(answer.answer)
    assert answers[0] == answers[1] == {**reference(), "backend": "mujoco"}
    assert checked.disp.completed_rollouts == 100 and checked.disp.checked_rollouts == 100
    assert checked.disp.jobs_verified == 10 and checked.disp.mismatches == 0
    assert all(w.jobs_verified == 10 for w in checked.disp.workers.values())


def test_the_verified_fraction_is_the_configured_one_and_depends_on_the_secret_seed():
    from stackcause.coordinator.verification import selected

    ids = [f"q{k}.0.{j}" for k in range(20) for j in range(100)]
    picks = {seed: {i for i in ids if selected(seed, i, 0.1)} for seed in (1, 2)}
    assert all(0.08 < len(p) / len(ids) < 0.12 for p in picks.values())
    assert picks[1] != picks[2]


@pytest.mark.parametrize("liar_position", ["first", "verifier"])
def test_a_lying_worker_is_outvoted_convicted_and_the_answer_is_the_honest_one(liar_position):
    h = Harness(d.DispatchConfig(verify_fraction=1.0, verify_seed=1))
    liar = "liar"
    h.join("w0")
    h.join("w5")
    if liar_position == "first":
        h.join(liar)  # it gets first runs of the query's jobs
    out = sends(h.submit("q", lambda: plan(samples=40)))
    if liar_position == "verifier":
        out += sends(h.join(liar))  # joined once the first runs were out: it gets only the checks
        assert out and all(s.worker_id != liar for s in out)

    def respond(s):
        return lies_for(s.job) if s.worker_id == liar else outcomes_for(s.job)

    replies = h.complete(out, respond=respond)
    [answer] = replies
    assert isinstance(answer, d.ReplyAnswer)
    assert answer.answer == {**reference(lambda: plan(samples=40)), "backend": "mujoco"}
    status = h.disp.status(5.0)
    by_id = {w["id"]: w for w in status["workers"]}
    assert by_id[liar]["convicted"] and "disagreed" in by_id[liar]["reason"]
    assert status["verification"]["workers_convicted"] == 1 and status["verification"]["mismatches"] >= 1
    # If the plan had used one of its results, it was rebuilt (reusing the honest results); otherwise not.
    assert status["verification"]["plans_rebuilt"] == (1 if liar_position == "first" else 0)
    assert any(e["code"] == "convicted" for e in status["recent_errors"])
    # Once convicted it gets no more jobs.
    more = sends(h.submit("q2"))
    assert more and all(s.worker_id != liar for s in more)


def test_the_answer_is_held_until_its_checks_are_in():
    h = Harness(d.DispatchConfig(verify_fraction=1.0, verify_seed=1, credits_per_slot=1))
    h.join("w1")
    h.join("w2")
    out = sends(h.submit("q", lambda: plan(samples=10, job_rollouts=10)))
    [first] = out
    check = sends(h.handle(d.AttemptFinished(first.attempt_id, 0.1, outcomes=outcomes_for(first.job))))
    assert [s.worker_id for s in check] == [w for w in ("w1", "w2") if w != first.worker_id]
    assert not of_type(h.disp.handle(d.Tick(0.2)), d.ReplyAnswer)  # the plan has its answer; the check is out
    [answer] = of_type(h.handle(d.AttemptFinished(check[0].attempt_id, 0.3, outcomes=outcomes_for(check[0].job))),
                       d.ReplyAnswer)
    assert answer.answer["samples"] == 10


def test_three_different_results_fail_the_query_with_a_clear_error():
    h = Harness(d.DispatchConfig(verify_fraction=1.0, verify_seed=1))
    for w in ("w1", "w2", "w3"):
        h.join(w)

    def respond(s):
        out = outcomes_for(s.job)
        out.sim_time_s[:] = int(s.worker_id[1])  # every worker its own floating-point noise
        return out

    replies = h.complete(sends(h.submit("q", lambda: plan(samples=10, job_rollouts=10))), respond=respond)
    [err] = replies
    assert isinstance(err, d.ReplyError) and isinstance(err.error, FarmError)
    assert "3 different results" in err.error.message and "labels" in err.error.message


def test_labels_comparison_tolerates_floating_point_differences():
    h = Harness(d.DispatchConfig(verify_fraction=1.0, verify_seed=1, verify_compare="labels"))
    for w in ("w1", "w2"):
        h.join(w)

    def respond(s):
        out = outcomes_for(s.job)
        out.sim_time_s[:] += 1e-12 * int(s.worker_id[1])
        return out

    [answer] = h.complete(sends(h.submit("q")), respond=respond)
    assert isinstance(answer, d.ReplyAnswer) and h.disp.mismatches == 0 and h.disp.jobs_verified == 10


def test_a_mismatch_no_third_worker_can_decide_fails_after_the_grace():
    h = Harness(d.DispatchConfig(verify_fraction=1.0, verify_seed=1, no_worker_grace_s=1.0, credits_per_slot=1))
    h.join("w1")
    h.join("w2")
    [first] = sends(h.submit("q", lambda: plan(samples=10, job_rollouts=10)))
    [check] = sends(h.handle(d.AttemptFinished(first.attempt_id, 0.1, outcomes=outcomes_for(first.job))))
    h.handle(d.AttemptFinished(check.attempt_id, 0.2, outcomes=lies_for(check.job)))
    assert not of_type(h.handle(d.Tick(0.5)), d.ReplyError)
    [err] = of_type(h.handle(d.Tick(1.5)), d.ReplyError)
    assert "disagree" in err.error.message and "no other worker can decide" in err.error.message


def test_with_credential_identities_a_convicted_machine_stays_out():
    h = Harness(d.DispatchConfig(verify_fraction=1.0, verify_seed=1, identities="credential", ban_s=100.0))
    for w in ("a/1-aa", "b/1-bb", "liar/1-cc"):
        h.join(w)
    h.complete(sends(h.submit("q")), respond=lambda s: lies_for(s.job) if s.worker_id.startswith("liar") else
               outcomes_for(s.job))
    assert h.disp.workers["liar/1-cc"].convicted
    h.handle(d.WorkerLeft("liar/1-cc", 1.0))
    h.join("liar/2-dd", now=2.0)  # the same machine, restarted
    assert h.disp.workers["liar/2-dd"].convicted
    assert h.disp.status(2.0)["banned_names"] == ["liar"]


# --- admission and fair share ---------------------------------------------------------------


def test_queries_beyond_the_bound_are_refused_as_busy_with_a_retry_time():
    h = Harness(max_active_queries=2)
    h.join("w1")
    h.submit("a", client="x")
    h.submit("b", client="y")
    [err] = of_type(h.submit("c", client="z"), d.ReplyError)
    assert isinstance(err.error, Busy)
    assert 0.5 <= err.error.details["retry_after_s"] <= 60 and err.error.details["limit_name"] == "max_active_queries"


def test_one_client_is_refused_at_its_own_limit_while_others_are_admitted():
    h = Harness(max_queries_per_client=2, max_active_queries=10)
    h.join("w1")
    h.submit("a1", client="a")
    h.submit("a2", client="a")
    [err] = of_type(h.submit("a3", client="a"), d.ReplyError)
    assert isinstance(err.error, Busy) and err.error.details["limit_name"] == "max_queries_per_client"
    assert not of_type(h.submit("b1", client="b"), d.ReplyError)


def test_memory_bound_refuses_a_query_that_would_not_fit():
    h = Harness(max_active_memory_mb=1.0)
    h.join("w1")
    h.submit("a", client="a", rollouts=4000)  # 0.8 MB
    [err] = of_type(h.submit("b", client="b", rollouts=4000), d.ReplyError)
    assert isinstance(err.error, Busy) and err.error.details["limit_name"] == "max_active_memory_mb"


def test_the_farm_is_shared_fairly_between_clients_not_by_query_count():
    h = Harness(credits_per_slot=1, max_queries_per_client=8)
    h.join("w1")
    first = sends(h.submit("a0", client="a"))
    for k in range(1, 6):
        h.submit(f"a{k}", client="a")
    h.submit("b0", client="b")
    served = []
    pending = first
    for _ in range(20):
        s = pending.pop(0)
        served.append(s.job_id.split("-")[0][0] if "-" in s.job_id else s.job_id[0])
        pending += sends(h.handle(d.AttemptFinished(s.attempt_id, 0.1, outcomes=outcomes_for(s.job))))
    # Client a has six queries, client b one: after the first job they alternate.
    assert served[1:11].count("b") == 5


def test_a_clients_queries_take_turns():
    h = Harness(credits_per_slot=1)
    h.join("w1", capacity=2)
    first = sends(h.submit("big", lambda: plan(samples=200)))
    h.submit("small", lambda: plan(samples=10))
    nxt = sends(h.handle(d.AttemptFinished(first[0].attempt_id, 0.1, outcomes=outcomes_for(first[0].job))))
    assert nxt[0].job_id.startswith("small.")


def test_plan_work_goes_one_step_per_client_at_a_time():
    h = Harness(plan_slots=2)
    h.hold_plans = True
    h.join("w1")
    h.submit("a1", client="a")
    h.submit("a2", client="a")
    h.submit("b1", client="b")
    assert sorted(q for q, _ in [(i.query_id, 0) for i in h.held]) == ["a1", "b1"]
    h.hold_plans = False
    h.release()
    assert ("a2", "BuildPlan") in h.plan_calls  # a's second plan is built once its first step is back
