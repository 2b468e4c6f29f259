"""Configuration files: the shipped examples load, and mistakes are named."""

import pytest

from stackcause import config
from stackcause.errors import InvalidInput


def test_the_shipped_worker_and_coordinator_configs_load(repo_root):
    worker = config.load_worker_config(repo_root / "deploy/worker.toml")
    assert worker.backend == "mujoco" and worker.lease_ms == 2000
    coordinator = config.load_coordinator_config(repo_root / "deploy/coordinator.toml")
    assert coordinator.coordinator.dispatch.max_active_queries == 64
    assert coordinator.coordinator.dispatch.verify_fraction == 0.0
    assert coordinator.coordinator.limits.max_samples == 20000
    assert coordinator.listen == ["tcp/127.0.0.1:7447"]


def test_a_command_line_backend_overrides_the_file(repo_root):
    conf = config.load_coordinator_config(repo_root / "deploy/coordinator.toml", default_backend="pybullet")
    assert conf.coordinator.dispatch.default_backend == "pybullet"


def test_unknown_settings_are_named(tmp_path):
    p = tmp_path / "w.toml"
    p.write_text('backend = "mujoco"\nthreds = 2\n')
    with pytest.raises(InvalidInput) as info:
        config.load_worker_config(p)
    assert info.value.field == "threds" and info.value.details["file"] == str(p)
    p.write_text('[dispatch]\njob_timeout = 3\n')
    with pytest.raises(InvalidInput) as info:
        config.load_coordinator_config(p)
    assert info.value.field == "dispatch.job_timeout"


def test_invalid_toml_is_reported(tmp_path):
    p = tmp_path / "w.toml"
    p.write_text("backend = \n")
    with pytest.raises(InvalidInput, match="not valid TOML"):
        config.load_worker_config(p)


def test_the_shipped_farm_configs_load(repo_root):
    worker = config.load_worker_config(repo_root / "deploy/worker-tls.toml")
    assert worker.mode == "client" and worker.connect[0].startswith("tls/") and worker.shared_memory is False
    # One file for a worker machine: its zenoh settings, with paths relative to the file.
    assert worker.zenoh["transport/link/tls/connect_certificate"] == str(
        repo_root / "deploy/certs/worker-CHANGE-ME-name.pem")
    assert worker.zenoh["transport/link/tls/enable_mtls"] is True
    assert worker.zenoh["transport/auth/usrpwd/user"] == "worker-CHANGE-ME-name" and worker.name == "CHANGE-ME-name"
    zconf = config.zenoh_config(worker.zenoh_config, mode=worker.mode, connect=worker.connect,
                                lease_ms=worker.lease_ms, shared_memory=worker.shared_memory, overrides=worker.zenoh)
    assert '"enable_mtls":true' in zconf.get_json("transport/link/tls")
    assert zconf.get_json("transport/link/tx/lease") == "2000"
    coordinator = config.load_coordinator_config(repo_root / "deploy/coordinator-tls.toml")
    assert coordinator.mode == "client" and coordinator.zenoh_config == str(repo_root / "deploy/coordinator.json5")
    assert coordinator.coordinator.dispatch.identities == "credential"
    assert 0 < coordinator.coordinator.dispatch.verify_fraction < 1


def test_every_shipped_config_bounds_the_message_size(repo_root):
    """So an oversized request is dropped while Zenoh reassembles it, never held whole."""
    import zenoh

    from stackcause.protocol import MAX_MESSAGE_BYTES

    for name in ("router.json5", "coordinator.json5", "client.json5"):
        conf = zenoh.Config.from_file(str(repo_root / "deploy" / name))
        assert conf.get_json("transport/link/rx/max_message_size") == str(MAX_MESSAGE_BYTES), name
    for name in ("worker.toml", "worker-tls.toml"):
        assert config.load_worker_config(repo_root / "deploy" / name).zenoh[
            "transport/link/rx/max_message_size"] == MAX_MESSAGE_BYTES, name
    assert config.load_coordinator_config(repo_root / "deploy/coordinator.toml").zenoh[
        "transport/link/rx/max_message_size"] == MAX_MESSAGE_BYTES
    # The TLS coordinator takes it from coordinator.json5 (above); without any file it is the default too.
    from stackcause.zenoh_config import make_config

    assert make_config().get_json("transport/link/rx/max_message_size") == str(MAX_MESSAGE_BYTES)


