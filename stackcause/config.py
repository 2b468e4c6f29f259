"""Configuration files for the coordinator and workers (TOML).

Worker::

    backend = "mujoco"          # or "pybullet", or a third-party plugin's name
    threads = 1
    name = "gpu-box-3"          # the machine's worker name (default: the host name)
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

Every setting is checked by type when the file loads (msgspec against the
dataclasses below): a mistake names the file, the key and the type expected,
e.g. ``worker.toml: threads: expected int, got str``. Unknown keys are errors too.

Relative paths inside a file are relative to that file. A ``[zenoh]`` table holds
zenoh settings by their paths (nested tables or quoted ``"a/b/c"`` keys); they
win over ``zenoh_config``, and its certificate, key and dictionary file paths
are relative to the TOML file too.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from . import defaults
from .errors import InvalidInput

ZenohMode = Literal["peer", "client", "router"]


@dataclass(frozen=True)
class WorkerConfig:
    backend: str = defaults.BACKEND
    threads: int = 1
    name: str | None = None  # the machine's worker name (default: the host name); deploy/: its credential's NAME
    mode: ZenohMode = "peer"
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
    mode: ZenohMode = "peer"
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
    if isinstance(data.get("zenoh_config"), str) and data["zenoh_config"]:
        data["zenoh_config"] = str((Path(path).parent / data["zenoh_config"]).resolve())
    if isinstance(data.get("zenoh"), dict):
        data["zenoh"] = _flatten(data["zenoh"], Path(path).parent)
    return data


_AT = re.compile(r"^(?P<what>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.S)


def _build(cls: type, data: dict[str, Any], where: str, file: Path | None, prefix: str = "") -> Any:
    """``cls(**data)`` with every value checked against the field's type; errors name file, key and type."""
    import msgspec

    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InvalidInput(f"unknown setting {unknown[0]!r} in {where} (allowed: {', '.join(sorted(names))})",
                           field=prefix + unknown[0], **({"file": str(file)} if file else {}))
    try:
        return msgspec.convert(data, cls, strict=True)
    except InvalidInput as exc:  # a dataclass's own check (__post_init__)
        raise InvalidInput(exc.message, field=exc.field, **{**exc.details, **({"file": str(file)} if file else {})}) from None
    except msgspec.ValidationError as exc:
        match = _AT.match(str(exc))
        what, key = (match["what"], match["path"] or "") if match else (str(exc), "")
        key = re.sub(r"^\.", "", key)
        what = what.replace("`", "")
        what = what[:1].lower() + what[1:]
        if isinstance(data.get(key), str) and "array" in what:
            what += f' (write a list: {key} = ["{data[key]}"])'
        raise InvalidInput(what, field=prefix + key if key else where, **({"file": str(file)} if file else {})) from None


def _check_worker(conf: WorkerConfig, file: Path | None) -> WorkerConfig:
    where = {"file": str(file)} if file else {}
    if conf.threads < 1:
        raise InvalidInput(f"must be at least 1, got {conf.threads}", field="threads", limit=1, **where)
    if conf.lease_ms is not None and conf.lease_ms <= 0:
        raise InvalidInput(f"must be a positive number of milliseconds, got {conf.lease_ms}", field="lease_ms", **where)
    _check_endpoints(conf.connect, "connect", file)
    _check_endpoints(conf.listen, "listen", file)
    return conf


def _check_endpoints(endpoints: list[str], key: str, file: Path | None) -> None:
    for k, endpoint in enumerate(endpoints):
        if "/" not in endpoint or not endpoint.split("/", 1)[1]:
            raise InvalidInput(f"{endpoint!r} is not a Zenoh endpoint; write PROTOCOL/ADDRESS, e.g. tcp/10.0.0.1:7447",
                               field=f"{key}[{k}]", **({"file": str(file)} if file else {}))


def load_worker_config(path: Path | None) -> WorkerConfig:
    return _check_worker(_build(WorkerConfig, _read(path), "the worker settings", path), path)


def load_coordinator_config(path: Path | None, default_backend: str | None = None) -> CoordinatorFileConfig:
    from stackcause.coordinator.dispatch import DispatchConfig
    from stackcause.coordinator.requests import Limits
    from stackcause.coordinator.service import CoordinatorConfig

    data = _read(path)
    tables = {}
    for table in ("dispatch", "limits"):
        value = data.pop(table, {})
        if not isinstance(value, dict):
            raise InvalidInput(f"must be a table ([{table}]), got {type(value).__name__}", field=table,
                               **({"file": str(path)} if path else {}))
        tables[table] = dict(value)
    if "default_backend" in data:
        tables["dispatch"]["default_backend"] = data.pop("default_backend")
    if default_backend:
        tables["dispatch"]["default_backend"] = default_backend
    dispatch = _build(DispatchConfig, tables["dispatch"], "[dispatch]", path, "dispatch.")
    limits = _build(Limits, tables["limits"], "[limits]", path, "limits.")
    for name in dataclasses.fields(Limits):
        if getattr(limits, name.name) < 1:
            raise InvalidInput(f"must be at least 1, got {getattr(limits, name.name)}", field=f"limits.{name.name}",
                               **({"file": str(path)} if path else {}))
    service_fields = {f.name for f in dataclasses.fields(CoordinatorConfig)} - {"dispatch", "limits"}
    service_data = {k: data.pop(k) for k in list(data) if k in service_fields}
    service = _build(CoordinatorConfig, service_data, "the coordinator settings", path)
    coordinator = dataclasses.replace(service, dispatch=dispatch, limits=limits)
    conf = _build(CoordinatorFileConfig, {"coordinator": None, **data}, "the coordinator settings", path)
    _check_endpoints(conf.connect, "connect", path)
    _check_endpoints(conf.listen, "listen", path)
    return dataclasses.replace(conf, coordinator=coordinator)


def zenoh_config(path: str | None, **kwargs: Any) -> Any:
    from .zenoh_config import make_config

    return make_config(config_file=path, **kwargs)
