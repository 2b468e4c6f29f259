"""Several machines, simulated: one network namespace per host, veth links to a
bridge, TLS with mutual authentication, user/password, the router's access
control, shared memory off. Every stackcause process is started with
``ip netns exec HOST python -m stackcause.cli ...`` from the shipped deploy/
files (only paths and the router address are rewritten).

Hosts (10.231.0.0/24 on a bridge in its own namespace)::

    router .1 (stackcause router)    coord .2 (stackcause serve)
    w1 .11, w2 .12 (stackcause worker)    client .20 (probe clients)

Needs root and ``ip netns``; without them the module skips and says why.
Tears down every namespace and process it made, also on failure.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import pytest

from stackcause.coordinator.local import run_plan
from stackcause.coordinator.queries import PLANNERS
from stackcause.coordinator.requests import Limits
from stackcause.backends import create_backend

from .towers import column

pytestmark = [pytest.mark.netns, pytest.mark.farm]

REPO = Path(__file__).resolve().parent.parent
SUBNET = "10.231.0"
HOSTS = {"router": 1, "coord": 2, "w1": 11, "w2": 12, "client": 20}
ROUTER = f"tls/{SUBNET}.1:7447"
LEASE_S = 2.0  # lease_ms in deploy/worker-tls.toml

NOISY5 = {"physics_only": True,  # the farm's mechanics: every outcome simulated
    "tower": column([0, 0.01, 0.018, 0.012, 0.0]).to_dict(), "seed": 42,
          "sensor_noise": {"sigma_x_m": 0.004, "sigma_y_m": 0.004}}


def in_process(name: str, request: dict) -> dict:
    """The embedded (in-process) reference answer for the same request and seed."""
    plan = PLANNERS[name](request, Limits(), 25)
    with create_backend("mujoco") as be:
        return run_plan(plan, be)


def same_answer(farm: dict, reference: dict) -> None:
    for key in set(farm) | set(reference):
        if key in ("elapsed_s", "query_id", "timings", "wall_s", "repeated"):
            continue
        assert farm.get(key) == reference.get(key), key


# --- the simulated machines -------------------------------------------------------------


def _run(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, check=check, timeout=30)


class Hosts:
    """Namespaces, veth links, processes; ``close`` removes all of them."""

    def __init__(self, workdir: Path):
        self.tag = f"scmh{os.getpid() % 10000}{secrets.token_hex(2)}"
        self.bridge = f"{self.tag}-br"
        self.workdir = workdir
        self.namespaces: list[str] = []
        self.procs: list[subprocess.Popen] = []
        self.logs: dict[int, Path] = {}

    def ns(self, host: str) -> str:
        return f"{self.tag}-{host}"

    def veth(self, host: str) -> str:
        return f"v-{host}"  # the bridge-side end, inside the bridge namespace

    def build(self) -> None:
        _run("ip", "netns", "add", self.bridge)
        self.namespaces.append(self.bridge)
        _run("ip", "-n", self.bridge, "link", "add", "br0", "type", "bridge")
        _run("ip", "-n", self.bridge, "link", "set", "br0", "up")
        for host, octet in HOSTS.items():
            ns = self.ns(host)
            _run("ip", "netns", "add", ns)
            self.namespaces.append(ns)
            _run("ip", "-n", self.bridge, "link", "add", self.veth(host), "type", "veth", "peer", "name", "eth0", "netns", ns)
            _run("ip", "-n", self.bridge, "link", "set", self.veth(host), "master", "br0", "up")
            _run("ip", "-n", ns, "addr", "add", f"{SUBNET}.{octet}/24", "dev", "eth0")
            _run("ip", "-n", ns, "link", "set", "eth0", "up")
            _run("ip", "-n", ns, "link", "set", "lo", "up")

    def start(self, host: str, *args: str, stdin: Any = subprocess.DEVNULL, name: str | None = None) -> subprocess.Popen:
        log = self.workdir / f"{name or host}-{len(self.procs)}.log"
        proc = subprocess.Popen(
            ["ip", "netns", "exec", self.ns(host), sys.executable, *args],
            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdin=stdin,
            stdout=subprocess.PIPE if stdin == subprocess.PIPE else open(log, "wb"),
            stderr=open(log.with_suffix(".err"), "wb"), start_new_session=True,
        )
        self.procs.append(proc)
        self.logs[proc.pid] = log.with_suffix(".err")
        return proc

    def stackcause(self, host: str, *args: str) -> subprocess.Popen:
        return self.start(host, "-m", "stackcause.cli", *args)

    def run(self, host: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        return subprocess.run(["ip", "netns", "exec", self.ns(host), sys.executable, "-m", "stackcause.cli", *args],
                              cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                              capture_output=True, text=True, timeout=timeout)

    def tc(self, host: str, *args: str, bridge_side: bool = False) -> None:
        ns, dev = (self.bridge, self.veth(host)) if bridge_side else (self.ns(host), "eth0")
        _run("ip", "netns", "exec", ns, "tc", "qdisc", *args[:1], "dev", dev, *args[1:])

    def link(self, host: str, state: str) -> None:
        _run("ip", "-n", self.bridge, "link", "set", self.veth(host), state)

    def bytes(self, host: str) -> int:
        out = _run("ip", "-n", self.ns(host), "-j", "-s", "link", "show", "eth0").stdout
        stats = json.loads(out)[0]["stats64"]
        return int(stats["rx"]["bytes"]) + int(stats["tx"]["bytes"])

    def stop(self, proc: subprocess.Popen, sig: int = signal.SIGTERM) -> None:
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGCONT)
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                pass
        try:
            proc.wait(timeout=8)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)

    def close(self) -> None:
        for proc in reversed(self.procs):
            try:
                self.stop(proc)
            except Exception:
                pass
        for ns in reversed(self.namespaces):
            _run("ip", "netns", "del", ns, check=False)
        self.namespaces.clear()


def _netns_unavailable() -> str | None:
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (run the tests as root, as CI does)"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    probe = f"scmhprobe{os.getpid()}"
    try:
        out = _run("ip", "netns", "add", probe, check=False)
    except Exception as exc:  # pragma: no cover - reported as the skip reason
        return f"ip netns add failed: {exc}"
    if out.returncode != 0:
        return f"cannot create a network namespace: {out.stderr.strip() or out.returncode}"
    _run("ip", "netns", "del", probe, check=False)
    return None


# --- configuration: the shipped deploy/ files, with paths and the router address -----------


WORKERS = ("w1", "w2", "w3", "w4")  # w1, w2 honest; w3 and w4 are the identities the hostile probes are given


def write_configs(d: Path) -> None:
    """What deploy/README.md says to do: make-dev-ca.sh for the CA and every identity, then the shipped files."""
    certs = d / "certs"
    for args in ([f"{SUBNET}.1"], *(["--worker", w] for w in WORKERS)):
        make = subprocess.run([str(REPO / "deploy/make-dev-ca.sh"), str(certs), *args],
                              capture_output=True, text=True, timeout=60)
        assert make.returncode == 0, make.stderr
    other = subprocess.run([str(REPO / "deploy/make-dev-ca.sh"), str(d / "other-ca"), f"{SUBNET}.1"],
                           capture_output=True, text=True, timeout=60)
    assert other.returncode == 0, other.stderr
    passwords = dict(line.split(":", 1) for line in (certs / "passwords.txt").read_text().split())
    shutil.copy(certs / "passwords.txt", d / "passwords.txt")

    def rewrite(text: str, dst: str) -> str:
        text = text.replace("/etc/stackcause", str(d)).replace("tls/stackcause-router:7447", ROUTER)
        (d / dst).write_text(text)
        return text

    rewrite((REPO / "deploy/router.json5").read_text(), "router.json5")
    rewrite((certs / "coordinator.json5").read_text(), "coordinator.json5")
    coordinator = rewrite((REPO / "deploy/coordinator-tls.toml").read_text(), "coordinator.toml")
    # For the lying machine: every job checked (deploy/ ships 0.05), so that it is caught in its first query.
    assert "verify_fraction = 0.05" in coordinator
    (d / "coordinator-check-all.toml").write_text(coordinator.replace("verify_fraction = 0.05", "verify_fraction = 1.0"))
    for w in WORKERS:
        rewrite((certs / f"worker-{w}.toml").read_text(), f"worker-{w}.toml")
    client = rewrite((certs / "client.json5").read_text(), "client.json5")
    # Wrong on purpose: a certificate from another CA, a wrong password, another role's user.
    (d / "client-other-ca.json5").write_text(client.replace(f"{d}/certs/client.", f"{d}/other-ca/client."))
    (d / "client-bad-password.json5").write_text(client.replace(passwords["client"], "guess"))
    (d / "client-as-worker.json5").write_text(client.replace('user: "client"', 'user: "worker-w2"')
                                              .replace(passwords["client"], passwords["worker-w2"]))
    for w in WORKERS:  # a worker machine's credential, for probes that misbehave with it
        probe = client.replace("/certs/client.", f"/certs/worker-{w}.").replace('user: "client"', f'user: "worker-{w}"')
        (d / f"worker-{w}-probe.json5").write_text(probe.replace(passwords["client"], passwords[f"worker-{w}"]))
    (d / "probe.py").write_text(PROBE)


# A long-running client in a host's namespace. Line protocol on stdin/stdout, one JSON
# object a line; each request runs on its own thread and its answer carries its id.
PROBE = textwrap.dedent('''
    import json, sys, threading, time
    import zenoh
    from stackcause import Client, protocol
    from stackcause.errors import StackcauseError

    config, mode = sys.argv[1], sys.argv[2]
    client = Client(sys.argv[3], config_file=config, timeout_s=120)
    lock = threading.Lock()
    held, counts = [], {}
    wid = None  # the worker id a "work" probe announces

    def say(obj):
        with lock:
            sys.stdout.write(json.dumps(obj) + "\\n"); sys.stdout.flush()

    def present(pid):
        return any(f"/{pid}-" in w["id"] for w in client.status()["workers"])

    def fake(tag):
        def on_query(query):
            counts[tag] = counts.get(tag, 0) + 1
            with query:
                query.reply(query.key_expr, b"forged")
        return on_query

    def worker_answering(how):
        """Announce this session as a worker of machine NAME and answer every job 'fell' or with an error."""
        import msgpack, os, struct
        def on_job(query):
            counts["jobs"] = counts.get("jobs", 0) + 1
            with query:
                job = msgpack.unpackb(query.payload.to_bytes())
                r, n = job["rollouts"], len(job["scene"])
                if how == "error":
                    query.reply_err(msgpack.packb({"code": "simulation_failed", "message": "engine raised"}))
                    return
                d = lambda v: struct.pack(f"<{r}d", *([v] * r))
                query.reply(query.key_expr, msgpack.packb({
                    "v": 1, "job": job["job"], "worker": wid, "rollouts": r, "blocks": n, "fell": b"\\x01" * r,
                    "block_fell": b"\\x01" * (r * n), "max_displacement_m": d(0.3), "max_tilt_deg": d(90.0),
                    "sim_time_s": d(0.05), "final_poses": None, "compute_s": 0.0}))
        return on_job

    def handle(msg):
        op = msg["op"]
        try:
            if op == "query":
                return {"ok": client.query(msg["name"], msg["request"])}
            if op == "watch":  # until a worker with this pid is (or is not) in the status
                deadline = time.monotonic() + msg["within"]
                while time.monotonic() < deadline:
                    try:
                        if present(msg["pid"]) == msg["present"]:
                            return {"ok": True, "t": time.monotonic()}
                    except StackcauseError:
                        pass
                    time.sleep(0.02)
                return {"ok": False, "t": time.monotonic()}
            if op == "pose":  # declare what only a worker (or the coordinator) may
                s = client.session
                for key in msg.get("tokens", []):
                    held.append(s.liveliness().declare_token(key))
                for key in msg.get("queryables", []):
                    held.append(s.declare_queryable(key, fake(key)))
                return {"ok": True}
            if op == "counts":
                return {"ok": dict(counts)}
            if op == "work":  # a worker of its own credential's name, that lies or fails
                global wid
                import os
                s = client.session
                wid = f"{msg['name']}/{os.getpid()}-{s.zid()}"
                held.append(s.declare_queryable(f"stackcause/workers/{wid}/jobs", worker_answering(msg["how"])))
                held.append(s.liveliness().declare_token(f"stackcause/workers/{wid}/mujoco/1"))
                return {"ok": wid}
            if op == "flood":  # issue 13's hostile mix, from 2 threads, for a while; returns the reply codes
                import msgpack
                block = lambda k: {"name": f"b{k}", "size": [0.05] * 3, "mass": 0.1, "position": [0, 0, 0.025 + 0.05 * k]}
                noise = {"sigma_x_m": 0.002, "sigma_y_m": 0.002}
                mix = [("stability", msgpack.packb({"tower": {"blocks": [block(k) for k in range(64)]}, "samples": 20000})),
                       ("placement", msgpack.packb({"tower": {"blocks": [block(k) for k in range(5)]},
                                                    "block": {"size": [0.05] * 3, "mass": 0.1}, "grid": 25,
                                                    "yaws": [0.1 * k for k in range(16)], "samples_per_candidate": 1000,
                                                    "exhaustive": True, "sensor_noise": noise, "actuation_noise": noise})),
                       ("stability", msgpack.packb({"tower": {"blocks": [block(k) for k in range(10)]}, "samples": 20000,
                                                    "settings": {"horizon_s": 20.0}, "sensor_noise": noise})),
                       ("stability", b"\\xc1" * 300_000)]
                codes, stop_at = {}, time.monotonic() + msg["seconds"]
                def flood(k):
                    i = k
                    while time.monotonic() < stop_at:
                        name, payload = mix[i % len(mix)]
                        i += 1
                        for r in client.session.get(f"stackcause/api/v1/{name}", payload=payload, timeout=30):
                            try:
                                code = "ok" if r.ok is not None else msgpack.unpackb(r.err.payload.to_bytes()).get("code")
                            except Exception:  # not the coordinator's: Zenoh's own "Timeout"
                                code = r.err.payload.to_bytes().decode("utf-8", "replace")[:40]
                            with lock:
                                codes[code] = codes.get(code, 0) + 1
                threads = [threading.Thread(target=flood, args=(k,)) for k in range(2)]
                for t in threads: t.start()
                for t in threads: t.join()
                return {"ok": codes}
            if op == "drop":  # undeclare everything declared so far
                while held:
                    held.pop().undeclare()
                return {"ok": True}
        except StackcauseError as exc:
            return {"error": exc.to_wire()}
        except Exception as exc:
            return {"error": {"code": "probe_failed", "message": repr(exc)}}
        return {"error": {"code": "bad_op", "message": op}}

    say({"ready": True})
    for line in sys.stdin:
        msg = json.loads(line)
        threading.Thread(target=lambda m=msg: say({"id": m["id"], **handle(m)}), daemon=True).start()
    client.close()
''')


class Probe:
    def __init__(self, hosts: Hosts, host: str, config: Path):
        self.proc = hosts.start(host, str(config.parent / "probe.py"), str(config), "client", ROUTER,
                                stdin=subprocess.PIPE, name=f"probe-{host}")
        self._next = 0
        self._lock = threading.Lock()
        self._waiting: dict[int, tuple[threading.Event, dict]] = {}
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        assert self._ready.wait(60), "probe did not start"

    def _read(self) -> None:
        for line in self.proc.stdout:
            msg = json.loads(line)
            if msg.get("ready"):
                self._ready.set()
                continue
            event, box = self._waiting.pop(msg["id"])
            box.update(msg)
            event.set()

    def send(self, op: str, **kw: Any) -> tuple[threading.Event, dict]:
        with self._lock:
            self._next += 1
            event, box = threading.Event(), {}
            self._waiting[self._next] = (event, box)
            self.proc.stdin.write((json.dumps({"id": self._next, "op": op, **kw}) + "\n").encode())
            self.proc.stdin.flush()
        return event, box

    def call(self, op: str, timeout: float = 120, **kw: Any) -> dict:
        event, box = self.send(op, **kw)
        assert event.wait(timeout), f"probe {op} did not answer"
        return box

    def query(self, name: str, request: dict) -> dict:
        box = self.call("query", name=name, request=request)
        assert "ok" in box, box
        return box["ok"]

    def status(self) -> dict:
        return self.query("status", {})


class Farm:
    def __init__(self, hosts: Hosts, d: Path):
        self.hosts, self.d = hosts, d
        self.workers: dict[str, subprocess.Popen] = {}

    def start_coordinator(self, config: str = "coordinator.toml") -> None:
        self.coordinator = self.hosts.stackcause("coord", "serve", "--config", str(self.d / config))

    @contextlib.contextmanager
    def coordinator_config(self, probe: "Probe", config: str) -> Iterator[None]:
        """The coordinator restarted with another config for the block, and with the shipped one after it."""
        for name in (config, "coordinator.toml"):
            self.hosts.stop(self.coordinator)
            self.start_coordinator(name)
            self.wait_workers(probe)
            if name == config:
                yield

    def start_worker(self, host: str) -> subprocess.Popen:
        # Each machine has its own identity: make-dev-ca.sh --worker NAME wrote its one config file.
        proc = self.hosts.stackcause(host, "worker", "--config", str(self.d / f"worker-{host}.toml"))
        self.workers[host] = proc
        return proc

    def wait_workers(self, probe: Probe, hosts: tuple[str, ...] = ("w1", "w2"), timeout: float = 60) -> None:
        for host in hosts:
            ok = probe.call("watch", pid=self.workers[host].pid, present=True, within=timeout, timeout=timeout + 10)
            assert ok["ok"], f"worker on {host} did not join: " + self.hosts.logs[self.workers[host].pid].read_text()[-2000:]


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    reason = _netns_unavailable()
    if reason:
        print(f"\nSKIP tests/test_multihost.py: {reason}", file=sys.stderr)
        pytest.skip(reason)
    d = tmp_path_factory.mktemp("multihost")
    write_configs(d)
    hosts = Hosts(d)
    try:
        hosts.build()
        hosts.stackcause("router", "router", "--config", str(d / "router.json5"))
        time.sleep(0.5)
        farm = Farm(hosts, d)
        farm.start_coordinator()
        farm.start_worker("w1")
        farm.start_worker("w2")
        probe = Probe(hosts, "client", d / "client.json5")
        farm.wait_workers(probe)
        yield hosts, farm, probe
    finally:
        hosts.close()


# --- answers across the links --------------------------------------------------------------


def test_stability_across_hosts_matches_the_embedded_answer_and_crosses_the_links(net):
    hosts, farm, probe = net
    request = {**NOISY5, "samples": 300}
    before = {h: hosts.bytes(h) for h in ("w1", "w2")}
    answer = probe.query("stability", request)
    same_answer(answer, in_process("stability", request))
    assert 0.0 < answer["p_stable"] < 1.0
    # Shared memory is off: the poses (300 x 5 blocks x 7 doubles) really crossed the workers' links.
    crossed = sum(hosts.bytes(h) - before[h] for h in ("w1", "w2"))
    assert crossed > 300 * 5 * 7 * 8
    done = {w["id"]: w["rollouts_done"] for w in probe.status()["workers"]}
    assert len(done) == 2 and sum(done.values()) >= 300


def test_the_cli_client_on_its_own_host_gets_the_same_answer(net):
    hosts, farm, probe = net
    tower = hosts.workdir / "tower.json"
    tower.write_text(json.dumps(column([0, 0.012, 0.02]).to_dict()))
    out = hosts.run("client", "predict", str(tower), "--samples", "120", "--seed", "5", "--sensor-sigma", "0.004",
                    "--connect", ROUTER, "--zenoh-config", str(hosts.workdir / "client.json5"), "--json")
    assert out.returncode == 0, out.stderr
    answer = json.loads(out.stdout.splitlines()[0])
    request = {"tower": column([0, 0.012, 0.02]).to_dict(), "samples": 120, "seed": 5,
               "sensor_noise": {"sigma_x_m": 0.004, "sigma_y_m": 0.004, "sigma_yaw_rad": 0.0}}
    answer.pop("tower")
    same_answer(answer, in_process("stability", request))


@pytest.mark.skipif("placement" not in PLANNERS, reason="the placement query is not in coordinator.queries.PLANNERS yet")
def test_placement_across_hosts_matches_the_embedded_answer(net):
    hosts, farm, probe = net
    request = {"tower": column([0.0, 0.006]).to_dict(), "block": {"size": [0.05, 0.05, 0.05], "mass": 0.1},
               "seed": 3, "grid": 3, "samples_per_candidate": 20,
               "sensor_noise": {"sigma_x_m": 0.002, "sigma_y_m": 0.002},
               "actuation_noise": {"sigma_x_m": 0.003, "sigma_y_m": 0.003}}
    same_answer(probe.query("placement", request), in_process("placement", request))


def test_a_worker_host_killed_mid_query_changes_nothing(net):
    hosts, farm, probe = net
    request = {**NOISY5, "samples": 1000, "seed": 7}
    expected = in_process("stability", request)
    before = probe.status()["rollouts_completed"]
    event, box = probe.send("query", name="stability", request=request)
    _wait_started(probe, before)
    victim = farm.workers["w1"]
    os.killpg(victim.pid, signal.SIGKILL)
    assert event.wait(120) and "ok" in box, box
    same_answer(box["ok"], expected)
    status = probe.status()
    assert status["rollouts_completed"] - before == 1000  # nothing lost, nothing counted twice
    assert victim.wait(5) == -signal.SIGKILL
    farm.start_worker("w1")
    farm.wait_workers(probe)


# --- who may do what --------------------------------------------------------------------


@pytest.mark.parametrize("config, why", [
    ("client-other-ca.json5", "a certificate from another CA"),
    ("client-bad-password.json5", "a wrong password"),
])
def test_a_client_without_the_right_certificate_or_credentials_is_refused(net, config, why):
    hosts, farm, probe = net
    out = hosts.run("client", "status", "--connect", ROUTER, "--zenoh-config", str(hosts.workdir / config))
    assert out.returncode == 1 and "cannot reach a coordinator" in out.stderr, (why, out.stderr)


def test_plain_tcp_is_refused(net):
    hosts, farm, probe = net
    out = hosts.run("client", "status", "--connect", f"tcp/{SUBNET}.1:7447")
    assert out.returncode == 1 and "cannot reach a coordinator" in out.stderr, out.stderr


def test_a_client_cert_with_another_roles_password_gets_nothing(net):
    # Authenticated twice but as two different roles: it matches no subject, so the
    # router's default-deny drops everything it sends.
    hosts, farm, probe = net
    out = hosts.run("client", "status", "--connect", ROUTER, "--zenoh-config", str(hosts.workdir / "client-as-worker.json5"))
    assert out.returncode == 1 and "no coordinator answered" in out.stderr, out.stderr


def test_a_client_posing_as_a_worker_or_a_worker_posing_as_the_coordinator_is_denied(net):
    hosts, farm, probe = net
    d = hosts.workdir
    ids = {w["id"] for w in probe.status()["workers"]}
    # A client (client certificate) declares a worker token and job queryables, its own
    # and a wildcard one that would answer every worker's jobs.
    rogue = Probe(hosts, "client", d / "client.json5")
    rogue.call("pose", tokens=["stackcause/workers/rogue/1-ab/mujoco/64"],
               queryables=["stackcause/workers/rogue/1-ab/jobs", "stackcause/workers/*/*/jobs", "stackcause/api/v1/**"])
    # A worker (w2's certificate) tries to serve the API, and to announce tokens that the ACL lets
    # through under its own name but the coordinator's check refuses (a wildcard incarnation, an absurd capacity).
    bad_worker = Probe(hosts, "w2", d / "worker-w2-probe.json5")
    bad_worker.call("pose", tokens=["stackcause/workers/w2/*/mujoco/1", "stackcause/workers/w2/1-ab/mujoco/100000"],
                    queryables=["stackcause/api/v1/**"])
    try:
        time.sleep(0.5)  # time for the declarations to reach the router (and be dropped there)
        request = {**NOISY5, "samples": 300, "seed": 11}
        answer = probe.query("stability", request)
        same_answer(answer, in_process("stability", request))
        status = probe.status()
        assert {w["id"] for w in status["workers"]} == ids  # no rogue, greedy or wildcard worker
        assert status["backends"]["mujoco"]["capacity"] == 2
        assert rogue.call("counts")["ok"] == {}  # not one job or API query reached it
        assert bad_worker.call("counts")["ok"] == {}
    finally:
        hosts.stop(rogue.proc)
        hosts.stop(bad_worker.proc)


def test_a_worker_credential_cannot_pose_as_intercept_or_evict_another_machine(net):
    hosts, farm, probe = net
    d = hosts.workdir
    status = probe.status()
    [w1] = [w for w in status["workers"] if w["id"].startswith("w1/")]
    token = f"stackcause/workers/{w1['id']}/mujoco/{w1['capacity']}"
    # w2's credential: the very token of w1 and a look-alike, w1's job key and every job key, forged replies.
    attacker = Probe(hosts, "w2", d / "worker-w2-probe.json5")
    attacker.call("pose", tokens=[token, token[:-1] + "7", "stackcause/workers/w1/1-ab/mujoco/1"],
                  queryables=[f"stackcause/workers/{w1['id']}/jobs", "stackcause/workers/*/*/jobs"])
    try:
        time.sleep(0.5)
        attacker.call("drop")  # the eviction attempt: its tokens (had they been accepted) drop
        time.sleep(0.5)
        request = {**NOISY5, "samples": 300, "seed": 21}
        before = {w["id"]: w["rollouts_done"] for w in probe.status()["workers"]}
        same_answer(probe.query("stability", request), in_process("stability", request))
        after = probe.status()
        assert {w["id"] for w in after["workers"]} == set(before)  # w1 is still there, nothing new joined
        assert all(w["rollouts_done"] > before[w["id"]] for w in after["workers"])
        assert attacker.call("counts")["ok"] == {}  # the router gave it no job to see
        assert after["forged_replies"] == status["forged_replies"]
    finally:
        hosts.stop(attacker.proc)


def test_a_lying_machine_with_its_own_credential_is_outvoted_and_shut_out(net):
    hosts, farm, probe = net
    d = hosts.workdir
    liar = Probe(hosts, "w2", d / "worker-w3-probe.json5")
    with farm.coordinator_config(probe, "coordinator-check-all.toml"):
        _catch_a_liar(hosts, probe, liar)


def _catch_a_liar(hosts: Hosts, probe: "Probe", liar: "Probe") -> None:
    try:
        wid = liar.call("work", name="w3", how="fell")["ok"]
        farm_wait(probe, lambda s: any(w["id"] == wid for w in s["workers"]))
        request = {**NOISY5, "samples": 300, "seed": 23}
        same_answer(probe.query("stability", request), in_process("stability", request))
        assert liar.call("counts")["ok"].get("jobs", 0) > 0  # it was given jobs, and lied
        status = probe.status()
        [record] = [w for w in status["workers"] if w["id"] == wid]
        assert record["convicted"] and status["banned_names"] == ["w3"]
        _report(f"liar w3: {liar.call('counts')['ok']['jobs']} jobs answered 'fell', convicted; "
                f"{status['verification']['plans_rebuilt']} plan(s) rebuilt; answer unchanged")
    finally:
        hosts.stop(liar.proc)


def test_a_machine_whose_engine_fails_is_quarantined_and_the_answer_holds(net):
    hosts, farm, probe = net
    d = hosts.workdir
    broken = Probe(hosts, "w2", d / "worker-w4-probe.json5")
    try:
        wid = broken.call("work", name="w4", how="error")["ok"]
        farm_wait(probe, lambda s: any(w["id"] == wid for w in s["workers"]))
        request = {**NOISY5, "samples": 300, "seed": 29}
        same_answer(probe.query("stability", request), in_process("stability", request))
        [record] = [w for w in probe.status()["workers"] if w["id"] == wid]
        assert record["quarantined"] and "simulation_failed" in record["reason"]
    finally:
        hosts.stop(broken.proc)


def test_the_client_retries_across_a_router_restart_and_gets_the_same_answer(net):
    hosts, farm, probe = net
    request = {**NOISY5, "samples": 1000, "seed": 31}
    expected = in_process("stability", request)
    before = probe.status()["rollouts_completed"]
    event, box = probe.send("query", name="stability", request=request)
    _wait_started(probe, before)
    [router] = [p for p in hosts.procs if p.args[4:] and "router" in p.args and p.poll() is None]
    os.killpg(router.pid, signal.SIGKILL)
    router.wait(10)
    restarted_at = time.monotonic()
    hosts.stackcause("router", "router", "--config", str(hosts.workdir / "router.json5"))
    assert event.wait(180) and "ok" in box, box
    same_answer(box["ok"], expected)
    _report(f"router SIGKILLed mid-query and restarted: answer unchanged, "
            f"{time.monotonic() - restarted_at:.1f} s after the restart")
    farm.wait_workers(probe)


def test_status_and_queries_are_not_held_up_through_the_router_while_a_hostile_mix_is_refused(net):
    import statistics

    hosts, farm, probe = net
    request = {**NOISY5, "samples": 25, "seed": 37}
    expected = in_process("stability", request)

    def measure(rounds: int = 12) -> tuple[float, float]:
        status_s, query_s = [], []
        for _ in range(rounds):
            t = time.monotonic()
            probe.status()
            status_s.append(time.monotonic() - t)
            t = time.monotonic()
            same_answer(probe.query("stability", request), expected)
            query_s.append(time.monotonic() - t)
        return statistics.median(status_s), statistics.median(query_s)

    measure(3)
    alone = measure()
    hostile = Probe(hosts, "client", hosts.workdir / "client.json5")
    try:
        event, box = hostile.send("flood", seconds=8.0)
        time.sleep(1.0)
        during = measure()
        assert event.wait(120) and "ok" in box, box
    finally:
        hosts.stop(hostile.proc)
    codes = box["ok"]
    assert "ok" not in codes and sum(codes.values()) >= 20, codes
    _report(f"hostile mix through the router ({sum(codes.values())} refused: {codes}): status median "
            f"{alone[0] * 1e3:.0f} ms alone, {during[0] * 1e3:.0f} ms during; a 25-rollout query "
            f"{alone[1] * 1e3:.0f} ms alone, {during[1] * 1e3:.0f} ms during")
    assert during[0] - alone[0] < 0.1 and during[1] - alone[1] < 0.1


def farm_wait(probe: "Probe", cond, timeout: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        status = probe.status()
        if cond(status):
            return status
        assert time.monotonic() < deadline, status
        time.sleep(0.1)


# --- link faults ------------------------------------------------------------------------


def _wait_started(probe: Probe, before: int) -> None:
    """Until the first results of the query just sent are in: the fault then hits it mid-way."""
    deadline = time.monotonic() + 60
    while probe.status()["rollouts_completed"] == before:
        assert time.monotonic() < deadline, "the query did not start"
        time.sleep(0.02)


def _timed_query(probe: Probe, request: dict) -> tuple[dict, float]:
    started = time.monotonic()
    answer = probe.query("stability", request)
    return answer, time.monotonic() - started


def _report(line: str) -> None:
    print(f"\n[multihost] {line}", file=sys.stderr)


RATE = "64kbit"  # 300 samples carry ~90 kB of poses: seconds at 8 kB/s a link


@contextlib.contextmanager
def bandwidth_limit(hosts: Hosts, limited: tuple[str, ...]) -> Iterator[list[str]]:
    """tbf on both directions of each host's link; yields the qdisc statistics at the end."""
    stats: list[str] = []
    try:
        for host in limited:
            for bridge_side in (False, True):
                hosts.tc(host, "add", "root", "tbf", "rate", RATE, "burst", "16kb", "latency", "5s", bridge_side=bridge_side)
        yield stats
        stats.extend(_run("ip", "netns", "exec", hosts.bridge, "tc", "-s", "qdisc", "show", "dev", hosts.veth(h)).stdout
                     for h in limited)
    finally:
        for host in limited:
            for bridge_side in (False, True):
                _run("ip", "netns", "exec", hosts.bridge if bridge_side else hosts.ns(host), "tc", "qdisc", "del",
                     "dev", hosts.veth(host) if bridge_side else "eth0", "root", check=False)