def test_the_router_gives_every_worker_machine_and_named_client_rules_of_its_own(repo_root, tmp_path):
    from stackcause.cli import router_config

    text = (repo_root / "deploy/router.json5").read_text().replace("/etc/stackcause", str(tmp_path))
    (tmp_path / "router.json5").write_text(text)
    (tmp_path / "certs").mkdir()
    for name in ("ca.pem", "router.pem", "router.key"):  # only their presence is checked here
        (tmp_path / "certs" / name).write_text("")
    (tmp_path / "passwords.txt").write_text("coordinator:x\nclient:y\nworker-gpu-3:z\nworker-w1:a\nclient-robot1:b\n")
    conf, access, endpoints, where = router_config(tmp_path / "router.json5", [])
    assert endpoints == ["tls/0.0.0.0:7447"] and "WARNING" not in where
    subjects = {s["id"]: s for s in access["subjects"]}
    assert subjects["worker-gpu-3"] == {"id": "worker-gpu-3", "cert_common_names": ["stackcause-worker-gpu-3"],
                                        "usernames": ["worker-gpu-3"]}
    rules = {r["id"]: r for r in access["rules"]}
    policy = {p["id"]: p for p in access["policies"]}["worker-gpu-3"]
    keys = {k for rid in policy["rules"] for k in rules[rid]["key_exprs"]}
    assert keys == {"stackcause/workers/gpu-3/*/*/*", "stackcause/workers/gpu-3/*/jobs",
                    "stackcause/workers/gpu-3/*/cancel"}
    assert rules["client-robot1-ask"]["key_exprs"] == ["stackcause/api/v1/*/robot1"]
    import json as _json

    running = _json.loads(conf.get_json("access_control"))  # what the router runs with
    assert [s["id"] for s in running["subjects"]] == [s["id"] for s in access["subjects"]]
    assert [r["id"] for r in running["rules"]] == [r["id"] for r in access["rules"]]
    (tmp_path / "passwords.txt").write_text("worker-a*b:x\n")
    with pytest.raises(InvalidInput, match="worker-a"):
        router_config(tmp_path / "router.json5", [])


def test_the_router_alone_listens_on_loopback_and_says_so():
    from stackcause.cli import router_config

    conf, access, endpoints, where = router_config(None, [])
    assert endpoints == ["tcp/127.0.0.1:7447"] and "loopback only" in where and access is None
    assert "WARNING" in router_config(None, ["tcp/0.0.0.0:7447"])[3]


def test_the_shipped_zenoh_files_parse_and_the_router_denies_by_default(repo_root):
    import zenoh

    router = zenoh.Config.from_file(str(repo_root / "deploy/router.json5"))
    assert router.get_json("access_control/enabled") == "true"
    assert router.get_json("access_control/default_permission") == '"deny"'
    assert router.get_json("transport/shared_memory/enabled") == "false"
    for role in ("coordinator", "client"):
        conf = zenoh.Config.from_file(str(repo_root / f"deploy/{role}.json5"))
        assert conf.get_json("mode") == '"client"'
        assert f"/{role}.pem" in conf.get_json("transport/link/tls/connect_certificate")
    units = {p.name: p.read_text() for p in (repo_root / "deploy/systemd").glob("*.service")}
    assert "stackcause router --config /etc/stackcause/router.json5" in units["stackcause-router.service"]
    assert "stackcause serve --config /etc/stackcause/coordinator.toml" in units["stackcause-coordinator.service"]
    assert "stackcause worker --config /etc/stackcause/worker.toml" in units["stackcause-worker@.service"]


def test_a_zenoh_table_in_toml_flattens_to_paths(tmp_path):
    p = tmp_path / "w.toml"
    p.write_text('[zenoh]\n"scouting/multicast/enabled" = false\n[zenoh.transport.link.tls]\nroot_ca_certificate = "c/ca.pem"\n')
    conf = config.load_worker_config(p)
    assert conf.zenoh == {"scouting/multicast/enabled": False,
                          "transport/link/tls/root_ca_certificate": str(tmp_path / "c/ca.pem")}


def test_worker_tokens_that_are_not_plain_names_are_refused():
    from stackcause.protocol import WorkerToken, parse_worker_token

    assert parse_worker_token("stackcause/workers/host-1/12-ab09/mujoco/2") == WorkerToken(
        "host-1/12-ab09", "host-1", 12, "ab09", "mujoco", 2)
    for key in ("stackcause/workers/*/12-ab/mujoco/1", "stackcause/workers/**/mujoco/1",
                "stackcause/workers/a/12-ab/muj$*/1", "stackcause/workers/a/12-ab/mujoco/0",
                "stackcause/workers/a/12-ab/mujoco/100000", "stackcause/workers/a/12-ab/mujoco/-1",
                "stackcause/workers/a/12-ab/mujoco/x", "stackcause/workers/a/12-ab/jobs",
                "stackcause/workers/a/b/1/2/3", "stackcause/workers/a/*/mujoco/1", "stackcause/workers/a/12-XY/mujoco/1",
                "stackcause/workers/a/12/mujoco/1", "stackcause/workers/host-12-ab/mujoco/2"):
        assert parse_worker_token(key) is None, key
