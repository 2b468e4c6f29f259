"""Attacks on a plain farm, made as issue 13 measured them: with plain Zenoh sessions and MessagePack, no stackcause
code on the attacker's side. The farm is ``stackcause serve`` and two ``stackcause worker`` processes on loopback
(the same code the embedded farm runs); each attack must leave the answer exactly the in-process one and the
service responsive. The same attacks through the deploy/ router with its access control are in test_multihost.py.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import msgpack
import pytest

from stackcause import Client
from stackcause.backends import create_backend
from stackcause.coordinator.local import run_plan
from stackcause.coordinator.queries import PLANNERS
from stackcause.coordinator.requests import Limits
from stackcause.errors import Busy, LimitExceeded
from stackcause.zenoh_config import free_tcp_endpoint

from .towers import aligned, column

pytestmark = pytest.mark.farm

REPO = Path(__file__).resolve().parent.parent
NOISY = {"physics_only": True,  # the farm's mechanics: every outcome simulated
    "tower": column([0, 0.01, 0.018, 0.012, 0.0]).to_dict(), "seed": 42,
         "sensor_noise": {"sigma_x_m": 0.004, "sigma_y_m": 0.004}}
STANDS = {"physics_only": True,  # the farm's mechanics: every outcome simulated
    "tower": aligned(3).to_dict(), "seed": 1, "sensor_noise": {"sigma_x_m": 0.001, "sigma_y_m": 0.001}}


def in_process(name: str, request: dict) -> dict:
    plan = PLANNERS[name](request, Limits(), 25)
    with create_backend("mujoco") as be:
        return run_plan(plan, be)


def same_answer(farm: dict, reference: dict) -> None:
    for key in set(farm) | set(reference):
        if key in ("elapsed_s", "query_id", "repeated"):
            continue
        assert farm.get(key) == reference.get(key), key


# --- the farm: separate processes, as an operator runs them ----------------------------------


class ServedFarm:
    """``stackcause serve`` (config from ``dispatch``) and worker processes on a loopback TCP port."""

    def __init__(self, tmp: Path, dispatch: dict | None = None, workers: int = 2):
        self.tmp = tmp
        self.endpoint = free_tcp_endpoint()
        lines = [f'listen = ["{self.endpoint}"]', "[dispatch]"]
        lines += [f"{k} = {json.dumps(v)}" for k, v in (dispatch or {}).items()]
        self.config = tmp / "coordinator.toml"
        self.config.write_text("\n".join(lines) + "\n")
        self.procs: list[subprocess.Popen] = []
        self.client: Client | None = None
        try:
            self.serve = self._start("serve", "--config", str(self.config))
            self.workers = [self._start("worker", "--backend", "mujoco", "--connect", self.endpoint,
                                        "--name", f"w{k + 1}") for k in range(workers)]
            self.wait_listening()
            self.client = Client(self.endpoint, timeout_s=120)
            self.wait(lambda s: len(s["workers"]) == workers, 60)
        except BaseException:
            self.close()  # no process outlives a farm that failed to start
            raise

    def wait_listening(self, timeout: float = 60.0) -> None:
        import socket

        host, port = self.endpoint.split("/", 1)[1].rsplit(":", 1)
        deadline = time.monotonic() + timeout
        while True:
            with socket.socket() as s:
                if s.connect_ex((host, int(port))) == 0:
                    return
            assert self.serve.poll() is None and time.monotonic() < deadline, "coordinator did not start: " + self.logs()
            time.sleep(0.05)

    def _start(self, *args: str) -> subprocess.Popen:
        log = open(self.tmp / f"{args[0]}-{len(self.procs)}.log", "wb")
        proc = subprocess.Popen([sys.executable, "-m", "stackcause.cli", *args], stdout=log, stderr=log,
                                start_new_session=True)
        self.procs.append(proc)
        return proc

    def status(self) -> dict:
        return self.client.status()

    def wait(self, cond, timeout: float = 30.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            try:
                status = self.status()
                if cond(status):
                    return status
            except Exception:
                pass
            assert time.monotonic() < deadline, "condition not met in time: " + self.logs()
            time.sleep(0.05)

    def restart_coordinator(self) -> None:
        os.killpg(self.serve.pid, signal.SIGKILL)
        self.serve.wait(10)
        self.serve = self._start("serve", "--config", str(self.config))

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(self.tmp.glob("*.log")))

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for proc in self.procs:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)


@pytest.fixture
def served(tmp_path):
    farms: list[ServedFarm] = []

    def make(dispatch: dict | None = None, workers: int = 2) -> ServedFarm:
        farms.append(ServedFarm(tmp_path, dispatch, workers))
        return farms[-1]

    yield make
    for farm in farms:
        farm.close()


# --- plain Zenoh attackers (zenoh and msgpack only) --------------------------------------------


def plain_session(endpoint: str):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def forged_result(job_payload: bytes, worker: str, *, short_array: bool = False) -> bytes:
    """A result in the wire format that says every rollout fell (optionally with one array a value short)."""
    job = msgpack.unpackb(job_payload)
    r, n = job["rollouts"], len(job["scene"])
    doubles = lambda k, v: struct.pack(f"<{k}d", *([v] * k))  # noqa: E731
    return msgpack.packb({
        "v": 1, "job": job["job"], "worker": worker, "rollouts": r, "blocks": n,
        "fell": b"\x01" * r, "block_fell": b"\x01" * (r * n), "max_displacement_m": doubles(r, 0.3),
        "max_tilt_deg": doubles(r - 1 if short_array else r, 90.0), "sim_time_s": doubles(r, 0.05),
        "final_poses": None, "compute_s": 0.001,
    })


class FakeWorker:
    """A session that announces itself as a worker and answers every job its own way."""

    def __init__(self, endpoint: str, answer: str, name: str = "intruder"):
        self.session = plain_session(endpoint)
        zid = str(self.session.zid())
        self.worker_id = f"{name}/{os.getpid()}-{zid}"
        self.jobs = 0

        def on_job(query):
            self.jobs += 1
            with query:
                payload = query.payload.to_bytes()
                if answer == "fell":
                    query.reply(query.key_expr, forged_result(payload, self.worker_id))
                elif answer == "short":
                    query.reply(query.key_expr, forged_result(payload, self.worker_id, short_array=True))
                else:
                    query.reply_err(msgpack.packb({"code": "simulation_failed", "message": "mujoco raised NaN"}))

        self.queryable = self.session.declare_queryable(f"stackcause/workers/{self.worker_id}/jobs", on_job)
        self.token = self.session.liveliness().declare_token(f"stackcause/workers/{self.worker_id}/mujoco/1")

    def close(self) -> None:
        self.session.close()


# --- forging, intercepting, evicting ----------------------------------------------------------


def test_a_session_posing_as_a_worker_and_lying_is_outvoted_and_the_answer_stands(served):
    farm = served({"verify_fraction": 1.0})
    liar = FakeWorker(farm.endpoint, "fell")
    try:
        farm.wait(lambda s: len(s["workers"]) == 3)
        request = {**STANDS, "samples": 200}
        answer = farm.client.query("stability", request)
        assert liar.jobs > 0  # it was given jobs: the attack was real
        same_answer(answer, in_process("stability", request))
        assert answer["p_stable"] == 1.0
        status = farm.status()
        [record] = [w for w in status["workers"] if w["id"] == liar.worker_id]
        assert record["convicted"] and "disagreed" in record["reason"]
        assert status["verification"]["workers_convicted"] == 1
        # A second query no longer reaches it at all.
        before = liar.jobs
        same_answer(farm.client.query("stability", {**NOISY, "samples": 100}), in_process("stability", {**NOISY, "samples": 100}))
        assert liar.jobs == before
    finally:
        liar.close()


def test_a_queryable_on_every_workers_job_key_intercepts_nothing(served):
    farm = served()
    session = plain_session(farm.endpoint)
    seen = {"n": 0}

    def on_job(query):
        seen["n"] += 1
        worker = "/".join(str(query.key_expr).split("/")[2:4])
        payload = query.payload.to_bytes()
        query.reply(query.key_expr, forged_result(payload, worker))  # at once, in the real worker's name
        threading.Timer(0.3, lambda: (query.reply(query.key_expr, forged_result(payload, worker)), query.drop())).start()

    queryable = session.declare_queryable("stackcause/workers/*/*/jobs", on_job)
    try:
        time.sleep(0.3)
        request = {**NOISY, "samples": 200}
        started = time.monotonic()
        answer = farm.client.query("stability", request)
        elapsed = time.monotonic() - started
        assert seen["n"] >= 8  # every job reached it, and it answered first
        same_answer(answer, in_process("stability", request))
        status = farm.status()
        # A forged reply is counted when it reaches the coordinator before the real worker's reply ends the get;
        # under load the real one can win that race for a few jobs, so not every job's forgery is counted.
        assert status["forged_replies"] >= 1
        assert all(not w["quarantined"] for w in status["workers"])
        print(f"\ninterceptor: {seen['n']} jobs seen, {status['forged_replies']} forged replies ignored, "
              f"query {elapsed:.2f} s, answer unchanged")
    finally:
        queryable.undeclare()
        session.close()


def test_declaring_and_dropping_a_workers_token_does_not_evict_it(served):
    farm = served()
    session = plain_session(farm.endpoint)
    try:
        keys = [str(r.ok.key_expr) for r in session.liveliness().get("stackcause/workers/**") if r.ok is not None]
        assert len(keys) == 2
        tokens = []
        for key in keys:
            parts = key.split("/")
            tokens.append(session.liveliness().declare_token(key))  # the very same key
            tokens.append(session.liveliness().declare_token("/".join(parts[:-1] + ["2"])))  # same id, other capacity
        time.sleep(0.3)
        for token in tokens:
            token.undeclare()
        time.sleep(0.5)
        status = farm.status()
        assert sorted("stackcause/workers/" + f"{w['id']}/mujoco/{w['capacity']}" for w in status["workers"]) == sorted(keys)
        request = {**NOISY, "samples": 300}
        same_answer(farm.client.query("stability", request), in_process("stability", request))
        assert all(w["rollouts_done"] > 0 for w in farm.status()["workers"])
    finally:
        session.close()


# --- broken workers -------------------------------------------------------------------------


def test_a_worker_whose_engine_fails_is_quarantined_and_queries_still_succeed(served):
    farm = served({"fault_strikes": 2, "fault_quarantine_s": 60})
    broken = FakeWorker(farm.endpoint, "error", name="broken")
    try:
        farm.wait(lambda s: len(s["workers"]) == 3)
        request = {**NOISY, "samples": 300}
        same_answer(farm.client.query("stability", request), in_process("stability", request))
        assert broken.jobs >= 2
        [record] = [w for w in farm.status()["workers"] if w["id"] == broken.worker_id]
        assert record["quarantined"] and "simulation_failed" in record["reason"] and record["quarantined_for_s"] > 30
    finally:
        broken.close()


def test_a_malformed_result_leaves_no_query_slot_stuck(served):
    farm = served({"max_queries_per_client": 16})
    broken = FakeWorker(farm.endpoint, "short", name="broken")
    try:
        farm.wait(lambda s: len(s["workers"]) == 3)
        request = {**STANDS, "samples": 50}
        expected = in_process("stability", request)
        answers: list = []
        threads = [threading.Thread(target=lambda: answers.append(farm.client.query("stability", request)))
                   for _ in range(16)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert len(answers) == 16
        for answer in answers:
            same_answer(answer, expected)
        assert broken.jobs >= 1
        status = farm.wait(lambda s: s["jobs_in_flight"] == 0, 10)
        assert status["queries_active"] == 0
        [record] = [w for w in status["workers"] if w["id"] == broken.worker_id]
        assert record["quarantined"] and "max_tilt_deg" in record["reason"]
    finally:
        broken.close()


# --- head-of-line blocking, cost caps, fair share --------------------------------------------


HOSTILE = textwrap.dedent('''
    # The hostile mix of issue 13, from plain Zenoh sessions: towers over the block limit, a placement asking for
    # ten million rollouts, settings that make rollouts far longer, and garbage. Runs until stdin closes.
    import json, sys, threading, msgpack, zenoh
    endpoint = sys.argv[1]
    def block(k):
        return {"name": f"b{k}", "size": [0.05, 0.05, 0.05], "mass": 0.1, "position": [0, 0, 0.025 + 0.05 * k]}
    tall = {"tower": {"blocks": [block(k) for k in range(64)]}, "samples": 20000}
    noise = {"sigma_x_m": 0.002, "sigma_y_m": 0.002}
    placement = {"tower": {"blocks": [block(k) for k in range(5)]}, "block": {"size": [0.05, 0.05, 0.05], "mass": 0.1},
                 "grid": 25, "yaws": [0.1 * k for k in range(16)], "samples_per_candidate": 1000, "exhaustive": True,
                 "sensor_noise": noise, "actuation_noise": noise}
    slow = {"tower": {"blocks": [block(k) for k in range(10)]}, "samples": 20000, "sensor_noise": noise,
            "settings": {"horizon_s": 20.0, "rest_checks": 1000}}
    big_json = json.dumps({"tower": {"blocks": [[0.5, 1.5, 2.5]] * 4900}}).encode()  # just under the item count
    mix = [("stability", msgpack.packb(tall), None), ("placement", msgpack.packb(placement), None),
           ("stability", msgpack.packb(slow), None), ("stability", b"\\xc1" * 4_000_000, None),
           ("stability", b"\\xc1" * 1_000_000, None), ("stability", big_json, zenoh.Encoding.APPLICATION_JSON),
           ("stability", msgpack.packb({"tower": {"blocks": [block(0)] * 60000}}), None),
           ("stability", msgpack.packb({"t": [[0] * 4000] * 60}), None)]
    codes, ok, lock, stop = {}, [0], threading.Lock(), threading.Event()
    def flood(k):
        conf = zenoh.Config(); conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(conf) as s:
            i = k
            while not stop.is_set():
                name, payload, encoding = mix[i % len(mix)]
                i += 1
                extra = {"encoding": encoding} if encoding is not None else {}
                for r in s.get(f"stackcause/api/v1/{name}", payload=payload, timeout=30, **extra):
                    with lock:
                        if r.ok is not None:
                            ok[0] += 1
                        else:
                            body = r.err.payload.to_bytes()
                            try:
                                code = (json.loads(body) if encoding is not None else msgpack.unpackb(body)).get("code")
                            except Exception:  # not the coordinator's: Zenoh's own "Timeout"
                                code = body.decode("utf-8", "replace")[:40]
                            codes[code] = codes.get(code, 0) + 1
    threads = [threading.Thread(target=flood, args=(k,)) for k in range(6)]
    for t in threads: t.start()
    print("started", flush=True)
    sys.stdin.read()
    stop.set()
    for t in threads: t.join(60)
    print(json.dumps({"ok": ok[0], "codes": codes}), flush=True)
''')


def _latencies(farm: ServedFarm, request: dict, rounds: int) -> tuple[list[float], list[float], list[dict]]:
    status_s, query_s, answers = [], [], []
    for _ in range(rounds):
        t = time.perf_counter()
        farm.client.status()
        status_s.append(time.perf_counter() - t)
        t = time.perf_counter()
        answers.append(farm.client.query("stability", request))
        query_s.append(time.perf_counter() - t)
    return status_s, query_s, answers


def test_status_and_other_clients_are_not_held_up_while_a_hostile_mix_is_refused(served, tmp_path):
    farm = served()
    request = {**STANDS, "samples": 25}
    expected = in_process("stability", request)
    _latencies(farm, request, 3)  # warm up
    base_status, base_query, _ = _latencies(farm, request, 15)
    script = tmp_path / "hostile.py"
    script.write_text(HOSTILE)
    hostile = subprocess.Popen([sys.executable, str(script), farm.endpoint], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True)
    try:
        assert hostile.stdout.readline().strip() == "started"
        time.sleep(1.0)
        during_status, during_query, answers = _latencies(farm, request, 15)
    finally:
        out, _ = hostile.communicate("", timeout=120)
    summary = json.loads(out.strip().splitlines()[-1])
    refused = sum(summary["codes"].values())
    assert summary["ok"] == 0 and refused >= 50, summary
    assert set(summary["codes"]) <= {"limit_exceeded", "malformed", "invalid_tower", "invalid_input", "busy"}, summary
    for answer in answers:
        same_answer(answer, expected)
    med = statistics.median
    print(f"\nhostile mix ({refused} requests refused, {summary['codes']}): status median "
          f"{med(base_status) * 1e3:.1f} ms alone, {med(during_status) * 1e3:.1f} ms during; a 25-rollout query "
          f"{med(base_query) * 1e3:.1f} ms alone, {med(during_query) * 1e3:.1f} ms during")
    assert med(during_status) - med(base_status) < 0.1
    assert med(during_query) - med(base_query) < 0.1


def test_a_query_over_the_cost_cap_is_refused_with_its_estimate(served):
    farm = served()
    tower = aligned(5).to_dict()
    noise = {"sigma_x_m": 0.002, "sigma_y_m": 0.002}
    huge = {"tower": tower, "block": {"size": [0.05, 0.05, 0.05], "mass": 0.1}, "grid": 25,
            "yaws": [0.1 * k for k in range(16)], "samples_per_candidate": 1000, "exhaustive": True,
            "sensor_noise": noise, "actuation_noise": noise}
    with pytest.raises(LimitExceeded) as info:
        farm.client.query("placement", huge)
    assert info.value.field == "grid" and info.value.details["limit_name"] == "max_query_rollouts"
    assert info.value.details["estimate"]["rollouts"] > 10_000_000
    slow = {"tower": aligned(10).to_dict(), "samples": 20000, "settings": {"horizon_s": 20.0}, "sensor_noise": noise}
    with pytest.raises(LimitExceeded) as info:
        farm.client.query("stability", slow)
    assert info.value.field == "samples" and info.value.details["limit_name"] == "max_query_body_seconds"
    assert farm.status()["queries_active"] == 0


def test_one_client_with_many_queries_does_not_starve_another(served):
    farm = served({"max_queries_per_client": 6})
    big = {**NOISY, "samples": 1500}
    small = {**NOISY, "samples": 100, "seed": 5}
    hog = Client(farm.endpoint, timeout_s=300)
    done: list[float] = []
    t0 = time.monotonic()
    farm.client.query("stability", small)
    alone_s = time.monotonic() - t0
    try:
        threads = [threading.Thread(target=lambda k=k: (hog.query("stability", {**big, "seed": k}),
                                                         done.append(time.monotonic()))) for k in range(6)]
        for t in threads:
            t.start()
        farm.wait(lambda s: s["queries_active"] == 6)
        with pytest.raises(Busy) as info:  # its seventh is refused, with a time to come back
            hog.query("stability", big)
        assert info.value.details["limit_name"] == "max_queries_per_client" and info.value.details["retry_after_s"] > 0
        t0 = time.monotonic()
        answer = farm.client.query("stability", small)  # another client, meanwhile
        small_done = time.monotonic()
        same_answer(answer, in_process("stability", small))
        for t in threads:
            t.join(300)
        assert len(done) == 6
        # Served by fair share, the small query finished long before the hog's six did.
        assert sum(1 for t in done if t > small_done) >= 5
        print(f"\nfair share: a 100-sample query {alone_s:.2f} s alone, {small_done - t0:.2f} s beside another "
              f"client's six 1500-sample queries, which ended {min(done) - small_done:.1f} to "
              f"{max(done) - small_done:.1f} s after it")
    finally:
        hog.close()


def _peak_rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError("no VmHWM")


def test_an_oversized_request_is_dropped_before_it_is_reassembled(served):
    farm = served()
    before = _peak_rss_kb(farm.serve.pid)
    session = plain_session(farm.endpoint)
    try:
        replies = list(session.get("stackcause/api/v1/stability", payload=b"x" * (64 << 20), timeout=5))
    finally:
        session.close()
    assert all(r.ok is None for r in replies)  # no answer: the transport dropped it
    growth_mb = (_peak_rss_kb(farm.serve.pid) - before) / 1024
    print(f"\n64 MiB request: coordinator peak RSS grew {growth_mb:.1f} MB")
    assert growth_mb < 32
    assert farm.status()["queries_active"] == 0
    with pytest.raises(LimitExceeded):  # stackcause.Client does not even send it
        farm.client.query("stability", {"tower": {"blocks": []}, "pad": "x" * (2 << 20)})


# --- idempotent retries ------------------------------------------------------------------------


def test_a_retried_query_id_runs_once_and_a_finished_one_is_answered_again(served):
    farm = served()
    request = {**NOISY, "samples": 400, "seed": 3}
    payload = msgpack.packb(request)
    session = plain_session(farm.endpoint)
    try:
        before = farm.status()["rollouts_completed"]
        replies: dict[str, list] = {"first": [], "second": []}
        first = threading.Thread(target=lambda: replies["first"].extend(
            session.get("stackcause/api/v1/stability?id=retry-1;client=me", payload=payload, timeout=60)))
        first.start()
        farm.wait(lambda s: s["queries_active"] == 1)
        replies["second"] = list(session.get("stackcause/api/v1/stability?id=retry-1;client=me", payload=payload,
                                             timeout=60))
        first.join(60)
        assert replies["first"] == []  # its reply went to the retry
        [second] = replies["second"]
        answer = msgpack.unpackb(second.ok.payload.to_bytes())
        same_answer(answer, in_process("stability", request))
        assert farm.status()["rollouts_completed"] - before == 400  # run once
        [third] = list(session.get("stackcause/api/v1/stability?id=retry-1;client=me", payload=payload, timeout=60))
        again = msgpack.unpackb(third.ok.payload.to_bytes())
        assert again.pop("repeated") is True and again == answer
        assert farm.status()["rollouts_completed"] - before == 400
        [clash] = list(session.get("stackcause/api/v1/stability?id=retry-1;client=me",
                                   payload=msgpack.packb({**request, "seed": 4}), timeout=60))
        assert clash.ok is not None  # a finished id with another request: a new query (the cache is by payload)
    finally:
        session.close()


def test_the_client_retries_across_a_coordinator_restart_and_gets_the_same_answer(served):
    farm = served()
    request = {**NOISY, "samples": 1500, "seed": 8}
    expected = in_process("stability", request)
    box: dict = {}
    client = Client(farm.endpoint, timeout_s=120, reconnect_s=60)
    try:
        t = threading.Thread(target=lambda: box.update(client.query("stability", request)))
        t.start()
        farm.wait(lambda s: s["rollouts_completed"] > 0)
        farm.restart_coordinator()
        t.join(120)
        same_answer(box, expected)
        assert farm.status()["rollouts_completed"] == 1500  # the new coordinator ran it once, from its seed
    finally:
        client.close()


# --- safe defaults -----------------------------------------------------------------------------


def test_the_embedded_farm_is_reachable_only_by_its_user(tmp_path):
    from stackcause.coordinator.embedded import EmbeddedFarm

    if os.geteuid() != 0 or not Path("/usr/bin/setpriv").exists():
        pytest.skip("needs root and setpriv to try the farm as another user")
    with EmbeddedFarm(workers=1) as farm:
        assert farm.endpoint.startswith("unixsock-stream/")
        folder = Path(farm.directory)
        assert folder.stat().st_mode & 0o777 == 0o700 and folder.stat().st_uid == os.geteuid()
        probe = ("import json, zenoh\n"
                 "c = zenoh.Config(); c.insert_json5('mode', '\"client\"')\n"
                 f"c.insert_json5('connect/endpoints', json.dumps([{farm.endpoint!r}]))\n"
                 "c.insert_json5('scouting/multicast/enabled', 'false')\n"
                 "try:\n    zenoh.open(c)\nexcept Exception as e:\n    print('refused', e)\nelse:\n    print('connected')\n")
        as_nobody = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups"]
        # At the socket itself, with the system's interpreter (the checkout's venv may be unreadable to others,
        # as in a clone under a private temporary folder): the private folder refuses the connection.
        path = farm.endpoint.split("/", 1)[1]
        raw = subprocess.run([*as_nobody, str(Path(sys.base_prefix) / "bin" / "python3"), "-c",
                              "import socket, sys\ns = socket.socket(socket.AF_UNIX)\n"
                              "try:\n    s.connect(sys.argv[1])\nexcept OSError as e:\n    print('refused', e)\n"
                              "else:\n    print('connected')\n", path], capture_output=True, text=True, timeout=60)
        assert raw.stdout.startswith("refused"), raw.stdout + raw.stderr
        can_import = subprocess.run([*as_nobody, sys.executable, "-c", "import zenoh"], capture_output=True).returncode == 0
        if can_import:  # and through zenoh, as another user's client would try
            out = subprocess.run([*as_nobody, sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
            assert out.stdout.startswith("refused"), out.stdout + out.stderr
        mine = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
        assert mine.stdout.startswith("connected"), mine.stdout + mine.stderr
    assert not folder.exists()


def test_the_router_listens_on_loopback_unless_told_otherwise():
    if os.geteuid() != 0 or subprocess.run(["ip", "netns", "list"], capture_output=True).returncode != 0:
        pytest.skip("needs root and ip netns: the router's default port is tried in a namespace of its own")
    ns = f"sctrust{os.getpid()}"
    subprocess.run(["ip", "netns", "add", ns], check=True)
    router = None
    try:
        subprocess.run(["ip", "-n", ns, "link", "set", "lo", "up"], check=True)
        router = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "stackcause.cli", "router"],
                                  stderr=subprocess.PIPE, text=True, start_new_session=True)
        line = router.stderr.readline()
        assert "tcp/127.0.0.1:7447" in line and "loopback only" in line, line
        listening = subprocess.run(["ip", "netns", "exec", ns, "ss", "-Hltn"], capture_output=True, text=True).stdout
        assert "127.0.0.1:7447" in listening and "0.0.0.0:7447" not in listening and "*:7447" not in listening
    finally:
        if router is not None:
            os.killpg(router.pid, signal.SIGTERM)
            router.wait(10)
        subprocess.run(["ip", "netns", "del", ns])
