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
    assert info.value.field == "worker.threds"
    p.write_text('[dispatch]\njob_timeout = 3\n')
    with pytest.raises(InvalidInput) as info:
        config.load_coordinator_config(p)
    assert info.value.field == "dispatch.job_timeout"


def test_invalid_toml_is_reported(tmp_path):
    p = tmp_path / "w.toml"
    p.write_text("backend = \n")
    with pytest.raises(InvalidInput, match="not valid TOML"):
        config.load_worker_config(p)
