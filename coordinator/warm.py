"""The warm local farm: an embedded farm that outlives one command, so the next command finds it running.

A query command with no ``--connect`` asks :func:`warm_client` for a client. The first call starts a farm
server in the background (``python -m stackcause.coordinator.warm``: the coordinator of
:class:`~stackcause.coordinator.embedded.EmbeddedFarm` and one worker process per core) and waits until its
workers have joined; later calls find it and connect at once, so they skip the interpreter, engine and
worker start-up. The farm ends itself after ``idle_s`` seconds (default 120) in which no command used it.
Its answers are the same as a cold farm's: a query's answer depends on its seed only.

Trust, as for the embedded farm (docs/farm.md): everything lives in one private directory of this user,
``$XDG_RUNTIME_DIR/stackcause`` or else ``/tmp/stackcause-<uid>``, created with mode 0700 and refused if
another user owns it or it is open to group or others (someone who could write there could put up a socket
that poses as the farm). The farm listens on a unix socket in that directory only; multicast scouting is
off; there is no TCP port.

Files (``<key>`` names the backend, the worker count and the code: a farm started by other code is never
reused): ``<key>.start`` (a lock held while one command starts the farm, so two commands started together
start one farm), ``<key>.ready`` (the live farm's endpoint and pid, written once its workers joined),
``<key>-<pid>.users`` (every command using the farm holds a shared lock on it; the farm is idle only when
it can lock it exclusively and runs no query), the socket and the server's log.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterator

from stackcause.errors import FarmError

DEFAULT_IDLE_S = 120.0
START_TIMEOUT_S = 60.0
_CODE_DIRS = ("stackcause", "coordinator", "workers", "plugins")


def enabled() -> bool:
    """False when ``STACKCAUSE_WARM_FARM`` is 0/no/off (then every command starts and ends its own farm)."""
    return os.environ.get("STACKCAUSE_WARM_FARM", "1").strip().lower() not in ("0", "no", "off", "false")


def idle_seconds() -> float:
    raw = os.environ.get("STACKCAUSE_WARM_IDLE_S")
    if raw is None:
        return DEFAULT_IDLE_S
    try:
        value = float(raw)
    except ValueError:
        raise FarmError(f"STACKCAUSE_WARM_IDLE_S must be a number of seconds, got {raw!r}",
                        field="STACKCAUSE_WARM_IDLE_S") from None
    if not 0 < value <= 86_400:
        raise FarmError(f"STACKCAUSE_WARM_IDLE_S must be within (0, 86400], got {raw!r}", field="STACKCAUSE_WARM_IDLE_S")
    return value


def private_directory() -> Path:
    """This user's directory for warm farms, made if missing; refused unless this user owns it and it is 0700."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(runtime) / "stackcause" if runtime and Path(runtime).is_dir() else Path(f"/tmp/stackcause-{os.getuid()}")
    try:
        base.mkdir(mode=0o700, exist_ok=True)
    except OSError as exc:
        raise FarmError(f"cannot make the warm farm's directory {base}: {exc}", field="warm_farm") from None
    info = base.lstat()
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid():
        raise FarmError(f"{base} is not a directory of this user; not using a warm farm there", field="warm_farm")
    if stat.S_IMODE(info.st_mode) & 0o077:
        raise FarmError(f"{base} is open to other users (mode {stat.S_IMODE(info.st_mode):o}); not using a warm farm "
                        "there (chmod 700 it, or set STACKCAUSE_WARM_FARM=0)", field="warm_farm")
    return base


def code_fingerprint() -> str:
    """A digest of the interpreter and the package's source files' names, sizes and times: a farm started by other
    code (an upgrade, an edit in a checkout) is not reused."""
    import stackcause

    root = Path(stackcause.__file__).resolve().parent.parent
    h = hashlib.blake2b(digest_size=8)
    h.update(sys.executable.encode())
    for name in _CODE_DIRS:
        for path in sorted((root / name).rglob("*.py")) if (root / name).is_dir() else ():
            st = path.stat()
            h.update(f"{path.relative_to(root)}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()


def farm_key(backend: str, workers: int) -> str:
    return f"farm-{backend}-{workers}w-{code_fingerprint()}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process has that pid now: not our farm
        return False
    return True


def _read_ready(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("pid"), int) or not isinstance(data.get("endpoint"), str):
        return None
    return data if _alive(data["pid"]) else None


@contextlib.contextmanager
def _flock(path: Path, mode: int) -> Iterator[Any]:
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, mode)
        yield fd
    finally:
        os.close(fd)  # releases the lock