def _rollouts_by_host(probe: Probe, farm: Farm) -> dict[str, int]:
    done = {w["id"]: w["rollouts_done"] for w in probe.status()["workers"]}
    return {h: sum(n for i, n in done.items() if f"/{p.pid}-" in i) for h, p in farm.workers.items()}


@pytest.mark.skipif(shutil.which("tc") is None, reason="tc (iproute2) is not installed")
def test_a_bandwidth_limited_worker_only_slows_the_answer(net):
    hosts, farm, probe = net
    request = {**NOISY5, "samples": 300, "seed": 13}
    expected = in_process("stability", request)
    answer, free_s = _timed_query(probe, request)
    same_answer(answer, expected)

    before = _rollouts_by_host(probe, farm)
    with bandwidth_limit(hosts, ("w1",)) as stats:
        answer, one_s = _timed_query(probe, request)
    same_answer(answer, expected)
    assert "overlimits 0 " not in stats[0], stats  # the limit did bite
    after = _rollouts_by_host(probe, farm)
    share = (after["w1"] - before["w1"]) / 300

    with bandwidth_limit(hosts, ("w1", "w2")) as stats:
        answer, both_s = _timed_query(probe, request)
    same_answer(answer, expected)
    assert all("overlimits 0 " not in st for st in stats), stats
    _report(f"tbf {RATE}: no limit {free_s:.2f} s; on w1 only {one_s:.2f} s ({one_s / free_s:.1f}x, w1 ran "
            f"{share:.0%} of the rollouts); on both workers {both_s:.2f} s ({both_s / free_s:.1f}x); same answers")


