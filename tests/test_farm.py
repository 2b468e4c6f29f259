"""The Zenoh farm end to end: a real coordinator session, real worker processes,
real MuJoCo, on loopback. Every process a test starts is ended by the test."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import msgpack
import pytest

from stackcause.coordinator.embedded import EmbeddedFarm
from stackcause.coordinator.local import run_plan
from stackcause.coordinator.queries import PLANNERS
from stackcause.coordinator.requests import Limits
from stackcause import Client
from stackcause.backends import create_backend
from stackcause.errors import InvalidInput, LimitExceeded, MalformedPayload, NoWorkers, QueryTimeout, UnknownQuery

from .towers import aligned, column

NOISE = {"sigma_x_m": 0.0005, "sigma_y_m": 0.0005}  # a noisy query runs every sample (without noise: one)

pytestmark = pytest.mark.farm

NOISY5 = {"physics_only": True,  # the farm's mechanics: every outcome simulated
    "samples": 300, "seed": 42, "sensor_noise": {"sigma_x_m": 0.004, "sigma_y_m": 0.004}}


def in_process(request: dict, backend: str = "mujoco") -> dict:
    """The in-process reference: the same query (certification included) on one backend in this process."""
    plan = PLANNERS["stability"](request, Limits(), 25)
    with create_backend(backend) as be:
        return run_plan(plan, be)


def same_estimate(a: dict, b: dict) -> None:
    for key in ("p_stable", "ci", "samples", "stood", "blocks", "seed", "backend", "rollouts", "mean_sim_time_s"):
        assert a[key] == b[key], key


@pytest.fixture(scope="module")
def farm():
    with EmbeddedFarm(workers=2, backend="mujoco") as f:
        yield f


@pytest.fixture
def client(farm):
    with Client(farm.endpoint, timeout_s=120) as c:
        yield c


def test_two_workers_answer_exactly_the_in_process_result(client):
    request = {"tower": column([0, 0.01, 0.018, 0.012, 0.0]).to_dict(), **NOISY5}
    answer = client.query("stability", request)
    same_estimate(answer, in_process(request))
    assert 0.0 < answer["p_stable"] < 1.0  # a tower where noise matters, so the test can fail


def test_plain_zenoh_client_with_msgpack_and_json(farm):
    import zenoh  # nothing from stackcause below: what any Zenoh user can do

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([farm.endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    tower = {"blocks": [{"name": "a", "size": [0.05, 0.05, 0.05], "mass": 0.1, "position": [0, 0, 0.025]}]}
    with zenoh.open(conf) as session:
        replies = list(session.get("stackcause/api/v1/stability", payload=msgpack.packb({"tower": tower, "samples": 10,
                                                                                          "sensor_noise": NOISE})))
        assert len(replies) == 1 and replies[0].ok is not None
        answer = msgpack.unpackb(replies[0].ok.payload.to_bytes())
        assert answer["p_stable"] == 1.0 and answer["samples"] == 10

        replies = list(
            session.get(
                "stackcause/api/v1/stability",
                payload=json.dumps({"tower": tower, "samples": 12, "sensor_noise": NOISE}),
                encoding=zenoh.Encoding.APPLICATION_JSON,
            )
        )
        assert str(replies[0].ok.encoding).startswith("application/json")
        assert json.loads(replies[0].ok.payload.to_bytes())["samples"] == 12

        replies = list(
            session.get("stackcause/api/v1/stability", payload=b'{"tower": 5}', encoding=zenoh.Encoding.APPLICATION_JSON)
        )
        err = json.loads(replies[0].err.payload.to_bytes())
        assert err["code"] == "invalid_tower" and err["field"] == "tower"


def test_bad_requests_get_error_replies_and_the_coordinator_keeps_serving(client):
    with pytest.raises(MalformedPayload):
        _raw(client, "stability", b"\xc1\xff\x00garbage")
    with pytest.raises(UnknownQuery) as info:
        client.query("teleport", {})
    assert "stability" in info.value.message
    with pytest.raises(InvalidInput) as info:
        client.query("stability", {"tower": aligned(2).to_dict(), "samples": "many"})
    assert info.value.field == "samples"
    with pytest.raises(LimitExceeded) as info:
        client.query("stability", {"tower": aligned(2).to_dict(), "samples": 10**9})
    assert info.value.field == "samples" and info.value.details["limit"] == Limits().max_samples
    with pytest.raises(InvalidInput) as info:
        client.query("stability", {"tower": aligned(2).to_dict(), "colour": "red"})
    assert info.value.field == "colour"
    assert client.stability(aligned(2), samples=5)["p_stable"] == 1.0


def _raw(client: Client, name: str, payload: bytes):
    from stackcause import errors, protocol

    for reply in client.session.get(protocol.api_key(name), payload=payload):
        if reply.err is not None:
            raise errors.from_wire(msgpack.unpackb(reply.err.payload.to_bytes()))
        return msgpack.unpackb(reply.ok.payload.to_bytes())
    raise AssertionError("no reply")


def test_query_for_a_backend_with_no_live_worker_fails_fast(client):
    started = time.monotonic()
    with pytest.raises(NoWorkers) as info:
        client.stability(aligned(2), samples=5, backend="pybullet")
    assert time.monotonic() - started < 5.0
    assert info.value.field == "backend"


def test_concurrent_queries_from_several_clients(farm):
    towers = [aligned(3), column([0, 0.02]), column([0, 0.03]), column([0, 0.012, 0.024])]
    results: dict[int, dict] = {}
    errors: list[BaseException] = []

    def ask(k: int) -> None:
        try:
            with Client(farm.endpoint, timeout_s=120) as c:
                results[k] = c.stability(towers[k % 4], samples=60, seed=k % 4, sensor_sigma_m=0.003)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=ask, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(180)
    assert not errors
    for k in range(8):
        expected = in_process(
            {"tower": towers[k % 4].to_dict(), "samples": 60, "seed": k % 4,
             "sensor_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}}
        ) if k < 4 else results[k - 4]
        same_estimate(results[k], expected)


def test_a_client_that_stops_waiting_cancels_its_query(farm):
    samples = 20_000  # 10 noisy blocks: tens of seconds of work for two workers
    # physics only: an aligned column's samples are certified, and since issue 15 the whole query is then
    # answered inside the client's 1.5 s; the mechanics under test need rollouts in flight
    big = {"tower": aligned(10).to_dict(), "samples": samples, "seed": 1, "physics_only": True,
           "sensor_noise": {"sigma_x_m": 0.004, "sigma_y_m": 0.004}}
    with Client(farm.endpoint, timeout_s=60) as client:
        before = client.status()
        with pytest.raises(QueryTimeout, match="cancelled on the coordinator"):
            client.query("stability", big, timeout_s=1.5)
        status = client.status()
        assert status["queries_active"] == 0
        assert status["queries_cancelled"] == before["queries_cancelled"] + 1
        # The workers stop too: what is still in flight finishes, nothing new is sent.
        deadline = time.monotonic() + 10
        while client.status()["jobs_in_flight"] and time.monotonic() < deadline:
            time.sleep(0.05)
        done = client.status()["rollouts_completed"]
        time.sleep(0.5)
        after = client.status()
        assert after["jobs_in_flight"] == 0 and after["rollouts_completed"] == done
        assert done - before["rollouts_completed"] < samples / 2
        # Unknown ids are not an error, bad ones are; the farm keeps serving.
        assert client.cancel("not-a-query-of-mine") is False
        with pytest.raises(InvalidInput) as info:
            client.query("cancel", {"id": 5})
        assert info.value.field == "id"
        assert client.stability(aligned(2), samples=5)["p_stable"] == 1.0


def test_status_reports_workers_and_throughput(client):
    client.stability(aligned(2), samples=50)
    status = client.status()
    assert status["backends"]["mujoco"]["workers"] == 2
    assert status["jobs_in_flight"] == 0
    assert status["rollouts_completed"] >= 50


def test_a_worker_killed_mid_query_changes_nothing():
    request = {"physics_only": True, "tower": column([0, 0.01, 0.018, 0.012, 0.0]).to_dict(), "samples": 1500, "seed": 7,
               "sensor_noise": {"sigma_x_m": 0.004, "sigma_y_m": 0.004}}
    expected = in_process(request)
    with EmbeddedFarm(workers=2, backend="mujoco") as f, Client(f.endpoint, timeout_s=120) as c:
        box: dict = {}
        t = threading.Thread(target=lambda: box.update(c.query("stability", request)))
        t.start()
        victim = f.processes[0]
        _wait_until(lambda: c.status()["rollouts_completed"] > 0)
        os.kill(victim.pid, signal.SIGKILL)
        t.join(120)
        same_estimate(box, expected)
        status = c.status()
        assert status["rollouts_completed"] == 1500  # nothing lost, nothing counted twice
        assert status["backends"]["mujoco"]["workers"] == 1
        assert any("left" in e["message"] or "no reply" in e["message"] for e in status["recent_errors"])
        assert victim.wait(5) == -signal.SIGKILL


def test_a_worker_that_joins_mid_query_gets_work():
    request = {"physics_only": True, "tower": aligned(5).to_dict(), "samples": 3000, "seed": 1,
               "sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002}}
    with EmbeddedFarm(workers=1, backend="mujoco") as f, Client(f.endpoint, timeout_s=120) as c:
        box: dict = {}
        t = threading.Thread(target=lambda: box.update(c.query("stability", request)))
        t.start()
        f.add_worker()
        assert f.service.wait_for_workers(2, timeout_s=30)
        t.join(120)
        assert box["rollouts"] == 3000
        workers = c.status()["workers"]
        assert len(workers) == 2 and all(w["rollouts_done"] > 0 for w in workers)


def test_a_farm_ready_at_its_first_worker_answers_like_the_whole_farm():
    # the CLI's farm for one command starts its query once one worker is in; the others join as it runs
    request = {"tower": column([0, 0.01, 0.018, 0.012, 0.0]).to_dict(), **NOISY5}
    with EmbeddedFarm(workers=2, backend="mujoco", ready_workers=1) as f, Client(f.endpoint, timeout_s=120) as c:
        assert len(f.processes) == 2 and f.service.wait_for_workers(1, timeout_s=0.1)
        answer = c.query("stability", request)
        assert f.service.wait_for_workers(2, timeout_s=30)  # the second one joined too
    same_estimate(answer, in_process(request))


def test_serve_and_worker_commands_as_separate_processes(tmp_path):
    """The multi-process shape an operator runs: `stackcause serve` and `stackcause worker`."""
    from stackcause.zenoh_config import free_tcp_endpoint

    endpoint = free_tcp_endpoint()
    procs = [subprocess.Popen([sys.executable, "-m", "stackcause.cli", "serve", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)]
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "stackcause.cli", "worker", "--backend", "mujoco",
                                       "--connect", endpoint], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        _wait_until(lambda: _listening(endpoint), timeout=60)
        with Client(endpoint, timeout_s=60) as c:
            _wait_until(lambda: _workers(c) == 1, timeout=60)
            request = {"tower": column([0, 0.015]).to_dict(), **NOISY5}
            same_estimate(c.query("stability", request), in_process(request))
            out = subprocess.run([sys.executable, "-m", "stackcause.cli", "status", "--connect", endpoint],
                                 capture_output=True, text=True, timeout=60)
            assert out.returncode == 0 and "mujoco: 1 worker(s)" in out.stdout
    finally:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                assert p.wait(10) == 0, (p.args, p.stderr.read().decode()[-2000:])
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                raise


def _listening(endpoint: str) -> bool:
    import socket

    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    with socket.socket() as s:
        return s.connect_ex((host, int(port))) == 0


def _workers(c: Client) -> int:
    try:
        return len(c.status()["workers"])
    except Exception:
        return -1


def _wait_until(cond, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError("condition not met in time")


def test_a_frozen_worker_times_out_its_jobs_are_redispatched_and_late_results_ignored():
    from stackcause.coordinator.dispatch import DispatchConfig
    from stackcause.coordinator.service import CoordinatorConfig

    request = {"physics_only": True, "tower": column([0, 0.01, 0.018, 0.012, 0.0]).to_dict(), "samples": 600, "seed": 9,
               "sensor_noise": {"sigma_x_m": 0.004, "sigma_y_m": 0.004}}
    expected = in_process(request)
    config = CoordinatorConfig(dispatch=DispatchConfig(job_timeout_s=1.0))
    with EmbeddedFarm(workers=2, backend="mujoco", config=config) as f, Client(f.endpoint, timeout_s=120) as c:
        frozen = f.processes[0]
        box: dict = {}
        t = threading.Thread(target=lambda: box.update(c.query("stability", request)))
        t.start()
        _wait_until(lambda: c.status()["rollouts_completed"] > 0)
        os.kill(frozen.pid, signal.SIGSTOP)
        try:
            t.join(120)
        finally:
            os.kill(frozen.pid, signal.SIGCONT)
        same_estimate(box, expected)
        status = c.status()
        assert any(e["code"] == "slow_job" for e in status["recent_errors"])
        time.sleep(0.5)  # let the thawed worker's late replies arrive: they must not count
        assert c.status()["rollouts_completed"] == 600


def test_a_query_runs_only_on_workers_of_its_backend():
    with EmbeddedFarm(workers=1, backend="mujoco") as f:
        f.add_worker(backend="pybullet")
        assert f.service.wait_for_workers(1, backend="pybullet", timeout_s=60)
        with Client(f.endpoint, timeout_s=120) as c:
            answer = c.stability(column([0, 0.01]), samples=50, backend="pybullet", sensor_sigma_m=0.003, physics_only=True)
            assert answer["backend"] == "pybullet"
            workers = {w["backend"]: w for w in c.status()["workers"]}
            assert workers["pybullet"]["rollouts_done"] == 50
            assert workers["mujoco"]["rollouts_done"] == 0
            request = {"physics_only": True, "tower": column([0, 0.01]).to_dict(), "samples": 50, "seed": 0, "backend": "pybullet",
                       "sensor_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}}
            same_estimate(answer, in_process(request, backend="pybullet"))


def test_embedded_workers_do_not_outlive_a_killed_farm(tmp_path):
    """SIGKILL the process that runs an embedded farm: its worker processes end by themselves."""
    script = tmp_path / "farm.py"
    script.write_text(
        "import sys, time\n"
        "from stackcause.coordinator.embedded import EmbeddedFarm\n"
        "with EmbeddedFarm(workers=1) as f:\n"
        "    print(f.processes[0].pid, flush=True)\n"
        "    time.sleep(120)\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    farm = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        worker_pid = int(farm.stdout.readline())
    finally:
        farm.kill()
        farm.wait()
    _wait_until(lambda: not _alive(worker_pid), timeout=15)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is gone for our purpose
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_a_local_worker_that_fails_after_the_farm_is_open_is_reported_and_the_farm_goes_on(capfd):
    # a farm entered at its first worker runs while the rest start; one that fails then must not vanish unsaid
    request = {"tower": column([0, 0.01, 0.018, 0.012, 0.0]).to_dict(), **NOISY5}
    with EmbeddedFarm(workers=1, backend="mujoco") as f, Client(f.endpoint, timeout_s=120) as c:
        bad = f.add_worker(backend="no-such-backend")
        assert bad.wait(60) != 0
        deadline = time.monotonic() + 10
        while not f.lost_workers and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [w["pid"] for w in f.lost_workers] == [bad.pid]
        assert f.lost_workers[0]["exit_code"] == bad.returncode and f.lost_workers[0]["live_workers"] == 1
        answer = c.query("stability", request)  # still serving on the worker it has
    assert f"local worker {bad.pid} exited" in capfd.readouterr().err
    assert f.lost_workers == [{"pid": bad.pid, "exit_code": bad.returncode, "live_workers": 1}]  # not again at exit
    same_estimate(answer, in_process(request))
