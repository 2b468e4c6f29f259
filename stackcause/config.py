"""Configuration files for the coordinator and workers (TOML).

Worker::

    backend = "mujoco"          # or "pybullet", or a third-party plugin's name
    threads = 1
    connect = ["tcp/10.0.0.1:7447"]
    lease_ms = 2000             # how soon a silently lost link is noticed
    zenoh_config = "worker.json5"   # optional: TLS, credentials (zenoh's own format)
    [backend_options]           # passed to the backend plugin
    timestep_s = 0.002
    [zenoh.transport.link.tls]  # optional: zenoh settings in this file, so one file is enough
    root_ca_certificate = "certs/ca.pem"

Coordinator::

    default_backend = "mujoco"
    listen = ["tcp/0.0.0.0:7447"]
    job_rollouts = 25
    [dispatch]                  # coordinator.dispatch.DispatchConfig fields
    job_timeout_s = 20
    max_active_queries = 16
    [limits]                    # coordinator.requests.Limits fields
    max_samples = 20000

Relative paths inside a file are relative to that file. A ``[zenoh]`` table holds
zenoh settings by their paths (nested tables or quoted ``"a/b/c"`` keys); they
win over ``zenoh_config``, and its certificate, key and dictionary file paths
are relative to the TOML file too.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import InvalidInput


@dataclass(frozen=True)
class WorkerConfig:
    backend: str = "mujoco"
    threads: int = 1
    mode: str = "peer"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    lease_ms: int | None = None
    shared_memory: bool | None = None
    zenoh_config: str | None = None
    backend_options: dict[str, Any] = field(default_factory=dict)
    zenoh: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CoordinatorFileConfig:
    coordinator: Any  # coordinator.service.CoordinatorConfig
    mode: str = "peer"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    shared_memory: bool | None = None
    zenoh_config: str | None = None
    zenoh: dict[str, Any] = field(default_factory=dict)


_PATH_SETTINGS = ("_certificate", "_private_key", "_file")


def _flatten(table: dict[str, Any], base: Path, prefix: str = "") -> dict[str, Any]:
    """``{"transport": {"link": {"tls": {...}}}}`` -> ``{"transport/link/tls/...": ...}``."""
    flat: dict[str, Any] = {}
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, base, path + "/"))
        elif isinstance(value, str) and path.endswith(_PATH_SETTINGS):
            flat[path] = str((base / value).resolve())
        else:
            flat[path] = value
    return flat


def _read(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise InvalidInput(f"cannot read {path}: {exc.strerror}", field="config") from None
    except tomllib.TOMLDecodeError as exc:
        raise InvalidInput(f"{path} is not valid TOML: {exc}", field="config") from None
    if data.get("zenoh_config"):
        data["zenoh_config"] = str((Path(path).parent / data["zenoh_config"]).resolve())
    if isinstance(data.get("zenoh"), dict):
        data["zenoh"] = _flatten(data["zenoh"], Path(path).parent)
    return data


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InvalidInput(f"unknown setting {unknown[0]!r} (allowed: {', '.join(sorted(names))})", field=f"{where}.{unknown[0]}")
    try:
        return cls(**data)
    except TypeError as exc:
        raise InvalidInput(str(exc), field=where) from None


def load_worker_config(path: Path | None) -> WorkerConfig:
    return _build(WorkerConfig, _read(path), "worker")


def load_coordinator_config(path: Path | None, default_backend: str | None = None) -> CoordinatorFileConfig:
    from stackcause.coordinator.dispatch import DispatchConfig
    from stackcause.coordinator.requests import Limits
    from stackcause.coordinator.service import CoordinatorConfig

    data = _read(path)
    dispatch_data = dict(data.pop("dispatch", {}))
    if "default_backend" in data:
        dispatch_data["default_backend"] = data.pop("default_backend")
    if default_backend:
        dispatch_data["default_backend"] = default_backend
    limits = Limits.from_dict(data.pop("limits", {}))
    service_fields = {f.name for f in dataclasses.fields(CoordinatorConfig)} - {"dispatch", "limits"}
    service_data = {k: data.pop(k) for k in list(data) if k in service_fields}
    coordinator = CoordinatorConfig(dispatch=_build(DispatchConfig, dispatch_data, "dispatch"), limits=limits, **service_data)
    return _build(CoordinatorFileConfig, {"coordinator": coordinator, **data}, "coordinator")


def zenoh_config(path: str | None, **kwargs: Any) -> Any:
    from .zenoh_config import make_config

    return make_config(config_file=path, **kwargs)