def _use(directory: Path, key: str) -> tuple[dict[str, Any], int] | None:
    """The running farm's ready record and an fd holding a shared lock on its users file, or None."""
    ready = _read_ready(directory / f"{key}.ready")
    if ready is None:
        return None
    fd = os.open(directory / f"{key}-{ready['pid']}.users", os.O_RDWR | os.O_CREAT, 0o600)
    fcntl.flock(fd, fcntl.LOCK_SH)  # waits while the farm is deciding to end
    again = _read_ready(directory / f"{key}.ready")
    if again is None or again["pid"] != ready["pid"]:  # it ended meanwhile
        os.close(fd)
        return None
    return ready, fd


def _start(directory: Path, key: str, backend: str, workers: int, idle_s: float) -> None:
    """Start the farm server in the background and wait until it says it is ready (or fails)."""
    log = directory / f"{key}.log"
    with open(log, "wb") as err:
        proc = subprocess.Popen(
            [sys.executable, "-P", "-m", "stackcause.coordinator.warm", "--dir", str(directory), "--key", key,
             "--backend", backend, "--workers", str(workers), "--idle-s", repr(idle_s)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        ready = _read_ready(directory / f"{key}.ready")
        if ready is not None and ready["pid"] == proc.pid:
            return
        if proc.poll() is not None:
            tail = log.read_text(errors="replace").strip().splitlines()[-15:]
            raise FarmError(f"the warm farm exited during start-up (exit code {proc.returncode})"
                            + ("; its stderr:\n  " + "\n  ".join(tail) if tail else ""))
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    raise FarmError(f"the warm farm did not start within {START_TIMEOUT_S:g} s (log: {log})")


@contextlib.contextmanager
def warm_client(backend: str, workers: int | None = None, timeout_s: float = 600.0) -> Iterator[Any]:
    """A client of this user's warm farm for ``backend`` (started if none runs), held in use while the block runs."""
    from stackcause.backends import require_backend

    from stackcause.client import Client

    from .embedded import default_worker_count

    workers = default_worker_count() if workers is None else workers
    if workers < 1:
        raise FarmError(f"a farm needs at least one worker, got {workers}", field="workers")
    directory = private_directory()
    key = farm_key(backend, workers)
    held = _use(directory, key)
    if held is None:
        require_backend(backend)  # an unknown or missing engine is said here, not after a start-up timeout
        with _flock(directory / f"{key}.start", fcntl.LOCK_EX):  # one starter at a time; the others then find it
            held = _use(directory, key)
            if held is None:
                _start(directory, key, backend, workers, idle_seconds())
                held = _use(directory, key)
        if held is None:
            raise FarmError("the warm farm ended as soon as it started")
    ready, fd = held
    try:
        with Client(ready["endpoint"], timeout_s=timeout_s) as client:
            yield client
    finally:
        os.close(fd)


def farms() -> list[dict[str, Any]]:
    """This user's running warm farms: pid, endpoint, backend and workers of each (from their ready files)."""
    directory = private_directory()
    out = []
    for path in sorted(directory.glob("*.ready")):
        ready = _read_ready(path)
        if ready is not None and _is_warm_server(int(ready["pid"])):
            out.append({**ready, "key": path.stem})
    return out


def stop(timeout_s: float = 30.0) -> list[dict[str, Any]]:
    """End this user's warm farms now (SIGTERM: a running query is ended as the farm shuts down) and wait until
    they are gone; the farms that were stopped. Only processes that are warm farm servers of this user get it."""
    running = farms()
    for farm in running:
        with contextlib.suppress(ProcessLookupError):
            os.kill(int(farm["pid"]), signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(_is_warm_server(int(f["pid"])) for f in running):
        time.sleep(0.1)
    left = [f for f in running if _is_warm_server(int(f["pid"]))]
    if left:
        raise FarmError(f"warm farm(s) {', '.join(str(f['pid']) for f in left)} did not end within {timeout_s:g} s",
                        field="warm_farm")
    return running


def _is_warm_server(pid: int) -> bool:
    """Whether ``pid`` is a live warm farm server of this user (its command line says so; not a zombie)."""
    try:
        info = os.stat(f"/proc/{pid}")
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = f.read().split(b"\0")
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return _alive(pid) and sys.platform != "linux"
    return info.st_uid == os.getuid() and state != "Z" and b"stackcause.coordinator.warm" in argv


# --- the server ---------------------------------------------------------------------------------------------


def serve(directory: Path, key: str, backend: str, workers: int, idle_s: float) -> int:
    """Run the farm until it has been idle for ``idle_s`` (or SIGTERM/SIGINT), then remove its files."""
    from .embedded import EmbeddedFarm

    pid = os.getpid()
    ready_path = directory / f"{key}.ready"
    users_path = directory / f"{key}-{pid}.users"
    socket_dir = directory / f"s{pid}"  # short: a unix socket path has at most ~100 bytes
    stop = {"now": False}

    def on_signal(signum: int, frame: Any) -> None:
        stop["now"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # This process is a coordinator alone, as `stackcause serve`: the GIL handed between its threads every 1 ms
    # instead of 5, so the engine thread sending a wave's jobs waits less behind a plan step or a reply's decoding.
    sys.setswitchinterval(0.001)
    socket_dir.mkdir(mode=0o700, exist_ok=True)
    try:
        # ready once its first worker is in, as a command's own farm: the command that started it need not wait
        # for the rest (they join while its query runs; answers do not depend on worker count)
        with EmbeddedFarm(workers=workers, backend=backend, directory=str(socket_dir), ready_workers=1) as farm:
            assert farm.service is not None
            users_path.touch(mode=0o600)
            tmp = ready_path.with_suffix(f".{pid}.tmp")
            tmp.write_text(json.dumps({"pid": pid, "endpoint": farm.endpoint, "backend": backend, "workers": workers}))
            os.replace(tmp, ready_path)  # whole or not at all
            idle_since = time.monotonic()
            while not stop["now"]:
                time.sleep(0.25)
                if farm.service.dispatcher.queries or _in_use(users_path):
                    idle_since = time.monotonic()
                    continue
                if time.monotonic() - idle_since < idle_s:
                    continue
                with _flock(users_path, fcntl.LOCK_EX):  # no command can start using it while it ends
                    if not farm.service.dispatcher.queries:
                        _remove_ready(ready_path, pid)
                        break
    finally:
        _remove_ready(ready_path, pid)
        for path in (users_path,):
            with contextlib.suppress(OSError):
                path.unlink()
        with contextlib.suppress(OSError):
            for child in socket_dir.iterdir():
                child.unlink()
            socket_dir.rmdir()
    return 0


def _in_use(users_path: Path) -> bool:
    fd = os.open(users_path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


def _remove_ready(path: Path, pid: int) -> None:
    ready = None
    with contextlib.suppress(OSError, ValueError):
        ready = json.loads(path.read_text())
    if isinstance(ready, dict) and ready.get("pid") == pid:
        with contextlib.suppress(OSError):
            path.unlink()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m stackcause.coordinator.warm",
                                 description="a warm local farm (started by query commands; not for direct use)")
    ap.add_argument("--dir", type=Path, required=True)
    ap.add_argument("--key", required=True)
    ap.add_argument("--backend", required=True)
    ap.add_argument("--workers", type=int, required=True)
    ap.add_argument("--idle-s", type=float, default=DEFAULT_IDLE_S)
    args = ap.parse_args(argv)
    private = private_directory()
    if args.dir.resolve() != private.resolve():
        raise SystemExit(f"--dir must be this user's private directory {private}")
    return serve(private, args.key, args.backend, args.workers, args.idle_s)


if __name__ == "__main__":
    raise SystemExit(main())
