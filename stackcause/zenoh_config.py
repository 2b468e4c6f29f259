"""Zenoh session configuration shared by every role.

Explicit by design: mode, listen and connect endpoints are always set,
multicast scouting is off unless a config file turns it on, so a process never
discovers (or is discovered by) anything it was not told about, and the
largest message a session accepts is
:data:`stackcause.protocol.MAX_MESSAGE_BYTES` unless a config file says
otherwise, so an oversized message is dropped while Zenoh reassembles it rather
than held whole. Zenoh is imported only when a config is built.
"""

from __future__ import annotations

import json
import re
import socket
from pathlib import Path
from typing import Any, Sequence

from .errors import InvalidInput

FILE_SETTINGS = (
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key",
    "transport/auth/usrpwd/dictionary_file",
)
"""Settings that name a file zenoh reads when the session opens: checked first, so a missing one is named."""

CERTIFICATE_HINT = "deploy/make-dev-ca.sh makes a development CA and certificates; deploy/README.md says where they go"

_SOURCE_PATH = re.compile(r"\s*\bat /\S+\.rs:\d+\.?")


def zenoh_error_text(exc: BaseException) -> str:
    """A zenoh error's message without the engine-internal source path it ends with."""
    return _SOURCE_PATH.sub("", str(exc)).strip()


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

    where = {"file": str(config_file)} if config_file is not None else {}
    if config_file is not None:
        try:
            file_text = Path(config_file).read_text()
        except OSError as exc:
            raise InvalidInput(f"cannot read the zenoh config {config_file}: {exc.strerror}", field="zenoh_config") from None
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as exc:
            raise InvalidInput(f"not a valid zenoh JSON5 config: {zenoh_error_text(exc)}", field="zenoh_config",
                               **where) from None
    else:
        conf = zenoh.Config()
        file_text = ""
    settings: list[tuple[str, str]] = [("mode", json.dumps(mode))]
    if listen or not config_file:
        settings.append(("listen/endpoints", json.dumps(list(listen))))
    if connect or not config_file:
        settings.append(("connect/endpoints", json.dumps(list(connect))))
    if "multicast" not in file_text:
        settings.append(("scouting/multicast/enabled", "false"))
    if "max_message_size" not in file_text:
        from .protocol import MAX_MESSAGE_BYTES

        settings.append(("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES)))
    if lease_ms is not None:
        settings.append(("transport/link/tx/lease", str(int(lease_ms))))
    if shared_memory is not None:
        settings.append(("transport/shared_memory/enabled", json.dumps(bool(shared_memory))))
    settings.extend((path, json.dumps(value)) for path, value in (overrides or {}).items())
    for path, value in settings:
        try:
            conf.insert_json5(path, value)
        except zenoh.ZError as exc:
            raise InvalidInput(f"zenoh refuses {value}: {zenoh_error_text(exc)}", field=path) from None
    return conf


def private_unix_endpoint(directory: str | Path) -> str:
    """A unix-socket endpoint in ``directory`` (made 0700): only its owner (and root) can connect to it."""
    import os

    os.chmod(directory, 0o700)
    return f"unixsock-stream/{Path(directory) / 'farm.sock'}"


def open_checked(conf: Any, config_file: str | Path | None = None) -> Any:
    """``zenoh.open(conf)`` after :func:`check_files`, so a missing certificate or password file is named."""
    import zenoh

    check_files(conf, config_file)
    return zenoh.open(conf)


def check_files(conf: Any, config_file: str | Path | None = None) -> None:
    """Every certificate, key and password file the config names exists and is readable, or an error names it."""
    for path in FILE_SETTINGS:
        try:
            value = json.loads(conf.get_json(path))
        except Exception:  # not set in this zenoh version's schema
            continue
        if not isinstance(value, str) or not value:
            continue
        file = Path(value)
        try:
            with open(file, "rb"):
                pass
        except OSError as exc:
            hint = CERTIFICATE_HINT if "tls" in path else "deploy/README.md says how to make the password file"
            raise InvalidInput(f"{path.rsplit('/', 1)[-1]} {value}: {exc.strerror}; {hint}", field=path,
                               **({"file": str(config_file)} if config_file is not None else {})) from None


def open_session(**kwargs: Any) -> Any:
    return open_checked(make_config(**kwargs), kwargs.get("config_file"))
