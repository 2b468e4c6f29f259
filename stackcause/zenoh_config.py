"""Zenoh session configuration shared by every role.

Explicit by design: mode, listen and connect endpoints are always set, and
multicast scouting is off unless a config file turns it on, so a process never
discovers (or is discovered by) anything it was not told about. Zenoh is
imported only when a config is built.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path
from typing import Any, Sequence


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on a port that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


def make_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    lease_ms: int | None = None,
    shared_memory: bool | None = None,
    overrides: dict[str, Any] | None = None,
) -> Any:
    """Build a ``zenoh.Config``.

    A ``config_file`` (JSON5, zenoh's own format) is the base; explicit
    arguments win over it. ``overrides`` maps zenoh config paths to values.
    """
    import zenoh

    if config_file is not None:
        conf = zenoh.Config.from_file(str(config_file))
        file_text = Path(config_file).read_text()
    else:
        conf = zenoh.Config()
        file_text = ""
    conf.insert_json5("mode", json.dumps(mode))
    if listen or not config_file:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect or not config_file:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if "multicast" not in file_text:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    if shared_memory is not None:
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shared_memory)))
    for path, value in (overrides or {}).items():
        conf.insert_json5(path, json.dumps(value))
    return conf


def open_session(**kwargs: Any) -> Any:
    import zenoh

    return zenoh.open(make_config(**kwargs))
