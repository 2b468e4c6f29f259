"""Configuration files: the shipped examples load, and mistakes are named."""

import pytest

from stackcause import config
from stackcause.errors import InvalidInput


def test_the_shipped_worker_and_coordinator_configs_load(repo_root):
    worker = config.load_worker_config(repo_root / "deploy/worker.toml")
    assert worker.backend == "mujoco" and worker.lease_ms == 2000
    coordinator = config.load_coordinator_config(repo_root / "deploy/coordinator.toml")
    assert coordinator.coordinator.dispatch.max_active_queries == 16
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
    assert worker.zenoh["transport/link/tls/connect_certificate"] == str(repo_root / "deploy/certs/worker.pem")
    assert worker.zenoh["transport/link/tls/enable_mtls"] is True
    assert worker.zenoh["transport/auth/usrpwd/user"] == "worker"
    zconf = config.zenoh_config(worker.zenoh_config, mode=worker.mode, connect=worker.connect,
                                lease_ms=worker.lease_ms, shared_memory=worker.shared_memory, overrides=worker.zenoh)
    assert '"enable_mtls":true' in zconf.get_json("transport/link/tls")
    assert zconf.get_json("transport/link/tx/lease") == "2000"
    coordinator = config.load_coordinator_config(repo_root / "deploy/coordinator-tls.toml")
    assert coordinator.mode == "client" and coordinator.zenoh_config == str(repo_root / "deploy/coordinator.json5")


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
    from stackcause.protocol import parse_worker_token

    assert parse_worker_token("stackcause/workers/host-12-ab/mujoco/2") == ("host-12-ab", "mujoco", 2)
    for key in ("stackcause/workers/*/mujoco/1", "stackcause/workers/**/mujoco/1", "stackcause/workers/a/muj$*/1",
                "stackcause/workers/a/mujoco/0", "stackcause/workers/a/mujoco/100000", "stackcause/workers/a/mujoco/-1",
                "stackcause/workers/a/mujoco/x", "stackcause/workers/a/jobs", "stackcause/workers/a/b/1/2"):
        assert parse_worker_token(key) is None, key