def test_a_worker_whose_link_goes_down_is_noticed_within_its_lease_and_the_answer_holds(net):
    hosts, farm, probe = net
    request = {**NOISY5, "samples": 1000, "seed": 17}
    expected = in_process("stability", request)
    gone = farm.workers["w2"]
    before = probe.status()["rollouts_completed"]
    event, box = probe.send("query", name="stability", request=request)
    _wait_started(probe, before)
    down_at = time.monotonic()
    hosts.link("w2", "down")  # silent: no FIN, no RST, the packets just stop
    try:
        seen = probe.call("watch", pid=gone.pid, present=False, within=6 * LEASE_S)
        assert event.wait(120) and "ok" in box, box
    finally:
        hosts.link("w2", "up")
    detected = seen["t"] - down_at
    assert seen["ok"] and detected < 3 * LEASE_S
    same_answer(box["ok"], expected)
    _report(f"link down on w2: worker gone from the coordinator after {detected:.2f} s (lease {LEASE_S:g} s)")
    # Back up, its client session reconnects by itself after a while (~10 s measured);
    # a fresh process is quicker for the tests that follow.
    hosts.stop(gone)
    farm.start_worker("w2")
    farm.wait_workers(probe)


def test_a_frozen_worker_host_is_noticed_within_its_lease_and_the_answer_holds(net):
    hosts, farm, probe = net
    request = {**NOISY5, "samples": 1000, "seed": 19}
    expected = in_process("stability", request)
    frozen = farm.workers["w1"]
    before = probe.status()["rollouts_completed"]
    event, box = probe.send("query", name="stability", request=request)
    _wait_started(probe, before)
    stopped_at = time.monotonic()
    os.killpg(frozen.pid, signal.SIGSTOP)
    try:
        seen = probe.call("watch", pid=frozen.pid, present=False, within=6 * LEASE_S)
        assert event.wait(120) and "ok" in box, box
    finally:
        os.killpg(frozen.pid, signal.SIGCONT)
    detected = seen["t"] - stopped_at
    assert seen["ok"] and detected < 3 * LEASE_S
    same_answer(box["ok"], expected)
    assert probe.status()["rollouts_completed"] - before == 1000
    _report(f"SIGSTOP of w1: worker gone from the coordinator after {detected:.2f} s (lease {LEASE_S:g} s)")
